"""The VIO bridge: pure checks, and end to end with real MAVSDK against the mock autopilot over UDP
(EKF2_GPS_CTRL 0: its position comes only from the forwarded VIO; the VIO is killed mid-flight)."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import AutopilotConfig, VioConfig
from common.frames import PoseNED, quat_from_euler
from common.net import free_port
from onboard.mavsdk_link import MavsdkLink, MavsdkLinkError
from onboard.vio_bridge import VioBridge, diagonal_urt, forward_vio

MS = 1_000_000


def pose(n: float, e: float = 0.0, d: float = -1.0, yaw: float = 0.0) -> PoseNED:
    q = quat_from_euler(0.0, 0.0, yaw)
    return PoseNED(n, e, d, (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def test_each_pose_is_forwarded_once_then_the_stream_stops() -> None:
    bridge = VioBridge(VioConfig())
    now = time.time_ns()
    bridge.on_pose(now, pose(1.0), (1.0, 0.0, 0.0))
    ev = bridge.next_odometry(now + 10 * MS)
    assert ev is not None and ev.position_m == (1.0, 0.0, -1.0) and ev.reset_counter == 0
    assert bridge.next_odometry(now + 20 * MS) is None  # nothing new: nothing sent (never a frozen repeat)
    assert bridge.counters["vio_ticks_without_pose"] == 1


def test_frames_stamps_and_covariances() -> None:
    bridge = VioBridge(VioConfig(position_std_m=0.1, angle_std_rad=0.2, velocity_std_m_s=0.3))
    now = time.time_ns()
    bridge.on_pose(now, pose(0.0, yaw=math.pi / 2), (0.0, 1.0, 0.0))  # facing east, moving east
    ev = bridge.next_odometry(now)
    assert ev is not None
    assert np.allclose(ev.velocity_body_m_s, (1.0, 0.0, 0.0), atol=1e-9)  # forward in body FRD
    assert abs(ev.time_usec - time.monotonic_ns() // 1000) < 50_000  # host monotonic = MAVSDK's steady clock
    assert ev.pose_covariance is not None and len(ev.pose_covariance) == 21
    assert ev.pose_covariance[0] == ev.pose_covariance[6] == ev.pose_covariance[11] == pytest.approx(0.01)
    assert ev.pose_covariance[15] == ev.pose_covariance[20] == pytest.approx(0.04)
    assert ev.pose_covariance[1] == 0.0
    assert diagonal_urt((1, 2, 3, 4, 5, 6))[::1] == (1, 0, 0, 0, 0, 0, 2, 0, 0, 0, 0, 3, 0, 0, 0, 4, 0, 0, 5, 0, 6)


def test_stale_pose_is_not_forwarded() -> None:
    bridge = VioBridge(VioConfig(max_age_s=0.2))
    now = time.time_ns()
    bridge.on_pose(now - 500 * MS, pose(0.0))
    assert bridge.next_odometry(now) is None and bridge.counters["vio_stale"] == 1


def test_jump_stops_forwarding_then_resumes_with_a_new_reset_counter() -> None:
    bridge = VioBridge(VioConfig(max_jump_m=0.5, max_speed_m_s=2.0, recover_samples=3))
    t = time.time_ns() - 150 * MS  # the poses below are up to 80 ms later: all in the past
    bridge.on_pose(t, pose(0.0))
    assert bridge.next_odometry(t) is not None
    bridge.on_pose(t + 20 * MS, pose(3.0))  # 3 m in 20 ms
    assert bridge.jumped and bridge.next_odometry(t + 20 * MS) is None
    for k in range(1, 3):
        bridge.on_pose(t + (20 + 20 * k) * MS, pose(3.0 + 0.01 * k))
        assert bridge.next_odometry(t + (20 + 20 * k) * MS) is None
    bridge.on_pose(t + 80 * MS, pose(3.03))
    ev = bridge.next_odometry(t + 80 * MS)
    assert ev is not None and ev.reset_counter == 1 and not bridge.jumped
    assert bridge.counters["vio_jumps"] == 1 and bridge.counters["vio_resets"] == 1


def test_backwards_and_broken_poses_are_dropped() -> None:
    bridge = VioBridge(VioConfig())
    t = time.time_ns()
    bridge.on_pose(t, pose(0.0))
    bridge.on_pose(t - MS, pose(0.0))
    bridge.on_pose(t + MS, PoseNED(math.nan, 0.0, 0.0))
    bridge.on_pose(t + 2 * MS, PoseNED(0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0)))
    bridge.on_pose(t + 10**12, pose(0.0))  # from a wrong clock: dropped, and it blocks nothing after it
    bridge.on_pose(t + 3 * MS, pose(0.01))
    c = bridge.counters
    assert (c["vio_backwards"], c["vio_not_finite"], c["vio_bad_quaternion"], c["vio_from_future"]) == (1, 1, 1, 1)
    latest = bridge.latest()
    assert latest is not None and latest[0] == t + 3 * MS


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(-(10**12), 10**12),
            st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7, max_size=7),
        ),
        max_size=20,
    )
)
def test_any_pose_stream_gives_finite_odometry_or_none(stream) -> None:
    bridge = VioBridge(VioConfig())
    now = time.time_ns()
    for dt_ns, v in stream:
        bridge.on_pose(now + dt_ns, PoseNED(v[0], v[1], v[2], (v[3], v[4], v[5], v[6])), (v[0], v[1], v[2]))
        ev = bridge.next_odometry(now + dt_ns)
        if ev is not None:
            assert all(math.isfinite(x) for x in (*ev.position_m, *ev.q_wxyz))


# --------------------------------------------------------------------------- end to end over MAVSDK

INDOOR = {
    "EKF2_GPS_CTRL": 0,
    "EKF2_EV_CTRL": 15,
    "EKF2_HGT_REF": 3,
    "EKF2_NOAID_TOUT": 1_000_000,  # 1 s of dead reckoning (PX4: 5 s) keeps the test short
    "MIS_TAKEOFF_ALT": 1.2,
    "COM_DISARM_LAND": 0.5,
}


class FakeVio:
    """A VIO stand-in: the mock's true pose with 5 mm noise and a 0.3 m origin offset, at 60 Hz."""

    def __init__(self, ap, bridge: VioBridge) -> None:
        self.ap, self.bridge = ap, bridge
        self.running = threading.Event()
        self.stop = threading.Event()
        self.rng = np.random.default_rng(5)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(1 / 60):
            if not self.running.is_set():
                continue
            p, v, q, stamp_ns = self.ap.true_state()
            p = p + [0.3, 0.0, 0.0] + self.rng.normal(0.0, 0.005, 3)
            self.bridge.on_pose(stamp_ns, PoseNED(*map(float, p), tuple(map(float, q))), tuple(map(float, v)))


@pytest.mark.timeout(120)
def test_ev_only_flight_and_the_position_loss_failsafe_when_the_vio_dies() -> None:
    from sim.autopilot import MockAutopilot

    port = free_port(socket.SOCK_DGRAM)
    ap = MockAutopilot(AutopilotConfig(onboard_port=port), params=INDOOR)
    ap.start()
    bridge = VioBridge(VioConfig())
    vio = FakeVio(ap, bridge)

    async def flow() -> None:
        link = MavsdkLink(f"udpin://127.0.0.1:{port}")
        await link.connect()
        forward = asyncio.create_task(forward_vio(link, bridge))
        try:
            with pytest.raises(MavsdkLinkError, match="arm"):  # no EV fused: no position, no arming
                await link.arm_and_takeoff(1.2, timeout_s=5.0)
            vio.running.set()
            await link.wait_ready(timeout_s=10.0)
            await link.arm_and_takeoff(1.2)
            n, e, d, _, _ = await link.position_ned()
            true = ap.true_state()[0]
            assert abs(n - (true[0] + 0.3)) < 0.1 and abs(e - true[1]) < 0.1  # the VIO's frame, not the truth
            await link.set_setpoint(n, e, d, 0.0, 0.0, 0.0)
            await link.start_offboard()
            s0, t0 = bridge.counters["vio_forwarded"], time.monotonic()
            await asyncio.sleep(1.0)
            assert await link.flight_mode() == "OFFBOARD"
            sent = bridge.counters["vio_forwarded"]
            assert 20 <= (sent - s0) / (time.monotonic() - t0) <= 40  # about vio.forward_hz (30)

            vio.running.clear()  # the VIO dies mid-flight
            t_kill = time.monotonic()
            mode = ""
            while time.monotonic() - t_kill < 5.0 and mode != "LAND":
                mode = await link.flight_mode()
                await asyncio.sleep(0.1)
            assert mode == "LAND", "no position-loss failsafe"
            assert 0.9 <= time.monotonic() - t_kill <= 2.5  # EKF2_NOAID_TOUT (1 s) after the last VIO pose
            assert ap.commander.failsafe == "position lost" and ap.commander.descending
            assert bridge.counters["vio_forwarded"] - sent < 60  # nothing forwarded after the kill (~1 s worth)
            while time.monotonic() - t_kill < 15.0 and ap.armed:
                await asyncio.sleep(0.2)
            assert not ap.armed and ap.true_state()[0][2] > -0.05  # descended, landed, disarmed
        finally:
            forward.cancel()
            await link.close()

    try:
        asyncio.run(flow())
    finally:
        vio.stop.set()
        ap.stop()
    assert ap.counters["ev_fused"] > 30
