"""Inbound MAVLink handling of the mock autopilot: commands, parameters, offboard setpoints.

Rules obeyed here (PX4's mavlink_receiver / commander, as MAVSDK relies on them):
- Messages addressed to another system, and commands addressed to another component, are ignored
  and counted. Broadcast (target 0) is for us.
- Every COMMAND_LONG / COMMAND_INT gets exactly one COMMAND_ACK, sent to its sender; unknown commands
  get UNSUPPORTED at once so that MAVSDK does not wait for its retries. Malformed parameters get
  DENIED. Requested messages are sent right after the ACK.
- PARAM_SET answers with PARAM_VALUE (the new value, or the unchanged one if the value is refused);
  unknown names get no answer, like PX4.
- Command parameters: NaN means "default / keep" (MAVLink); an infinite parameter is never a value
  and gets DENIED. In COMMAND_INT, x or y = INT32_MAX means "not set" (NaN).
- SET_MESSAGE_INTERVAL: PX4 refuses HEARTBEAT (its rate is fixed) and unknown messages with FAILED
  (mavlink_receiver.cpp set_message_interval returns an error, the command answers FAILED).
- Missions (mission.py), FTP (ftp.py), MANUAL_CONTROL (virtual RC) and SET_ATTITUDE_TARGET are handled
  here too; QGroundControl's connect probes (REQUEST_PROTOCOL_VERSION, PREFLIGHT_STORAGE,
  RUN_PREARM_CHECKS) are answered like PX4 does.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import astuple
from typing import Any

import numpy as np

from sim.autopilot import ftp, telemetry
from sim.autopilot import mission as msn
from sim.autopilot.commander import Commander, Result
from sim.autopilot.dynamics import RigidState
from sim.autopilot.estimator import Estimator, EvSample
from sim.autopilot.link import UdpLink, mavlink
from sim.autopilot.modes import FlightMode, ModeError, mode_from_custom, mode_from_main_sub
from sim.autopilot.navigator import Sticks
from sim.autopilot.offboard import (
    AttitudeSetpoint,
    LocalSetpoint,
    SetpointError,
    attitude_to_target,
    to_target,
)
from sim.autopilot.params import ParamError, Params, decode_value, encode_value
from sim.autopilot.telemetry import Origin, Snapshot, Streams

TIMESYNC_MAX_RTT_S = 0.05  # PX4 drops timesync samples with a longer round trip (10 ms there; loaded CI here)
SYSTEM_ID = 1
COMPONENT_ID = 1
FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that overrides the checks
_PARAM_TYPE = {"f": mavlink.MAV_PARAM_TYPE_REAL32, "i": mavlink.MAV_PARAM_TYPE_INT32}
INT32_MAX = 2**31 - 1
REPOSITION_CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE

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
        estimator: Estimator | None = None,
    ) -> None:
        self.commander = commander
        self.estimator = estimator
        self.timesync_offset_s: dict[str, float] = {}  # per link: our clock minus the peer's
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
            mavlink.MAV_CMD_DO_REPOSITION: self._reposition,
            mavlink.MAV_CMD_DO_ORBIT: self._orbit,
            mavlink.MAV_CMD_MISSION_START: self._mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._set_mission_current,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: lambda p, now, _: (
                Result.ACCEPTED,
                [telemetry.protocol_version()],
            ),
            # PX4 answers these during QGroundControl's connect: parameters live in RAM here, so
            # load/save are accepted no-ops; the pre-arm checks run all the time (SYS_STATUS follows).
            mavlink.MAV_CMD_PREFLIGHT_STORAGE: lambda p, now, _: (
                (Result.ACCEPTED, []) if p[0] in (0.0, 1.0) else self._malformed()
            ),
            mavlink.MAV_CMD_RUN_PREARM_CHECKS: lambda p, now, _: (
                Result.ACCEPTED,
                [telemetry.sys_status(self._snapshot())],
            ),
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
                else:
                    self._timesync_reply(link, msg, now_s)
            elif kind.startswith("MISSION_"):
                self._mission_message(link, msg, now_s)
            elif kind == "FILE_TRANSFER_PROTOCOL":
                self._ftp(link, msg)
            elif kind == "MANUAL_CONTROL":
                self._manual_control(msg, now_s)
            elif kind == "PING":
                if msg.target_system == 0:  # a request (MAVSDK measures link latency with these)
                    link.send(
                        mavlink.MAVLink_ping_message(
                            msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                    )
            elif kind == "HEARTBEAT":
                self.counters["peer_heartbeats"] += 1
            elif kind == "SET_ATTITUDE_TARGET":
                self._attitude_setpoint(msg, now_s)
            elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
                self.counters["unsupported_setpoints"] += 1
            elif kind in ("ODOMETRY", "VISION_POSITION_ESTIMATE"):
                self._external_vision(link, msg, now_s)
            else:
                self.counters[f"ignored_{kind}"] += 1
        except Exception:  # a handler bug must never stop the autopilot; count it and go on
            self.counters["handler_errors"] += 1

    # ------------------------------------------------------------------ commands

    def _command(self, link: UdpLink, streams: Streams, msg: Any, now_s: float) -> None:
        if msg.target_component not in (0, COMPONENT_ID):
            self.counters["ignored_other_component"] += 1
            return
        if msg.get_type() == "COMMAND_INT":  # x, y are lat/lon * 1e7; INT32_MAX = not set
            x = math.nan if msg.x == INT32_MAX else msg.x * 1e-7
            y = math.nan if msg.y == INT32_MAX else msg.y * 1e-7
            params = [msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z]
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        handler = self._commands.get(msg.command)
        followups: list[Any] = []
        if handler is None:
            result = Result.UNSUPPORTED
            self.counters["unsupported_commands"] += 1
        elif any(math.isinf(v) for v in params):
            result, _ = self._malformed()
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
        # MAVSDK sends every parameter NaN (PX4 then takes MIS_TAKEOFF_ALT); param7 is AMSL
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
        if int(p[0]) == telemetry.ID["HEARTBEAT"]:
            return Result.FAILED, []  # PX4: the heartbeat cannot be stopped or re-timed
        ok = streams.set_interval_us(int(p[0]), p[1])
        return (Result.ACCEPTED if ok else Result.FAILED), []

    def _get_message_interval(self, p: list[float], now_s: float, streams: Streams) -> Reply:
        if not math.isfinite(p[0]) or int(p[0]) not in telemetry.BUILDERS:
            return Result.UNSUPPORTED, []
        interval = streams.interval_s(int(p[0]))
        interval_us = round(interval * 1e6) if interval > 0 else -1
        return Result.ACCEPTED, [mavlink.MAVLink_message_interval_message(int(p[0]), interval_us)]

    def _request_message(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if math.isfinite(p[0]) and int(p[0]) == telemetry.PROTOCOL_VERSION_ID:
            return Result.ACCEPTED, [telemetry.protocol_version()]
        if not math.isfinite(p[0]) or int(p[0]) not in telemetry.BUILDERS:
            # COMPONENT_INFORMATION / COMPONENT_METADATA / CURRENT_EVENT_SEQUENCE land here: no metadata
            # files and no events service, so clients fall back to STATUSTEXT and their built-in tables.
            return Result.UNSUPPORTED, []
        msg = telemetry.build(int(p[0]), self._snapshot())
        return (Result.ACCEPTED, [msg]) if msg is not None else (Result.FAILED, [])

    # ------------------------------------------------------------------ navigation commands

    def _global_to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray | None:
        """Command position -> NED with NaN kept per axis (NaN = keep current). None if out of range."""
        if (math.isfinite(lat_deg) and abs(lat_deg) > 90) or (math.isfinite(lon_deg) and abs(lon_deg) > 180):
            return None
        out = np.full(3, np.nan)
        if math.isfinite(lat_deg) and math.isfinite(lon_deg):
            out[:2] = self.origin.to_local(lat_deg, lon_deg, 0.0)[:2]
        if math.isfinite(alt_m):
            # PX4 reads param7 / z of these commands as AMSL whatever the COMMAND_INT frame says;
            # MAVSDK's do_orbit relies on it (it sends frame GLOBAL_RELATIVE_ALT with an AMSL altitude).
            out[2] = self.origin.alt_amsl_m - alt_m
        return out

    def _reposition(self, p: list[float], now_s: float, _: Streams) -> Reply:
        """DO_REPOSITION: p1 ground speed (<= 0 / NaN default), p2 flags, p4 yaw rad (NaN: face the goal),
        p5/p6 lat/lon, p7 altitude (NaN: keep). MAVSDK's goto_location sends yaw in radians, as PX4 reads it."""
        goal = self._global_to_local(p[4], p[5], p[6])
        if goal is None:
            return self._malformed()
        return self.commander.reposition(now_s, self._state(), goal, p[0], p[3]), []

    def _orbit(self, p: list[float], now_s: float, _: Streams) -> Reply:
        """DO_ORBIT: p1 radius m (negative: counter-clockwise), p2 speed m/s, p3 yaw behaviour,
        p4 orbits (ignored: orbits until another mode), p5/p6 centre, p7 altitude; NaN = keep/default."""
        centre = self._global_to_local(p[4], p[5], p[6])
        if centre is None:
            return self._malformed()
        return self.commander.orbit(now_s, self._state(), centre, p[0], p[1], p[2]), []

    def _mission_start(self, p: list[float], now_s: float, _: Streams) -> Reply:
        """MISSION_START: p1 first item (NaN / out of range: the current one)."""
        items = self.commander.plans.plans[msn.MissionType.MISSION]
        if math.isfinite(p[0]) and 0 <= int(p[0]) < len(items):
            self.commander.plans.set_current(int(p[0]))
        if not self.commander.armed:
            return Result.DENIED, []
        return self.commander.start_mission(now_s, self._state()), []

    def _set_mission_current(self, p: list[float], now_s: float, _: Streams) -> Reply:
        if not math.isfinite(p[0]):
            return self._malformed()
        try:
            self.commander.plans.set_current(int(p[0]))
        except msn.MissionError:
            return self._malformed()
        return Result.ACCEPTED, [telemetry.mission_current(self._snapshot())]

    # ------------------------------------------------------------------ missions

    def _mission_message(self, link: UdpLink, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            self.counters["ignored_other_component"] += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        plans = self.commander.plans
        try:
            if kind == "MISSION_ACK":  # the end of a download; nothing to do
                self.counters["mission_acks_received"] += 1
                return
            if kind == "MISSION_SET_CURRENT":
                plans.set_current(int(msg.seq))
                link.send(telemetry.mission_current(self._snapshot()))
                return
            if kind == "MISSION_ITEM_REACHED" or kind == "MISSION_CURRENT":
                self.counters[f"ignored_{kind}"] += 1
                return
            mtype = plans.mission_type(getattr(msg, "mission_type", 0))
            if kind == "MISSION_REQUEST_LIST":
                link.send(mavlink.MAVLink_mission_count_message(*src, len(plans.plans[mtype]), int(mtype)))
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                link.send(self._item_int(src, plans.get(mtype, int(msg.seq))))
            elif kind == "MISSION_CLEAR_ALL":
                if mtype == msn.MissionType.MISSION and self.commander.mode == FlightMode.MISSION:
                    raise msn.MissionError(msn.MissionResult.DENIED, "cannot clear the mission being flown")
                plans.clear(mtype)
                self._after_plan_change(mtype)
                link.send(mavlink.MAVLink_mission_ack_message(*src, msn.MissionResult.ACCEPTED, int(mtype)))
            elif kind == "MISSION_COUNT":
                if plans.begin_upload(mtype, int(msg.count), src, now_s):
                    link.send(mavlink.MAVLink_mission_request_int_message(*src, 0, int(mtype)))
                else:
                    self._after_plan_change(mtype)
                    link.send(mavlink.MAVLink_mission_ack_message(*src, msn.MissionResult.ACCEPTED, int(mtype)))
            elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                self._receive_item(link, src, msg, mtype, now_s)
            else:
                self.counters[f"ignored_{kind}"] += 1
        except msn.MissionError as exc:
            self.counters["mission_errors"] += 1
            mtype_value = getattr(msg, "mission_type", 0)
            link.send(mavlink.MAVLink_mission_ack_message(*src, int(exc.result), mtype_value & 0xFF))

    def _receive_item(
        self, link: UdpLink, src: tuple[int, int], msg: Any, mtype: msn.MissionType, now_s: float
    ) -> None:
        if msg.get_type() == "MISSION_ITEM":  # float lat/lon degrees for positional items
            positional = int(msg.command) in msn.POSITIONAL
            x = round(msg.x * 1e7) if positional and math.isfinite(msg.x) else 0
            y = round(msg.y * 1e7) if positional and math.isfinite(msg.y) else 0
            if positional and not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                raise msn.MissionError(msn.MissionResult.INVALID_PARAM5_X, "latitude/longitude is not a number")
        else:
            x, y = int(msg.x), int(msg.y)
        item = msn.Item(
            int(msg.seq),
            int(msg.frame),
            int(msg.command),
            int(msg.current),
            int(msg.autocontinue),
            float(msg.param1),
            float(msg.param2),
            float(msg.param3),
            float(msg.param4),
            x,
            y,
            float(msg.z),
            int(mtype),
        )
        next_seq = self.commander.plans.receive_item(item, now_s)
        if next_seq is not None:
            link.send(mavlink.MAVLink_mission_request_int_message(*src, next_seq, int(mtype)))
            return
        self._after_plan_change(mtype)
        self.counters["missions_uploaded"] += 1
        link.send(mavlink.MAVLink_mission_ack_message(*src, msn.MissionResult.ACCEPTED, int(mtype)))

    def _after_plan_change(self, mtype: msn.MissionType) -> None:
        if mtype == msn.MissionType.FENCE:
            self.commander.load_fence()

    @staticmethod
    def _item_int(dst: tuple[int, int], it: msn.Item) -> Any:
        return mavlink.MAVLink_mission_item_int_message(dst[0], dst[1], *astuple(it))  # Item keeps the field order

    # ------------------------------------------------------------------ FTP, virtual RC

    def _ftp(self, link: UdpLink, msg: Any) -> None:
        if msg.target_component not in (0, COMPONENT_ID):
            self.counters["ignored_other_component"] += 1
            return
        try:
            request = ftp.decode(msg.payload)
        except ftp.FtpError:
            self.counters["ftp_bad_payloads"] += 1
            return
        if request.opcode in (ftp.Op.ACK, ftp.Op.NAK):
            return  # replies are not for a server
        self.counters["ftp_requests"] += 1
        link.send(
            mavlink.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), ftp.encode(ftp.answer(request))
            )
        )

    def _manual_control(self, msg: Any, now_s: float) -> None:
        """MANUAL_CONTROL: x pitch, y roll, r yaw in [-1000, 1000]; z throttle in [0, 1000] (INT16_MAX =
        axis not used: centred). PX4 clamps out-of-range values; so does this."""
        if msg.target != SYSTEM_ID:
            self.counters["ignored_other_system"] += 1
            return

        def axis(raw: int, low: float, centre: float) -> float:
            return centre if raw == 32767 else min(max(raw / 1000.0, low), 1.0)

        sticks = Sticks(
            pitch=axis(msg.x, -1.0, 0.0),
            roll=axis(msg.y, -1.0, 0.0),
            throttle=axis(msg.z, 0.0, 0.5),
            yaw=axis(msg.r, -1.0, 0.0),
        )
        self.counters["manual_control"] += 1
        self.commander.manual_control(now_s, sticks)

    def _attitude_setpoint(self, msg: Any, now_s: float) -> None:
        if msg.target_component not in (0, COMPONENT_ID):
            self.counters["ignored_other_component"] += 1
            return
        sp = AttitudeSetpoint(
            msg.type_mask, tuple(msg.q), (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust
        )
        try:
            target = attitude_to_target(sp, self.params["MPC_THR_HOVER"])
        except SetpointError:
            self.counters["bad_setpoints"] += 1
            return
        self.counters["attitude_setpoints"] += 1
        self.commander.offboard_setpoint(now_s, target)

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

    # ------------------------------------------------------------------ time synchronisation

    def _timesync_reply(self, link: UdpLink, msg: Any, now_s: float) -> None:
        """An answer to our TIMESYNC request (ts1 = our request's time): the peer's clock offset.

        PX4's Timesync: samples with a round trip over TIMESYNC_MAX_RTT_S are dropped; the offset is
        smoothed; remote stamps are converted only once it has converged (else: arrival time)."""
        sent_s = msg.ts1 * 1e-9
        rtt_s = now_s - sent_s
        if not 0.0 <= rtt_s <= TIMESYNC_MAX_RTT_S:
            self.counters["timesync_rejected"] += 1
            return
        offset_s = (sent_s + now_s) / 2.0 - msg.tc1 * 1e-9  # ours minus theirs
        old = self.timesync_offset_s.get(link.name)
        self.timesync_offset_s[link.name] = offset_s if old is None else old + 0.3 * (offset_s - old)
        self.counters["timesync_samples"] += 1

    def timesync_request(self, now_s: float) -> Any:
        return mavlink.MAVLink_timesync_message(0, int(now_s * 1e9))

    # ------------------------------------------------------------------ external vision

    def _external_vision(self, link: UdpLink, msg: Any, now_s: float) -> None:
        """ODOMETRY / VISION_POSITION_ESTIMATE -> an EV sample, as PX4's mavlink_receiver reads them.

        ODOMETRY: frame_id MAV_FRAME_LOCAL_NED or MAV_FRAME_LOCAL_FRD, estimator type VISION, VIO or
        UNKNOWN (legacy) go to EKF2; MOCAP goes to vehicle_mocap_odometry, which EKF2 does not read;
        anything else is refused. time_usec is the sample time in the sender's clock, converted
        with the link's TIMESYNC offset as PX4 does; before that has converged (or for 0): arrival."""
        if self.estimator is None:
            return
        if msg.get_type() == "ODOMETRY":
            if msg.frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
                self.counters["ev_bad_frame"] += 1
                return
            if msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_MOCAP:
                self.counters["ev_mocap_not_fused"] += 1
                return
            if msg.estimator_type not in (
                mavlink.MAV_ESTIMATOR_TYPE_VISION,
                mavlink.MAV_ESTIMATOR_TYPE_VIO,
                mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN,
            ):
                self.counters["ev_bad_estimator_type"] += 1
                return
            q = [float(v) for v in msg.q]
            yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            cov = [float(v) for v in msg.pose_covariance]
            quality = int(msg.quality)
            reset = int(msg.reset_counter)
        else:
            yaw = float(msg.yaw)
            cov = [float(v) for v in msg.covariance]
            quality = 0
            reset = int(msg.reset_counter)
        unknown = not math.isfinite(cov[0])
        var = np.array([math.nan] * 3 if unknown else [cov[0], cov[6], cov[11]], dtype=np.float64)
        var = np.where(np.isfinite(var) & (var > 0), var, np.nan)
        yaw_var = math.nan if unknown else cov[20]
        offset = self.timesync_offset_s.get(link.name)
        time_s = msg.time_usec * 1e-6 + offset if msg.time_usec > 0 and offset is not None else now_s
        sample = EvSample(time_s, np.array([msg.x, msg.y, msg.z], dtype=np.float64), yaw, var, yaw_var, reset, quality)
        self.counters["ev_received"] += 1
        self.estimator.fuse(now_s, sample)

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
