"""Pose buffer: interpolation against known trajectories, clock offset, drops and bad poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.frames import PoseNED, quat_from_euler, quat_to_euler, wrap_angle_rad
from onboard.pose_buffer import RESET_AFTER_JUMPS, Lookup, PoseBuffer, interpolate

RADIUS_M = 2.0
RATE_RAD_S = 0.8  # yaw rate and angular speed around the circle


def circle_pose(t_s: float) -> PoseNED:
    """A vehicle flying a horizontal circle, nose along the tangent, rolled a little (known attitude)."""
    a = RATE_RAD_S * t_s
    q = quat_from_euler(0.1, 0.0, a + math.pi / 2)
    return PoseNED(RADIUS_M * math.cos(a), RADIUS_M * math.sin(a), -1.0 - 0.1 * t_s, tuple(float(v) for v in q))


def filled(rate_hz: float = 100.0, duration_s: float = 3.0, **kwargs: float) -> PoseBuffer:
    buf = PoseBuffer(**kwargs)
    for k in range(int(duration_s * rate_hz) + 1):
        assert buf.add(int(k * 1e9 / rate_hz), circle_pose(k / rate_hz))
    return buf


class TestInterpolation:
    def test_matches_circle_between_samples(self) -> None:
        buf = filled()
        rng = np.random.default_rng(0)
        dt_s = 0.01
        # linear interpolation of a circle errs by at most the sagitta of one sample step
        sagitta_m = RADIUS_M * (1 - math.cos(RATE_RAD_S * dt_s / 2))
        for t_s in rng.uniform(0.05, 2.9, 200):
            status, pose = buf.lookup(int(t_s * 1e9))
            assert status is Lookup.OK and pose is not None
            truth = circle_pose(t_s)
            assert np.linalg.norm(pose.position - truth.position) <= sagitta_m + 1e-9
            # constant rate about a fixed axis: slerp is exact
            got, want = quat_to_euler(np.asarray(pose.q_wxyz)), quat_to_euler(np.asarray(truth.q_wxyz))
            for g, w in zip(got, want, strict=True):
                assert abs(wrap_angle_rad(g - w)) < 1e-6

    def test_exact_stamp_returns_sample(self) -> None:
        buf = filled()
        status, pose = buf.lookup(int(0.5 * 1e9))
        assert status is Lookup.OK and pose == circle_pose(0.5)

    def test_slerp_takes_short_way_across_pi(self) -> None:
        a = PoseNED.from_yaw(0, 0, 0, math.pi - 0.1)
        b = PoseNED.from_yaw(1, 0, 0, -math.pi + 0.1)
        mid = interpolate(a, b, 0.5)
        assert abs(wrap_angle_rad(mid.yaw_rad - math.pi)) < 1e-9
        assert mid.north_m == pytest.approx(0.5)

    def test_clock_offset_shifts_camera_stamps(self) -> None:
        offset_s = 0.25
        buf = filled(camera_clock_offset_s=offset_s)
        status, pose = buf.lookup(int(1.0 * 1e9))
        assert status is Lookup.OK and pose is not None
        assert np.linalg.norm(pose.position - circle_pose(1.0 + offset_s).position) < 1e-3
        assert np.linalg.norm(pose.position - circle_pose(1.0).position) > 0.1


class TestDrops:
    def test_frame_in_a_gap_is_dropped_and_counted(self) -> None:
        buf = PoseBuffer(max_gap_s=0.05)
        buf.add(0, circle_pose(0.0))
        buf.add(int(0.2e9), circle_pose(0.2))
        assert buf.lookup(int(0.1e9))[0] is Lookup.DROPPED
        assert buf.pose_at(int(0.1e9)) is None
        assert buf.counters["frames_dropped_no_pose"] == 1

    def test_before_first_pose_is_dropped(self) -> None:
        buf = filled()
        assert buf.lookup(-1)[0] is Lookup.DROPPED

    def test_newer_than_newest_pose_waits_then_drops(self) -> None:
        buf = filled(duration_s=1.0)
        assert buf.lookup(int(1.02e9))[0] is Lookup.PENDING
        assert buf.lookup(int(1.2e9))[0] is Lookup.DROPPED
        assert PoseBuffer().lookup(0)[0] is Lookup.PENDING

    def test_posed_frames_counted(self) -> None:
        buf = filled()
        assert buf.pose_at(int(1.005e9)) is not None
        assert buf.counters["frames_posed"] == 1


class TestBadPoses:
    def test_nan_rejected(self) -> None:
        buf = filled(duration_s=0.1)
        n = len(buf)
        assert not buf.add(int(0.2e9), PoseNED(float("nan"), 0.0, 0.0))
        assert not buf.add(int(0.2e9), PoseNED(0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 0.0)))
        assert len(buf) == n and buf.counters["pose_rejected_nonfinite"] == 2

    def test_backwards_and_repeated_time_rejected(self) -> None:
        buf = filled(duration_s=0.1)
        newest = buf.newest_stamp_ns
        assert newest is not None
        assert not buf.add(newest, circle_pose(0.1))
        assert not buf.add(newest - 1000, circle_pose(0.1))
        assert buf.counters["pose_rejected_backwards"] == 2
        assert buf.newest_stamp_ns == newest

    def test_jump_rejected_then_reset_after_many(self) -> None:
        buf = PoseBuffer(max_speed_m_s=5.0)
        buf.add(0, PoseNED(0, 0, -1))
        assert not buf.add(int(0.01e9), PoseNED(3.0, 0, -1))  # 300 m/s
        assert buf.counters["pose_rejected_jump"] == 1 and buf.resets == 0
        assert buf.add(int(0.02e9), PoseNED(0.02, 0, -1))  # normal motion still accepted
        # a VIO reset: the new frame keeps coming, consistently far away
        results = [
            buf.add(int((0.03 + 0.01 * k) * 1e9), PoseNED(10.0 + 0.001 * k, 0, -1)) for k in range(RESET_AFTER_JUMPS)
        ]
        assert results[:-1] == [False] * (RESET_AFTER_JUMPS - 1) and results[-1]
        assert buf.resets == 1 and len(buf) == 1
