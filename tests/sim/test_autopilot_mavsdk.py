"""The mock autopilot flown by the real MAVSDK 4.x (`mavsdk.asyncio`) over UDP on 127.0.0.1.

One autopilot per test on free ports. Flows: the issue's full mission (takeoff, offboard square,
velocity and position+velocity legs, hold, land, auto-disarm), the published MAVSDK-Python example
flows (takeoff_and_land, offboard_position_ned, offboard_velocity_ned, telemetry) with the 4.x API,
parameters, an unsupported command, telemetry rates and an offboard loss seen from a GCS link.
"""

import asyncio
import math
import socket
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    OffboardError,
    OffboardResult,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from common.config import AutopilotConfig
from sim.autopilot import MockAutopilot

pytestmark = pytest.mark.slow  # real-time flights: about 100 s for the file
CORNER_TOLERANCE_M = 0.2


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Drone:
    """MAVSDK plugins of one connected system, plus the autopilot's true state for cross-checks."""

    def __init__(self, ap: MockAutopilot, system: Any) -> None:
        self.ap = ap
        self.ap_system = system  # for the other plugins (mission, geofence, manual control ...)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.param = ParamAsync(system)

    async def first(
        self,
        stream: Callable[[], AsyncIterator[Any]],
        predicate: Callable[[Any], bool] = lambda v: True,
        timeout_s: float = 20.0,
    ) -> Any:
        """The first value of a telemetry subscription that satisfies predicate (fails on timeout)."""

        async def scan() -> Any:
            async for value in stream():
                if predicate(value):
                    return value

        return await asyncio.wait_for(scan(), timeout_s)

    async def position(self) -> np.ndarray:
        pv = await self.first(self.telemetry.subscribe_position_velocity_ned)
        return np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])

    async def reach(
        self, ned: tuple[float, float, float], tolerance_m: float = CORNER_TOLERANCE_M, timeout_s: float = 25.0
    ) -> None:
        target = np.array(ned)

        def near(pv: Any) -> bool:
            p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            return float(np.linalg.norm(p - target)) < tolerance_m

        await self.first(self.telemetry.subscribe_position_velocity_ned, near, timeout_s)
        assert np.linalg.norm(self.ap.true_state()[0] - target) < tolerance_m + 0.05

    async def wait_healthy(self) -> None:
        await self.first(
            self.telemetry.subscribe_health,
            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
        )

    async def takeoff(self, altitude_m: float) -> None:
        await self.wait_healthy()
        await self.action.set_takeoff_altitude(altitude_m)
        await self.action.arm()
        await self.action.takeoff()
        await self.first(self.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD)


@asynccontextmanager
async def connected(params: dict[str, float] | None = None, **cfg: Any) -> AsyncIterator[Drone]:
    port = free_udp_port()
    ap = MockAutopilot(AutopilotConfig(onboard_port=port, **cfg), params).start()
    try:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=30.0)
            assert system is not None, "MAVSDK found no autopilot"
            yield Drone(ap, system)
    finally:
        ap.stop()


def fly(flow: Callable[[], Coroutine[Any, Any, None]]) -> None:
    asyncio.run(flow())


@pytest.mark.timeout(150)
def test_full_mission() -> None:
    async def flow() -> None:
        async with connected({"MIS_TAKEOFF_ALT": 2.5}) as d:
            await d.wait_healthy()
            assert await d.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
            await d.action.set_takeoff_altitude(1.5)  # sets MIS_TAKEOFF_ALT
            assert d.ap.params["MIS_TAKEOFF_ALT"] == pytest.approx(1.5)
            await d.action.arm()
            assert await d.first(d.telemetry.subscribe_armed, lambda a: a)
            await d.action.takeoff()
            await d.first(d.telemetry.subscribe_landed_state, lambda s: s == LandedState.IN_AIR)
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD)
            assert -(await d.position())[2] == pytest.approx(1.5, abs=0.1)

            await d.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.5, 0.0))
            await d.offboard.start()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0)
            for north, east in ((2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)):  # position square
                await d.offboard.set_position_ned(PositionNedYaw(north, east, -1.5, 0.0))
                await d.reach((north, east, -1.5))

            await d.offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))  # velocity leg
            await asyncio.sleep(3.0)
            pv = await d.first(d.telemetry.subscribe_position_velocity_ned)
            assert pv.velocity.north_m_s == pytest.approx(0.5, abs=0.05)
            assert pv.position.north_m > 0.9 and abs(pv.position.down_m + 1.5) < 0.1

            await d.offboard.set_position_velocity_ned(
                PositionNedYaw(3.0, 1.0, -2.0, 30.0),  # position+velocity
                VelocityNedYaw(0.0, 0.0, 0.0, 30.0),
            )
            await d.reach((3.0, 1.0, -2.0))
            q = await d.first(d.telemetry.subscribe_attitude_quaternion)
            yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
            assert yaw == pytest.approx(math.radians(30.0), abs=0.05)  # MAVSDK yaw_deg -> radians

            await d.offboard.stop()  # -> Hold
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 5.0)
            await d.action.hold()
            here = await d.position()
            await asyncio.sleep(1.0)
            assert np.linalg.norm(await d.position() - here) < 0.3

            await d.action.land()
            await d.first(d.telemetry.subscribe_landed_state, lambda s: s == LandedState.LANDING, 5.0)
            await d.first(d.telemetry.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 20.0)
            await d.first(d.telemetry.subscribe_armed, lambda a: not a, 10.0)  # auto-disarm
            assert d.ap.true_state()[0][2] == pytest.approx(0.0, abs=0.01)

    fly(flow)


@pytest.mark.timeout(90)
def test_example_takeoff_and_land() -> None:
    """MAVSDK-Python examples/takeoff_and_land.py: health, arm, takeoff, wait, land."""

    async def flow() -> None:
        async with connected({"COM_DISARM_LAND": 0.5}) as d:
            await d.wait_healthy()
            await d.action.arm()
            await d.action.takeoff()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD)  # the example sleeps
            assert -(await d.position())[2] == pytest.approx(2.5, abs=0.15)  # PX4's MIS_TAKEOFF_ALT
            await d.action.land()
            await d.first(d.telemetry.subscribe_in_air, lambda in_air: not in_air, 20.0)
            await d.first(d.telemetry.subscribe_armed, lambda a: not a, 10.0)

    fly(flow)


@pytest.mark.timeout(90)
def test_example_offboard_position_ned() -> None:
    """examples/offboard_position_ned.py: arm on the ground, initial setpoint, start, waypoints, stop."""

    async def flow() -> None:
        async with connected() as d:
            await d.wait_healthy()
            await d.action.arm()
            await d.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
            await d.offboard.start()
            for north, east, down, yaw_deg in (
                (0.0, 0.0, -5.0, 0.0),
                (5.0, 0.0, -5.0, 90.0),
                (5.0, 10.0, -5.0, 90.0),
                (0.0, 10.0, 0.0, 180.0),
            ):
                await d.offboard.set_position_ned(PositionNedYaw(north, east, down, yaw_deg))
                await d.reach((north, east, down), timeout_s=15.0)  # the example sleeps 10-15 s
            heading = await d.first(d.telemetry.subscribe_heading)
            assert heading.heading_deg == pytest.approx(180.0, abs=3.0)
            await d.first(d.telemetry.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 10.0)
            await d.offboard.stop()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 5.0)

    fly(flow)


@pytest.mark.timeout(90)
def test_example_offboard_velocity_ned() -> None:
    """examples/offboard_velocity_ned.py: velocity + yaw setpoints, shorter legs."""

    async def flow() -> None:
        async with connected() as d:
            await d.wait_healthy()
            await d.action.arm()
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await d.offboard.start()
            legs = ((0.0, 0.0, -2.0, 0.0), (2.0, 0.0, 0.0, 90.0), (-2.0, 0.0, 0.0, 270.0), (0.0, -2.0, 0.0, 90.0))
            for i, (vn, ve, vd, yaw_deg) in enumerate(legs):
                await d.offboard.set_velocity_ned(VelocityNedYaw(vn, ve, vd, yaw_deg))
                await asyncio.sleep(1.5 if i == 0 else 2.2)  # the example: 4 s each
                v = (await d.first(d.telemetry.subscribe_position_velocity_ned)).velocity
                assert (v.north_m_s, v.east_m_s, v.down_m_s) == pytest.approx((vn, ve, vd), abs=0.1)
            euler = await d.first(d.telemetry.subscribe_attitude_euler)
            assert 30.0 < euler.yaw_deg < 150.0  # turning back east at MPC_YAWRAUTO_MAX = 45 deg/s
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 1.0, 0.0))
            await d.first(d.telemetry.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, 20.0)
            await d.offboard.stop()

    fly(flow)


@pytest.mark.timeout(60)
def test_example_telemetry() -> None:
    """examples/telemetry.py: battery, gps_info, in_air, position all produce values."""

    async def flow() -> None:
        async with connected() as d:
            battery = await d.first(d.telemetry.subscribe_battery)
            assert battery.remaining_percent == pytest.approx(100.0) and battery.voltage_v == pytest.approx(
                16.2, abs=0.01
            )
            gps = await d.first(d.telemetry.subscribe_gps_info)
            assert gps.num_satellites >= 8 and "3D" in str(gps.fix_type) or int(gps.fix_type) == 3
            assert await d.first(d.telemetry.subscribe_in_air) is False
            pos = await d.first(d.telemetry.subscribe_position)
            assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-6)
            assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
            assert await d.first(d.telemetry.subscribe_flight_mode) == FlightMode.HOLD

    fly(flow)


@pytest.mark.timeout(60)
def test_params_unsupported_command_and_refusals() -> None:
    async def flow() -> None:
        async with connected() as d:
            await d.wait_healthy()
            await d.param.set_param_float("MPC_XY_VEL_MAX", 2.0)
            assert await d.param.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(2.0)
            await d.param.set_param_int("COM_OBL_RC_ACT", 4)
            assert await d.param.get_param_int("COM_OBL_RC_ACT") == 4
            assert d.ap.params["MPC_XY_VEL_MAX"] == 2.0 and d.ap.params["COM_OBL_RC_ACT"] == 4

            t0 = time.monotonic()
            with pytest.raises(ActionError) as err:
                await d.action.reboot()
            assert (
                err.value.result.result == ActionResult.Result.UNSUPPORTED
                if hasattr(err.value.result, "result")
                else err.value.result == ActionResult.UNSUPPORTED
            )
            assert time.monotonic() - t0 < 1.5  # no retries: MAVSDK waits 0.5 s per try

            with pytest.raises(OffboardError) as off_err:  # MAVSDK itself refuses without a setpoint
                await d.offboard.start()
            assert off_err.value.result == OffboardResult.NO_SETPOINT_SET

            d.ap.set_preflight_failure(True)
            await d.first(d.telemetry.subscribe_health, lambda h: not h.is_armable, 5.0)
            with pytest.raises(ActionError):
                await d.action.arm()
            assert not d.ap.armed

    fly(flow)


@pytest.mark.timeout(60)
def test_telemetry_rates_and_set_rate() -> None:
    async def count(stream: Callable[[], AsyncIterator[Any]], seconds: float) -> float:
        n = 0

        async def scan() -> None:
            nonlocal n
            async for _ in stream():
                n += 1

        task = asyncio.ensure_future(scan())
        await asyncio.sleep(0.5)  # let the subscription settle
        n, t0 = 0, time.monotonic()
        await asyncio.sleep(seconds)
        rate = n / (time.monotonic() - t0)
        task.cancel()
        return rate

    async def flow() -> None:
        async with connected() as d:
            await d.wait_healthy()
            pos, quat, euler = await asyncio.gather(
                count(d.telemetry.subscribe_position_velocity_ned, 3.0),
                count(d.telemetry.subscribe_attitude_quaternion, 3.0),
                count(d.telemetry.subscribe_attitude_euler, 3.0),
            )
            assert pos == pytest.approx(30.0, rel=0.10)
            assert quat == pytest.approx(50.0, rel=0.10)
            assert euler == pytest.approx(100.0, rel=0.10)
            await d.telemetry.set_rate_position_velocity_ned(10.0)
            assert await count(d.telemetry.subscribe_position_velocity_ned, 3.0) == pytest.approx(10.0, rel=0.10)

    fly(flow)


@pytest.mark.timeout(90)
def test_offboard_loss_seen_from_gcs_link() -> None:
    """Kill the onboard MAVSDK mid-offboard: its setpoint stream stops; a second MAVSDK on the
    GCS link sees Land within COM_OF_LOSS_T + 0.2 s and then the auto-disarm."""

    async def flow() -> None:
        onboard_port, gcs_port = free_udp_port(), free_udp_port()
        ap = MockAutopilot(
            AutopilotConfig(onboard_port=onboard_port, gcs_port=gcs_port), {"COM_OBL_RC_ACT": 4, "MIS_TAKEOFF_ALT": 1.0}
        ).start()
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        try:
            async with Mavsdk(cfg) as gcs:
                await gcs.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
                gcs_system = await gcs.first_autopilot(timeout_s=30.0)
                assert gcs_system is not None
                watch = TelemetryAsync(gcs_system)
                modes: list[tuple[float, Any]] = []

                async def record() -> None:
                    async for mode in watch.subscribe_flight_mode():
                        modes.append((time.monotonic(), mode))

                recorder = asyncio.ensure_future(record())
                onboard = Mavsdk(cfg)
                try:
                    await onboard.add_any_connection(f"udpin://127.0.0.1:{onboard_port}")
                    system = await onboard.first_autopilot(timeout_s=30.0)
                    d = Drone(ap, system)
                    await d.takeoff(1.0)
                    await d.offboard.set_position_ned(PositionNedYaw(1.0, 0.0, -1.0, 0.0))
                    await d.offboard.start()
                    await d.reach((1.0, 0.0, -1.0))
                finally:
                    onboard.destroy()  # the setpoint stream stops here
                stopped = time.monotonic()
                while not any(m == FlightMode.LAND for _, m in modes) and time.monotonic() - stopped < 5.0:
                    await asyncio.sleep(0.01)
                landed_at = next(t for t, m in modes if m == FlightMode.LAND)
                assert landed_at - stopped <= 1.0 + 0.2
                await asyncio.wait_for(_until(lambda: not ap.armed), 20.0)
                recorder.cancel()
        finally:
            ap.stop()

    fly(flow)


async def _until(predicate: Callable[[], bool]) -> None:
    while not predicate():
        await asyncio.sleep(0.05)
