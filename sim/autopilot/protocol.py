"""Inbound MAVLink handling of the mock autopilot: commands, parameters, offboard setpoints.

Rules obeyed here (PX4's mavlink_receiver / commander, as MAVSDK relies on them):
- Messages addressed to another system, and commands addressed to another component, are ignored
  and counted. Broadcast (target 0) is for us.
- Every COMMAND_LONG / COMMAND_INT gets exactly one COMMAND_ACK, sent to its sender; unknown commands
  get UNSUPPORTED at once so that MAVSDK does not wait for its retries. Malformed parameters get
  DENIED. Requested messages are sent right after the ACK.
- PARAM_SET answers with PARAM_VALUE (the new value, or the unchanged one if the value is refused);
  unknown names get no answer, like PX4.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

from sim.autopilot import telemetry
from sim.autopilot.commander import Commander, Result
from sim.autopilot.dynamics import RigidState
from sim.autopilot.link import UdpLink, mavlink
from sim.autopilot.modes import ModeError, mode_from_custom, mode_from_main_sub
from sim.autopilot.offboard import LocalSetpoint, SetpointError, to_target
from sim.autopilot.params import ParamError, Params, decode_value, encode_value
from sim.autopilot.telemetry import Origin, Snapshot, Streams

SYSTEM_ID = 1
COMPONENT_ID = 1
FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that overrides the checks
_PARAM_TYPE = {"f": mavlink.MAV_PARAM_TYPE_REAL32, "i": mavlink.MAV_PARAM_TYPE_INT32}

Reply = tuple[Result, list[Any]]


class Protocol:
    """Turns received messages into commander calls and replies on the link they came from."""

    def __init__(
        self,
        commander: Commander,
        params: Params,
        origin: Origin,
        counters: Counter[str],
        state: Callable[[], RigidState],
        snapshot: Callable[[], Snapshot],
    ) -> None:
        self.commander = commander
        self.params = params
        self.origin = origin
        self.counters = counters
        self._state = state
        self._snapshot = snapshot
        self._commands: dict[int, Callable[[list[float], float, Streams], Reply]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p, now, _: (self.commander.land(now, self._state()), []),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, now, _: (
                self.commander.return_to_launch(now, self._state()),
                [],
            ),
            mavlink.MAV_CMD_DO_SET_MODE: self._do_set_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, now, _: (
                Result.ACCEPTED,
                [telemetry.autopilot_version(self._snapshot())],
            ),
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda p, now, _: (
                Result.ACCEPTED,
                [telemetry.home_position(self._snapshot())],
            ),
            mavlink.MAV_CMD_DO_SET_HOME: self._set_home,
        }

    # ------------------------------------------------------------------ dispatch

    def handle(self, link: UdpLink, streams: Streams, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, SYSTEM_ID):
            self.counters["ignored_other_system"] += 1
            return
        try:
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(link, streams, msg, now_s)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoint(msg, now_s)
            elif kind == "PARAM_REQUEST_LIST":
                for index in range(len(Params.names())):
                    link.send(self._param_value(index))
            elif kind == "PARAM_REQUEST_READ":
                self._param_read(link, msg)
            elif kind == "PARAM_SET":
                self._param_set(link, msg)
            elif kind == "SET_MODE":
                self._set_mode_message(msg, now_s)
            elif kind == "TIMESYNC":
                if msg.tc1 == 0:  # a request: answer with our clock, echo theirs
                    link.send(mavlink.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))
            elif kind == "MISSION_REQUEST_LIST":
                # No missions here: an empty plan lets QGroundControl and MAVProxy finish connecting.
                link.send(
                    mavlink.MAVLink_mission_count_message(
                        msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)
                    )
                )
            elif kind == "PING":
                if msg.target_system == 0:  # a request (MAVSDK measures link latency with these)
                    link.send(
                        mavlink.MAVLink_ping_message(
                            msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                    )
            elif kind == "HEARTBEAT":
                self.counters["peer_heartbeats"] += 1
            elif kind in ("SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"):
                self.counters["unsupported_setpoints"] += 1
            else:
                self.counters[f"ignored_{kind}"] += 1
        except Exception:  # a handler bug must never stop the autopilot; count it and go on
            self.counters["handler_errors"] += 1

    # ------------------------------------------------------------------ commands

    def _command(self, link: UdpLink, streams: Streams, msg: Any, now_s: float) -> None:
        if msg.target_component not in (0, COMPONENT_ID):
            self.counters["ignored_other_component"] += 1
            return
        if msg.get_type() == "COMMAND_INT":  # x, y are lat/lon * 1e7
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        handler = self._commands.get(msg.command)
        followups: list[Any] = []
        if handler is None:
            result = Result.UNSUPPORTED
            self.counters["unsupported_commands"] += 1
        else:
            result, followups = handler(params, now_s, streams)
            self.counters[f"command_{Result(result).name.lower()}"] += 1
        link.send(
            mavlink.MAVLink_command_ack_message(
                msg.command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for reply in followups:
            link.send(reply)

    def _malformed(self) -> Reply:
        self.counters["malformed_commands"] += 1
        return Result.DENIED, []

    def _arm_disarm(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if p[0] not in (0.0, 1.0):
            return self._malformed()
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            return self.commander.arm(now_s, self._state(), force), []
        return self.commander.disarm(now_s, self._state(), force), []

    def _takeoff(self, p: list[float], now_s: float, _: Streams) -> Reply:
        altitude = p[6] if math.isfinite(p[6]) else math.nan
        home_amsl = self.origin.to_global(self.commander.home_ned_m)[2]
        return self.commander.takeoff(now_s, self._state(), altitude, home_amsl), []

    def _do_set_mode(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if not all(math.isfinite(v) for v in p[:3]) or not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._malformed()
        try:
            mode = mode_from_main_sub(int(p[1]), int(p[2]))
        except ModeError:
            return self._malformed()
        return self.commander.set_mode(now_s, self._state(), mode), []

    def _set_mode_message(self, msg: Any, now_s: float) -> None:
        try:
            self.commander.set_mode(now_s, self._state(), mode_from_custom(msg.custom_mode))
        except ModeError:
            self.counters["malformed_commands"] += 1

    def _set_message_interval(self, p: list[float], now_s: float, streams: Streams) -> Reply:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return self._malformed()
        ok = streams.set_interval_us(int(p[0]), p[1])
        return (Result.ACCEPTED if ok else Result.UNSUPPORTED), []

    def _get_message_interval(self, p: list[float], now_s: float, streams: Streams) -> Reply:
        if not math.isfinite(p[0]) or int(p[0]) not in telemetry.BUILDERS:
            return Result.UNSUPPORTED, []
        interval = streams.interval_s(int(p[0]))
        interval_us = round(interval * 1e6) if interval > 0 else -1
        return Result.ACCEPTED, [mavlink.MAVLink_message_interval_message(int(p[0]), interval_us)]

    def _request_message(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if not math.isfinite(p[0]) or int(p[0]) not in telemetry.BUILDERS:
            return Result.UNSUPPORTED, []
        return Result.ACCEPTED, [telemetry.build(int(p[0]), self._snapshot())]

    def _set_home(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if p[0] == 1.0:
            self.commander.home_ned_m = self._state().position_ned_m.copy()
        elif all(math.isfinite(v) for v in p[4:7]) and abs(p[4]) <= 90 and abs(p[5]) <= 180:
            self.commander.home_ned_m = self.origin.to_local(p[4], p[5], p[6])
        else:
            return self._malformed()
        return Result.ACCEPTED, [telemetry.home_position(self._snapshot())]

    # ------------------------------------------------------------------ offboard

    def _setpoint(self, msg: Any, now_s: float) -> None:
        sp = LocalSetpoint(
            msg.coordinate_frame,
            msg.type_mask,
            (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
            msg.yaw,
            msg.yaw_rate,
        )
        try:
            target = to_target(sp, self._state())
        except SetpointError:
            self.counters["bad_setpoints"] += 1
            return
        self.counters["setpoints"] += 1
        self.commander.offboard_setpoint(now_s, target)

    # ------------------------------------------------------------------ parameters

    def _param_value(self, index: int) -> Any:
        name = Params.names()[index]
        spec = self.params.spec(name)
        return mavlink.MAVLink_param_value_message(
            name.encode(),
            encode_value(self.params[name], spec.kind),
            _PARAM_TYPE[spec.kind],
            len(Params.names()),
            index,
        )

    def _param_index(self, name: Any) -> int | None:
        text = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
        text = text.rstrip("\x00")
        names = Params.names()
        return names.index(text) if text in names else None

    def _param_read(self, link: UdpLink, msg: Any) -> None:
        names = Params.names()
        index = msg.param_index if 0 <= msg.param_index < len(names) else self._param_index(msg.param_id)
        if index is None:
            self.counters["unknown_params"] += 1
            return
        link.send(self._param_value(index))

    def _param_set(self, link: UdpLink, msg: Any) -> None:
        index = self._param_index(msg.param_id)
        if index is None:
            self.counters["unknown_params"] += 1
            return
        name = Params.names()[index]
        kind = self.params.spec(name).kind
        # MAVSDK and QGC send PX4 integers bytewise (type INT32); a REAL32 claim means a plain float
        value = (
            decode_value(msg.param_value, kind)
            if msg.param_type != mavlink.MAV_PARAM_TYPE_REAL32
            else float(msg.param_value)
        )
        try:
            self.params.set(name, value)
            self.counters["params_set"] += 1
        except ParamError:
            self.counters["params_rejected"] += 1
        link.send(self._param_value(index))
