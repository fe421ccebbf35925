"""MAVSDK adapter: the only module in forkpath that imports mavsdk.

`MavsdkLink(url)` owns one native MAVSDK instance (mavsdk 4.x, `mavsdk.asyncio`) and the autopilot
system it finds. For now it offers the telemetry pose: LOCAL_POSITION_NED (position_velocity_ned)
combined with the newest ATTITUDE_QUATERNION. With VIO fused by the flight controller this is the
drone's odometry. Poses are stamped with the host clock (`time.time_ns()`) when they arrive, the
clock RealSense frames use with global time on; `map.camera_clock_offset_s` absorbs the rest.
The flight part (arm, takeoff, offboard position+velocity setpoints, land) serves the pilot.

All methods are coroutines; run them on one event loop (the pose source runs a private loop in a
thread). Failures raise `MavsdkLinkError` with the URL named.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from common.frames import PoseNED


class MavsdkLinkError(RuntimeError):
    """The flight controller could not be reached or stopped answering."""


class MavsdkLink:
    """A MAVSDK connection to one autopilot, e.g. `MavsdkLink("udpin://127.0.0.1:14540")`."""

    def __init__(self, url: str) -> None:
        self.url = url
        self._mavsdk: Any = None
        self.system: Any = None
        self.telemetry: Any = None
        self.action: Any = None
        self.offboard: Any = None

    async def connect(self, timeout_s: float = 10.0) -> None:
        """Open the link and wait for the autopilot (system 1, component 1) to show up."""
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.url)
            self.system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        except MavsdkError as exc:
            await self.close()
            raise MavsdkLinkError(f"cannot open MAVSDK connection {self.url}: {exc}") from None
        if self.system is None:
            await self.close()
            raise MavsdkLinkError(f"no autopilot answered on {self.url} within {timeout_s:.0f} s")
        self.telemetry = TelemetryAsync(self.system)
        self.action = ActionAsync(self.system)
        self.offboard = OffboardAsync(self.system)

    async def poses(self) -> AsyncIterator[tuple[int, PoseNED]]:
        """Yield (host stamp_ns, pose) for every local-position update, with the newest attitude."""
        if self.telemetry is None:
            raise MavsdkLinkError("connect() first")
        latest_q: list[tuple[float, float, float, float] | None] = [None]

        async def follow_attitude() -> None:
            async for q in self.telemetry.subscribe_attitude_quaternion():
                latest_q[0] = (float(q.w), float(q.x), float(q.y), float(q.z))

        attitude_task = asyncio.create_task(follow_attitude())
        try:
            async for pv in self.telemetry.subscribe_position_velocity_ned():
                q = latest_q[0]
                if q is None or not all(math.isfinite(v) for v in q):
                    continue  # no attitude yet: a position alone is not a pose
                p = pv.position
                yield time.time_ns(), PoseNED(float(p.north_m), float(p.east_m), float(p.down_m), q)
        finally:
            attitude_task.cancel()

    # ------------------------------------------------------------------ flight (the pilot's side)

    async def _call(self, what: str, coro: Any) -> Any:
        try:
            return await coro
        except MavsdkError as exc:
            raise MavsdkLinkError(f"{what} failed on {self.url}: {exc}") from None
        except Exception as exc:  # plugin errors (ActionError, OffboardError) share no base with MavsdkError
            raise MavsdkLinkError(f"{what} failed on {self.url}: {exc}") from None

    async def wait_ready(self, timeout_s: float = 20.0) -> None:
        """Wait until the autopilot reports a valid local position and is armable."""
        end = time.monotonic() + timeout_s
        async for health in self.telemetry.subscribe_health():
            if health.is_local_position_ok and health.is_armable:
                return
            if time.monotonic() > end:
                raise MavsdkLinkError(
                    f"autopilot on {self.url} not ready (local position / armable) in {timeout_s:.0f} s"
                )

    async def position_ned(self) -> tuple[float, float, float, float, float]:
        """Newest (north_m, east_m, down_m, north_m_s, east_m_s) from LOCAL_POSITION_NED."""
        pv = await self._call("position", self.telemetry.position_velocity_ned())
        return (
            float(pv.position.north_m),
            float(pv.position.east_m),
            float(pv.position.down_m),
            float(pv.velocity.north_m_s),
            float(pv.velocity.east_m_s),
        )

    async def yaw_rad(self) -> float:
        """Newest heading from ATTITUDE (radians, 0 = north, clockwise positive)."""
        euler = await self._call("attitude", self.telemetry.attitude_euler())
        return math.radians(float(euler.yaw_deg))

    async def flight_mode(self) -> str:
        return str((await self._call("flight mode", self.telemetry.flight_mode())).name)

    async def arm_and_takeoff(self, altitude_m: float, timeout_s: float = 30.0) -> None:
        """Arm, take off to `altitude_m` above home and wait until there (PX4: then HOLD)."""
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(altitude_m))
        await self._call("arm", self.action.arm())
        await self._call("takeoff", self.action.takeoff())
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            down_m = (await self.position_ned())[2]
            if -down_m > altitude_m - 0.1:
                return
            await asyncio.sleep(0.1)
        raise MavsdkLinkError(f"takeoff to {altitude_m:.1f} m not reached in {timeout_s:.0f} s")

    async def set_setpoint(
        self, north_m: float, east_m: float, down_m: float, north_m_s: float, east_m_s: float, yaw_rad: float
    ) -> None:
        """One offboard position + velocity setpoint in local NED (MAVSDK repeats it at 20 Hz)."""
        yaw_deg = math.degrees(yaw_rad)
        await self._call(
            "offboard setpoint",
            self.offboard.set_position_velocity_ned(
                PositionNedYaw(north_m, east_m, down_m, yaw_deg), VelocityNedYaw(north_m_s, east_m_s, 0.0, yaw_deg)
            ),
        )

    async def start_offboard(self) -> None:
        """Switch to OFFBOARD; a setpoint must have been set first (PX4 refuses otherwise)."""
        await self._call("offboard start", self.offboard.start())

    async def stop_offboard(self) -> None:
        await self._call("offboard stop", self.offboard.stop())

    async def land_and_wait(self, timeout_s: float = 30.0) -> None:
        """Land and wait for the autopilot's auto-disarm."""
        await self._call("land", self.action.land())
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if not await self._call("armed", self.telemetry.armed()):
                return
            await asyncio.sleep(0.2)
        raise MavsdkLinkError(f"vehicle did not land and disarm within {timeout_s:.0f} s")

    async def close(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
        self._mavsdk = None
        self.system = None
        self.telemetry = None
        self.action = None
        self.offboard = None
