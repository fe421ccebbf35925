"""A minimal ground-side MAVLink endpoint (system 245, component 190, like MAVSDK and QGC).

For tests and debugging at the raw protocol level, where MAVSDK hides things (it refuses offboard
locally without a setpoint, and never stops its setpoint stream on its own). Not a flight API: the
onboard pilot uses MAVSDK.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from sim.autopilot.link import UdpLink, mavlink
from sim.autopilot.modes import FlightMode, mode_from_custom
from sim.autopilot.offboard import FRAME_LOCAL_NED

MASK_POSITION_YAW = 0x09F8  # what MAVSDK sends for set_position_ned


class MavlinkClient:
    """Listens on a UDP port (the autopilot's onboard or GCS port) and answers to whoever spoke."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1", system_id: int = 245, component_id: int = 190) -> None:
        self.link = UdpLink("client", (host, port), None, system_id, component_id, follow_sender=True)
        self.received: list[tuple[float, Any]] = []  # (monotonic time, message), everything seen
        self._pending: list[Any] = []  # arrived after the message a wait_for returned

    @property
    def port(self) -> int:
        return self.link.local_port

    def send(self, msg: Any) -> bool:
        return self.link.send(msg)

    def poll(self, timeout_s: float = 0.05) -> list[Any]:
        """Messages not yet handed out, waiting up to timeout_s if there are none."""
        if self._pending:
            msgs, self._pending = self._pending, []
            return msgs
        msgs = self.link.receive(timeout_s)
        now = time.monotonic()
        self.received.extend((now, m) for m in msgs)
        return msgs

    def message_rates_hz(self, seconds: float) -> dict[str, float]:
        """Messages per second of each type over the next `seconds` (what was queued before is dropped)."""
        self.poll(0.0)
        counts: dict[str, int] = {}
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for m in self.poll():
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        elapsed = time.monotonic() - t0
        return {k: v / elapsed for k, v in counts.items()}

    def wait_for(
        self, kind: str, predicate: Callable[[Any], bool] = lambda m: True, timeout_s: float = 5.0
    ) -> Any | None:
        """The first message of type `kind` (arriving from now on) that satisfies predicate."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            batch = self.poll(min(0.05, max(deadline - time.monotonic(), 0.0)))
            for i, msg in enumerate(batch):
                if msg.get_type() == kind and predicate(msg):
                    self._pending = batch[i + 1 :] + self._pending
                    return msg
        return None

    def command(
        self, command: int, *params: float, target_system: int = 1, target_component: int = 1, timeout_s: float = 2.0
    ) -> int | None:
        """Send COMMAND_LONG and return the ACK's MAV_RESULT (None if no ACK came)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p))
        ack = self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s)
        return None if ack is None else int(ack.result)

    def set_mode(self, mode: FlightMode) -> int | None:
        main, sub = mode.value
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def arm(self, arm: bool = True, force: bool = False) -> int | None:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, 21196.0 if force else 0.0)

    def send_position_setpoint(self, north_m: float, east_m: float, down_m: float, yaw_rad: float = 0.0) -> None:
        self.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, FRAME_LOCAL_NED, MASK_POSITION_YAW, north_m, east_m, down_m, 0, 0, 0, 0, 0, 0, yaw_rad, 0
            )
        )

    def wait_mode(self, predicate: Callable[[FlightMode], bool], timeout_s: float = 5.0) -> FlightMode | None:
        """Wait for a heartbeat from the autopilot whose mode satisfies predicate."""
        hb = self.wait_for(
            "HEARTBEAT", lambda m: m.get_srcComponent() == 1 and predicate(mode_from_custom(m.custom_mode)), timeout_s
        )
        return None if hb is None else mode_from_custom(hb.custom_mode)

    def param(self, name: str, timeout_s: float = 2.0) -> Any | None:
        self.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        return self.wait_for("PARAM_VALUE", lambda m: m.param_id == name, timeout_s)

    def close(self) -> None:
        self.link.close()
