"""The MAVSDK-Python examples goto, do_orbit, mission, mission_raw, geofence, offboard_attitude and
manual_control, flown by the real MAVSDK 4.x (`mavsdk.asyncio`) against the mock on 127.0.0.1.

Each test makes the example's API calls in the example's order. Where an example sleeps for a long
time (or forever) the test waits for the state the sleep is meant to reach instead, and checks what
the vehicle did; speeds are raised with PX4 parameters so that the whole file stays short.
"""

import asyncio
import importlib.util
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mavsdk.asyncio.plugins.action import OrbitYawBehavior
from mavsdk.asyncio.plugins.geofence import (
    Circle,
    FenceType,
    GeofenceAsync,
    GeofenceData,
    GeofenceError,
    Point,
    Polygon,
)
from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.mission_raw import MissionItem as RawItem
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import Attitude, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode

from sim.autopilot.telemetry import Origin

# The connection helpers of test_autopilot_mavsdk.py (tests are not a package: load it by path)
_spec = importlib.util.spec_from_file_location(
    "_autopilot_mavsdk_helpers", Path(__file__).with_name("test_autopilot_mavsdk.py")
)
assert _spec is not None and _spec.loader is not None
_helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_helpers)
Drone, connected, fly = _helpers.Drone, _helpers.connected, _helpers.fly

pytestmark = pytest.mark.slow
FAST = {
    "MPC_XY_CRUISE": 12.0,
    "MPC_TKO_SPEED": 5.0,
    "MPC_Z_VEL_MAX_UP": 5.0,
    "MPC_Z_VEL_MAX_DN": 4.0,
    "MPC_LAND_SPEED": 3.0,
    "COM_DISARM_LAND": 0.5,
}
ORIGIN = Origin()


def ned(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
    return ORIGIN.to_local(lat_deg, lon_deg, alt_amsl_m)


async def health_global(d: Drone) -> None:
    await d.first(d.telemetry.subscribe_health, lambda h: h.is_global_position_ok and h.is_home_position_ok)


@pytest.mark.timeout(90)
def test_example_goto() -> None:
    """goto.py: arm, takeoff, 1 s later goto_location(home altitude + 20 m, yaw 0) -> flies there in Hold."""

    async def flow() -> None:
        async with connected(FAST) as d:
            await health_global(d)
            home = await d.first(d.telemetry.subscribe_home)
            await d.action.arm()
            await d.action.takeoff()
            await asyncio.sleep(1.0)
            goal_alt = home.absolute_altitude_m + 20.0
            await d.action.goto_location(47.397606, 8.543060, goal_alt, 0.0)
            goal = ned(47.397606, 8.543060, goal_alt)
            await d.reach(tuple(goal), tolerance_m=1.0, timeout_s=45.0)
            assert await d.first(d.telemetry.subscribe_flight_mode) == FlightMode.HOLD
            euler = await d.first(d.telemetry.subscribe_attitude_euler)
            assert abs(euler.yaw_deg) < 5.0  # yaw_deg 0 = north

    fly(flow)


@pytest.mark.timeout(90)
def test_example_do_orbit() -> None:
    """do_orbit.py: takeoff, do_orbit(10 m, 2 m/s, front to centre, centre, altitude + 10 m), then RTL."""

    async def flow() -> None:
        async with connected(FAST) as d:
            await health_global(d)
            position = await d.first(d.telemetry.subscribe_position)
            orbit_height = position.absolute_altitude_m + 10
            await d.action.arm()
            await d.action.takeoff()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD)  # the example sleeps 10 s
            lat, lon = 47.398036222362471, 8.5450146439425509
            await d.action.do_orbit(
                radius_m=10,
                velocity_ms=2,
                yaw_behavior=OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER,
                latitude_deg=lat,
                longitude_deg=lon,
                absolute_altitude_m=orbit_height,
            )
            centre = ned(lat, lon, orbit_height)

            def on_circle(pv: Any) -> bool:
                p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
                speed = math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s)
                return (
                    abs(float(np.hypot(*(p[:2] - centre[:2]))) - 10.0) < 0.3
                    and abs(p[2] - centre[2]) < 0.5
                    and abs(speed - 2.0) < 0.2
                )

            await d.first(d.telemetry.subscribe_position_velocity_ned, on_circle, 30.0)
            await asyncio.sleep(1.0)
            for _ in range(3):  # the example watches for 60 s; three samples over 3 s here
                pv = await d.first(d.telemetry.subscribe_position_velocity_ned)
                p = np.array([pv.position.north_m, pv.position.east_m])
                assert float(np.hypot(*(p - centre[:2]))) == pytest.approx(10.0, abs=0.5)
                assert math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s) == pytest.approx(2.0, abs=0.3)
                heading = (await d.first(d.telemetry.subscribe_heading)).heading_deg
                to_centre = math.degrees(math.atan2(centre[1] - p[1], centre[0] - p[0])) % 360.0
                assert abs((heading - to_centre + 180.0) % 360.0 - 180.0) < 10.0
                await asyncio.sleep(1.0)
            await d.action.return_to_launch()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 5.0)

    fly(flow)


def _example_mission_items() -> list[MissionItem]:
    nan = float("nan")
    return [
        MissionItem(
            lat,
            lon,
            25,
            10,
            True,
            nan,
            nan,
            MissionItem.CameraAction.NONE,
            nan,
            nan,
            nan,
            nan,
            nan,
            MissionItem.VehicleAction.NONE,
        )
        for lat, lon in (
            (47.398039859999997, 8.5455725400000002),
            (47.398036222362471, 8.5450146439425509),
            (47.397825620791885, 8.5450092830163271),
        )
    ]


@pytest.mark.timeout(120)
def test_example_mission() -> None:
    """mission.py: three waypoints at 25 m, 10 m/s, RTL after the mission; upload, arm, start, wait to land."""

    async def flow() -> None:
        async with connected({**FAST, "RTL_RETURN_ALT": 20.0}) as d:
            mission = MissionAsync(d.ap_system)
            progress: list[tuple[int, int]] = []

            async def watch_progress() -> None:
                async for p in mission.subscribe_mission_progress():
                    progress.append((p.current, p.total))

            watcher = asyncio.ensure_future(watch_progress())
            plan = MissionPlan(_example_mission_items())
            await mission.set_return_to_launch_after_mission(True)
            await mission.upload_mission(plan)
            downloaded = await mission.download_mission()
            assert len(downloaded.mission_items) == 3
            assert downloaded.mission_items[1].latitude_deg == pytest.approx(47.398036222362471, abs=1e-7)
            await health_global(d)
            await d.action.arm()
            await mission.start_mission()
            await d.first(d.telemetry.subscribe_in_air, lambda a: a, 10.0)
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.MISSION, 5.0)
            last = ned(47.397825620791885, 8.5450092830163271, ORIGIN.alt_amsl_m + 25.0)
            await d.reach(tuple(last), tolerance_m=2.5, timeout_s=40.0)
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 10.0)
            await d.first(d.telemetry.subscribe_in_air, lambda a: not a, 40.0)  # the example's termination
            watcher.cancel()
            assert progress and progress[-1][1] == 3 and max(c for c, _ in progress) >= 2
            assert float(np.linalg.norm(d.ap.true_state()[0][:2])) < 1.0  # landed at home
            assert await mission.is_mission_finished()

    fly(flow)


@pytest.mark.timeout(60)
def test_example_mission_raw() -> None:
    """mission_raw.py: upload two raw MISSION_ITEM_INTs; download them back unchanged."""

    async def flow() -> None:
        async with connected() as d:
            raw = MissionRawAsync(d.ap_system)
            items = [
                RawItem(
                    0, 3, 16, 1, 1, 0, 10, 0, float("nan"), int(47.40271757 * 10**7), int(8.54285027 * 10**7), 30.0, 0
                ),
                RawItem(
                    1, 3, 16, 0, 1, 0, 10, 0, float("nan"), int(47.40271757 * 10**7), int(8.54361892 * 10**7), 30.0, 0
                ),
            ]
            await raw.upload_mission(items)
            back = await raw.download_mission()
            assert [(i.seq, i.command, i.x, i.y, i.z) for i in back] == [
                (i.seq, i.command, i.x, i.y, i.z) for i in items
            ]
            assert d.ap.counters["missions_uploaded"] == 1

    fly(flow)


@pytest.mark.timeout(60)
def test_example_geofence_and_breach() -> None:
    """geofence.py: upload an inclusion polygon around home and a zero circle; then (beyond the example)
    fly out of it in offboard: GF_ACTION 2 switches to Hold inside about a metre of the edge."""

    async def flow() -> None:
        async with connected({"MIS_TAKEOFF_ALT": 2.0}) as d:
            fence = GeofenceAsync(d.ap_system)
            home = await d.first(d.telemetry.subscribe_home)
            lat, lon = home.latitude_deg, home.longitude_deg
            await asyncio.sleep(1)
            polygon = Polygon(
                [
                    Point(lat - 0.0001, lon - 0.0001),
                    Point(lat + 0.0001, lon - 0.0001),
                    Point(lat + 0.0001, lon + 0.0001),
                    Point(lat - 0.0001, lon + 0.0001),
                ],
                FenceType.INCLUSION,
            )
            circle = Circle(Point(0, 0), 0, FenceType.INCLUSION)
            # MAVSDK 4.1 itself refuses the example's zero-radius circle, before sending anything
            with pytest.raises(GeofenceError) as err:
                await fence.upload_geofence(GeofenceData([polygon], [circle]))
            assert "INVALID_ARGUMENT" in str(err.value)
            assert "mission_errors" not in d.ap.counters
            keep_out = Circle(Point(lat + 0.001, lon), 5.0, FenceType.EXCLUSION)
            await fence.upload_geofence(GeofenceData([polygon], [keep_out]))
            assert len(d.ap.commander.fence.areas) == 2 and d.ap.counters["missions_uploaded"] == 1

            edge_east_m = float(ned(lat, lon + 0.0001, 0.0)[1])  # about 7.5 m
            await d.takeoff(2.0)
            await d.offboard.set_velocity_ned(VelocityNedYaw(0.0, 2.0, 0.0, 90.0))
            await d.offboard.start()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, 10.0)
            assert d.ap.commander.failsafe == "geofence"
            await asyncio.sleep(1.5)
            assert edge_east_m < d.ap.true_state()[0][1] < edge_east_m + 1.5  # braked just past the fence

    fly(flow)


@pytest.mark.timeout(60)
def test_example_offboard_attitude() -> None:
    """offboard_attitude.py: attitude + thrust setpoints; up at 70 %, roll +-30 deg at hover thrust, land."""

    async def flow() -> None:
        async with connected({"MPC_THR_HOVER": 0.6, "MPC_LAND_SPEED": 3.0, "COM_DISARM_LAND": 0.5}) as d:
            await health_global(d)
            await d.action.arm()
            await d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
            await d.offboard.start()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.OFFBOARD, 5.0)
            await d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.7))
            await asyncio.sleep(2)
            assert -d.ap.true_state()[0][2] > 1.5  # climbing
            await d.offboard.set_attitude(Attitude(30.0, 0.0, 0.0, 0.6))
            await asyncio.sleep(1)
            euler = await d.first(d.telemetry.subscribe_attitude_euler)
            assert euler.roll_deg == pytest.approx(30.0, abs=2.0)
            await asyncio.sleep(1)
            assert d.ap.true_state()[1][1] > 2.0  # rolled right: accelerating east
            await d.offboard.set_attitude(Attitude(-30.0, 0.0, 0.0, 0.6))
            await asyncio.sleep(2)
            await d.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
            await asyncio.sleep(2)
            await d.offboard.stop()
            await d.action.land()
            await d.first(d.telemetry.subscribe_in_air, lambda a: not a, 20.0)

    fly(flow)


@pytest.mark.timeout(60)
def test_example_manual_control() -> None:
    """manual_control.py: input before arming, takeoff, input, start_position_control, stick inputs at
    10 Hz; full forward stick flies north, centred sticks hold; when the inputs stop, RC loss -> Return."""

    async def flow() -> None:
        async with connected({"MIS_TAKEOFF_ALT": 2.0}) as d:
            manual = ManualControlAsync(d.ap_system)
            await health_global(d)
            await manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await d.action.arm()
            await d.action.takeoff()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.HOLD)  # the example: 5 s
            await manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            await manual.start_position_control()
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.POSCTL, 5.0)

            async def sticks(pitch: float, roll: float, throttle: float, yaw: float, seconds: float) -> None:
                for _ in range(int(seconds * 10)):
                    await manual.set_manual_control_input(pitch, roll, throttle, yaw)
                    await asyncio.sleep(0.1)

            await sticks(1.0, 0.0, 0.5, 0.0, 2.0)  # maximum pitch: forward (north at yaw 0)
            assert d.ap.true_state()[1][0] > 4.0
            await sticks(0.0, 0.0, 0.5, 0.0, 3.0)  # no movement: brake and hold
            assert float(np.linalg.norm(d.ap.true_state()[1])) < 0.5
            await sticks(0.0, 0.0, 1.0, 0.0, 1.0)  # max throttle: climb
            assert d.ap.true_state()[1][2] < -2.0
            assert d.ap.flight_mode.name == "POSCTL"
            await d.first(d.telemetry.subscribe_flight_mode, lambda m: m == FlightMode.RETURN_TO_LAUNCH, 3.0)
            assert d.ap.commander.failsafe == "rc lost"  # NAV_RCL_ACT 2 after COM_RC_LOSS_T without input

    fly(flow)
