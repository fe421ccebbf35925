"""Pose buffer: interpolation against known trajectories, clock offset, drops and bad poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.frames import PoseNED, quat_from_euler, quat_to_euler, wrap_angle_rad
from onboard.pose_buffer import RESET_AFTER_JUMPS, Lookup, PoseBuffer, diagnose, interpolate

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

    def test_before_first_pose_is_dropped_beyond_the_end_hold(self) -> None:
        buf = filled()  # gap 0.05 s: frames up to 6.25 ms before the first pose take it
        assert buf.end_hold_ns == 6_250_000
        assert buf.lookup(-1) == (Lookup.OK, circle_pose(0.0))
        assert buf.lookup(-buf.end_hold_ns - 1)[0] is Lookup.DROPPED

    def test_after_last_pose_holds_it_only_when_final_and_close(self) -> None:
        buf = filled(duration_s=1.0)
        assert buf.lookup(int(1.001e9))[0] is Lookup.PENDING  # live: a newer pose may still come
        assert buf.pose_at(int(1.001e9)) == circle_pose(1.0)  # final (replay): the last pose holds
        assert buf.pose_at(int(1.01e9)) is None

    def test_newer_than_newest_pose_waits_then_drops(self) -> None:
        buf = filled(duration_s=1.0)
        assert buf.lookup(int(1.02e9))[0] is Lookup.PENDING
        assert buf.lookup(int(1.2e9))[0] is Lookup.DROPPED
        assert PoseBuffer().lookup(0)[0] is Lookup.PENDING

    def test_posed_frames_counted(self) -> None:
        buf = filled()
        assert buf.pose_at(int(1.005e9)) is not None
        assert buf.counters["frames_posed"] == 1


class TestExtrapolation:
    """map.pose_extrapolate_s: a live frame just newer than the newest pose need not wait for the next one."""

    def test_a_frame_past_the_newest_pose_takes_it_extrapolated_within_a_millimetre(self) -> None:
        buf = filled(rate_hz=30.0, duration_s=1.0, extrapolate_s=0.035)
        for ahead_s in (0.001, 0.02, 0.035):
            status, pose = buf.lookup(int((1.0 + ahead_s) * 1e9))
            truth = circle_pose(1.0 + ahead_s)
            assert status is Lookup.OK and pose is not None
            # off by a t (t + T) / 2 at acceleration a (the circle: 1.3 m/s^2), T the poses' period: 1.5 mm at 35 ms
            assert float(np.linalg.norm(pose.position - truth.position)) < 2e-3
            yaw, truth_yaw = quat_to_euler(np.asarray(pose.q_wxyz))[2], quat_to_euler(np.asarray(truth.q_wxyz))[2]
            assert abs(wrap_angle_rad(yaw - truth_yaw)) < 1e-4  # a steady turn goes on at its rate
        held = circle_pose(1.0)  # what holding the newest pose would give: 2.8 cm off at 35 ms
        assert float(np.linalg.norm(held.position - circle_pose(1.035).position)) > 0.02
        assert buf.counters["frames_extrapolated"] == 3

    def test_beyond_the_horizon_it_waits_and_across_a_hole_it_does_not_extrapolate(self) -> None:
        buf = filled(rate_hz=30.0, duration_s=1.0, extrapolate_s=0.035)
        assert buf.lookup(int(1.04e9))[0] is Lookup.PENDING
        holed = PoseBuffer(max_gap_s=0.05, extrapolate_s=0.035)
        holed.add(0, circle_pose(0.0))
        holed.add(int(0.1e9), circle_pose(0.1))  # 100 ms apart: no velocity to trust
        assert holed.lookup(int(0.11e9))[0] is Lookup.PENDING
        one = PoseBuffer(extrapolate_s=0.035)
        one.add(0, circle_pose(0.0))
        assert one.lookup(int(0.01e9))[0] is Lookup.PENDING
        assert filled(rate_hz=30.0, duration_s=1.0).lookup(int(1.01e9))[0] is Lookup.PENDING  # off by default

    def test_the_config_default_extrapolates_one_30_hz_period(self) -> None:
        from common.config import MapConfig

        buf = PoseBuffer.from_config(MapConfig())
        assert buf.extrapolate_ns == 35_000_000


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


class TestAutomaticGap:
    """map.pose_max_gap_s = 0: the gap is two periods of the poses' own median rate."""

    @pytest.mark.parametrize("rate_hz", [10.0, 15.0, 30.0, 200.0])
    def test_frames_between_poses_at_any_rate_get_one(self, rate_hz: float) -> None:
        buf = filled(rate_hz=rate_hz, duration_s=2.0, max_gap_s=0.0)
        assert buf.rate_hz == pytest.approx(rate_hz, rel=1e-6)
        assert buf.max_gap_s == pytest.approx(2.0 / rate_hz, rel=1e-6)
        for t_s in np.arange(0.0, 2.0, 1 / 30) + 0.003:  # a 30 fps camera 3 ms off the pose clock
            assert buf.pose_at(int(t_s * 1e9)) is not None, t_s
        assert buf.counters["frames_dropped_no_pose"] == 0

    def test_a_hole_of_several_periods_is_not_bridged(self) -> None:
        buf = PoseBuffer(max_gap_s=0.0)
        for k in range(400):  # 200 Hz with poses 100..109 missing (a 55 ms hole)
            if not 100 <= k < 110:
                buf.add(k * 5_000_000, circle_pose(k * 0.005))
        assert buf.max_gap_s == pytest.approx(0.01)
        assert buf.pose_at(int(0.52e9)) is None and buf.pose_at(int(0.452e9)) is not None


class TestDiagnosis:
    def test_slow_poses_name_the_gap_to_set(self) -> None:
        frames = [1_000_000_000 + k * 66_666_667 for k in range(150)]  # 15 Hz camera
        poses = [f + 1_000_000 for f in frames]  # one pose per frame, 1 ms later
        d = diagnose(frames, frames, poses, 0.05, 0.0)
        assert d.pose_rate_hz == pytest.approx(15.0, rel=1e-3) and d.offset_to_frames_s == pytest.approx(0.001)
        assert d.suggested_gap_s == 0.1 and d.clock_offset_s is None
        assert d.message("pose file") == (
            "150 of 150 frames had no pose within 0.05 s (pose file 15.0 Hz, 0.001 s offset to the frames): "
            "use --set map.pose_max_gap_s=0.1"
        )

    def test_clocks_that_disagree_give_the_offset(self) -> None:
        frames = [5_000_000_000 + k * 33_333_333 for k in range(30)]
        poses = [1_000_000_000 + k * 10_000_000 for k in range(100)]
        d = diagnose(frames, frames, poses, 0.02, 0.0)
        assert d.clock_offset_s == pytest.approx(-4.0) and d.outside_span == 30
        assert "map.camera_clock_offset_s=-4" in d.message()
