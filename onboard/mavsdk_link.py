"""MAVSDK adapter: the only module in forkpath that imports mavsdk.

`MavsdkLink(url)` owns one native MAVSDK instance (mavsdk 4.x, `mavsdk.asyncio`) and the autopilot
system it finds. It offers external vision out (Mocap ODOMETRY), parameters (Param), raw messages
(MavlinkDirect, e.g. ESTIMATOR_STATUS) and the telemetry pose: LOCAL_POSITION_NED (position_velocity_ned)
combined with the newest ATTITUDE_QUATERNION. With VIO fused by the flight controller this is the
drone's odometry. Poses are stamped with the host clock (`time.time_ns()`) when they arrive, the
clock RealSense frames use with global time on; `map.camera_clock_offset_s` absorbs the rest.
The flight part (arm, takeoff, offboard position+velocity+acceleration setpoints, land) serves the pilot.

All methods are coroutines; run them on one event loop (the pose source runs a private loop in a
thread). Failures raise `MavsdkLinkError` with the URL named.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.mocap import (
    AngularVelocityBody,
    Covariance,
    MocapAsync,
    Odometry,
    PositionBody,
    Quaternion,
    SpeedBody,
)
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from common.frames import PoseNED


@dataclass(frozen=True)
class VisionOdometry:
    """An external-vision sample for the flight controller (see onboard/vio_bridge.py)."""

    time_usec: int  # host monotonic clock (MAVSDK's steady clock), microseconds
    position_m: tuple[float, float, float]  # local frame FRD/NED
    q_wxyz: tuple[float, float, float, float]  # body FRD -> local
    velocity_body_m_s: tuple[float, float, float]  # NaN = unknown
    pose_covariance: tuple[float, ...] | None  # 21 upper-right-triangle values; None = unknown
    velocity_covariance: tuple[float, ...] | None
    reset_counter: int
    quality_percent: int  # 0 unknown, 1..100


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
        self.mocap: Any = None
        self.param: Any = None
        self.direct: Any = None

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
        self.mocap = MocapAsync(self.system)
        self.param = ParamAsync(self.system)
        self.direct = MavlinkDirectAsync(self.system)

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
        self,
        north_m: float,
        east_m: float,
        down_m: float,
        north_m_s: float,
        east_m_s: float,
        yaw_rad: float,
        north_m_s2: float = 0.0,
        east_m_s2: float = 0.0,
    ) -> None:
        """One offboard position + velocity + acceleration (feed-forward) setpoint in local NED (MAVSDK repeats it
        at 20 Hz)."""
        yaw_deg = math.degrees(yaw_rad)
        await self._call(
            "offboard setpoint",
            self.offboard.set_position_velocity_acceleration_ned(
                PositionNedYaw(north_m, east_m, down_m, yaw_deg),
                VelocityNedYaw(north_m_s, east_m_s, 0.0, yaw_deg),
                AccelerationNed(north_m_s2, east_m_s2, 0.0),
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

    # ------------------------------------------------------------------ external vision, parameters, status

    async def send_vision_odometry(self, ev: VisionOdometry) -> None:
        """One external-vision sample as MAVLink ODOMETRY through MAVSDK's Mocap plugin (PX4 EKF2 fuses
        it per EKF2_EV_CTRL). MAVSDK converts `ev.time_usec` (host monotonic clock, microseconds)
        to the autopilot's clock with TIMESYNC."""

        def cov(values: tuple[float, ...] | None) -> Any:
            return Covariance(list(values) if values is not None else [math.nan])

        n, e, d = ev.position_m
        w, x, y, z = ev.q_wxyz
        vx, vy, vz = ev.velocity_body_m_s
        odom = Odometry(
            time_usec=ev.time_usec,
            frame_id=Odometry.MavFrame.LOCAL_FRD,
            position_body=PositionBody(n, e, d),
            q=Quaternion(w, x, y, z),
            speed_body=SpeedBody(vx, vy, vz),
            angular_velocity_body=AngularVelocityBody(math.nan, math.nan, math.nan),
            pose_covariance=cov(ev.pose_covariance),
            velocity_covariance=cov(ev.velocity_covariance),
            reset_counter=ev.reset_counter,
            estimator_type=Odometry.MavEstimatorType.VIO,
            quality_percent=ev.quality_percent,
        )
        await self._call("vision odometry", self.mocap.set_odometry(odom))

    async def get_param(self, name: str, kind: str) -> float:
        """A PX4 parameter ('i' INT32 or 'f' REAL32) through MAVSDK Param."""
        if kind == "i":
            return float(await self._call(f"get {name}", self.param.get_param_int(name)))
        return float(await self._call(f"get {name}", self.param.get_param_float(name)))

    async def set_param(self, name: str, kind: str, value: float) -> None:
        if kind == "i":
            await self._call(f"set {name}", self.param.set_param_int(name, int(value)))
        else:
            await self._call(f"set {name}", self.param.set_param_float(name, float(value)))

    async def next_message(self, name: str, timeout_s: float) -> dict[str, Any] | None:
        """The next MAVLink message `name` (e.g. "ESTIMATOR_STATUS") as its fields, None on time-out."""

        async def first() -> dict[str, Any]:
            async for msg in self.direct.subscribe_message(name):
                return dict(json.loads(msg.fields_json))
            return {}

        try:
            return await asyncio.wait_for(first(), timeout_s)
        except TimeoutError:
            return None

    async def health(self) -> Any:
        return await self._call("health", self.telemetry.health())

    async def battery(self) -> tuple[float, float]:
        """(voltage_v, remaining_percent) of the first battery."""
        b = await self._call("battery", self.telemetry.battery())
        return float(b.voltage_v), float(b.remaining_percent)

    async def close(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
        self._mavsdk = None
        self.system = None
        self.telemetry = None
        self.action = None
        self.offboard = None
        self.mocap = None
        self.param = None
        self.direct = None
