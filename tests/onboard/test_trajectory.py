import math

import numpy as np
import pytest

from onboard.trajectory import Follower, path_yaw_rad, time_parameterise


class TestTimeParameterise:
    def test_reaches_end_with_limits(self):
        traj = time_parameterise(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), np.zeros(2), 0.0, 0.8, 1.0)
        assert traj.length_m == pytest.approx(4.0)
        ts = np.arange(0, traj.duration_s + 0.5, 0.01)
        samples = [traj.sample(t) for t in ts]
        speeds = np.array([np.linalg.norm(v) for _, v in samples])
        assert speeds.max() <= 0.8 + 1e-9
        assert np.all(np.abs(np.diff(speeds)) / 0.01 <= 1.0 + 1e-6)
        np.testing.assert_allclose(samples[-1][0], [2.0, 2.0], atol=1e-6)
        assert speeds[-1] == pytest.approx(0.0)

    def test_short_path_triangular_profile(self):
        traj = time_parameterise(np.array([[0.0, 0.0], [0.2, 0.0]]), np.zeros(2), 0.0, 2.0, 1.0)
        peak = max(np.linalg.norm(traj.sample(t)[1]) for t in np.arange(0, traj.duration_s, 0.005))
        assert peak == pytest.approx(math.sqrt(0.2), rel=0.02)
        np.testing.assert_allclose(traj.sample(traj.duration_s)[0], [0.2, 0.0], atol=1e-6)

    def test_stitches_to_current_setpoint_and_never_goes_back(self):
        plan = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [2.0, 0.0]])
        traj = time_parameterise(plan, np.array([0.9, 0.1]), 0.5, 0.8, 1.0)
        np.testing.assert_allclose(traj.sample(0.0)[0], [0.9, 0.1])
        assert traj.points_ne[1][0] >= 1.0
        assert np.linalg.norm(traj.sample(0.0)[1]) == pytest.approx(0.5)

    def test_position_continuous(self):
        traj = time_parameterise(np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]), np.zeros(2), 0.0, 1.0, 1.5)
        pos = np.array([traj.sample(t)[0] for t in np.arange(0, traj.duration_s, 0.01)])
        assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) <= 1.0 * 0.01 + 1e-6


def test_path_yaw():
    assert path_yaw_rad(np.array([1.0, 1.0]), np.array([1.0, 2.0]), 0.3) == pytest.approx(math.pi / 2)
    assert path_yaw_rad(np.array([1.0, 1.0]), np.array([1.0, 1.05]), 0.3) == 0.3


def test_turn_caps_follow_the_radius_and_smooth_small_wiggles():
    from onboard.trajectory import turn_speed_caps_m_s

    th = np.linspace(0, np.pi / 2, 20)
    arc = np.column_stack([np.sin(th), 1 - np.cos(th)])  # radius 1 m
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(arc, axis=0), axis=1))])
    caps = turn_speed_caps_m_s(arc, cum, 1.5, 2.0)
    assert np.allclose(caps[5:15], np.sqrt(1.5 * 1.0), atol=0.03)
    line = np.column_stack([np.linspace(0, 3, 16), 0.01 * (-1) ** np.arange(16)])  # 1 cm zig-zag
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    assert turn_speed_caps_m_s(line, cum, 1.5, 2.0).min() > 1.5


def test_stopping_speed_stops_within_the_free_space_after_the_reaction_time():
    from onboard.trajectory import stopping_speed_m_s

    for free, t in ((3.0, 0.1), (3.0, 1.0), (0.5, 0.3)):
        v = stopping_speed_m_s(free, t, 1.2)
        assert abs(v * t + v * v / 2.4 - free) < 1e-9
    assert stopping_speed_m_s(3.0, 1.0, 1.2) < stopping_speed_m_s(3.0, 0.1, 1.2)
    assert stopping_speed_m_s(0.0, 0.1, 1.2) == 0.0


def test_the_follower_gives_the_acceleration_it_flies_as_a_feed_forward():
    # a quarter circle of radius 2 m from north towards east (clockwise seen from above), flown at 1 m/s
    theta = np.linspace(0.0, np.pi / 2, 60)
    arc = np.column_stack([2.0 * np.sin(theta), 2.0 - 2.0 * np.cos(theta)])
    traj = time_parameterise(arc, arc[0], 1.0, 1.0, 1.5)
    f = Follower(traj, 1.0, lateral_accel_m_s2=10.0)
    for _ in range(20):
        pos, vel = f.step(0.05, 0.0)
    centre = np.array([0.0, 2.0])
    inward = (centre - pos) / np.linalg.norm(centre - pos)
    assert float(f.accel_ne @ inward) == pytest.approx(1.0**2 / 2.0, rel=0.15)  # v^2 / r towards the centre
    assert abs(float(f.accel_ne @ (vel / np.linalg.norm(vel)))) < 0.05  # at a steady speed: none along
    # speeding up on a straight line: the acceleration along it, none across
    line = np.linspace([0.0, 0.0], [5.0, 0.0], 20)
    g = Follower(time_parameterise(line, line[0], 0.0, 2.0, 1.5), 0.0, lateral_accel_m_s2=10.0)
    g.step(0.05, 0.0)
    g.step(0.05, 0.0)
    assert g.accel_ne == pytest.approx([1.5, 0.0])


def test_a_lower_cap_is_reached_braking_as_the_vehicle_can_but_still_stops_within_the_checked_path():
    line = np.linspace([0.0, 0.0], [6.0, 0.0], 30)
    f = Follower(time_parameterise(line, line[0], 1.8, 1.8, 1.5), 1.8, lateral_accel_m_s2=10.0)
    f.step(0.05, 0.0)
    f.free_m = f.s_m + 1.0  # the newest map has seen only 1 m more free: 1.8 m/s stops in 1.08 m at 1.5 m/s^2
    speeds = [f.speed_m_s]
    for _ in range(60):
        f.step(0.05, 0.0)
        speeds.append(f.speed_m_s)
    steps = -np.diff(speeds)
    assert steps.max() <= 2.0 * 1.5 * 0.05 + 1e-9  # never a drop the vehicle cannot fly ...
    assert f.s_m <= f.free_m + 1e-9 and speeds[-1] == 0.0  # ... and stopped within the seen-free space


def _headings_deg(points: np.ndarray) -> np.ndarray:
    d = np.diff(points, axis=0)
    return np.degrees(np.arctan2(d[:, 1], d[:, 0]))


def test_a_plan_joined_at_speed_leaves_along_the_velocity_and_ends_on_the_plan():
    plan = np.linspace([0.0, 0.0], [3.0 * math.cos(math.radians(40)), 3.0 * math.sin(math.radians(40))], 16)
    corner = time_parameterise(plan, np.zeros(2), 1.0, 1.5, 1.5)
    assert _headings_deg(corner.points_ne)[0] == pytest.approx(40.0)  # without the velocity: 40 deg right at once
    joined = time_parameterise(plan, np.zeros(2), 1.0, 1.5, 1.5, start_velocity_ne=np.array([1.0, 0.0]))
    heading = _headings_deg(joined.points_ne)
    assert abs(heading[0]) < 10.0  # leaves north, along the velocity
    turns = np.abs((np.diff(heading) + 180.0) % 360.0 - 180.0)
    assert turns.max() < 20.0  # a curve, not a corner
    np.testing.assert_allclose(joined.points_ne[-1], plan[-1])
    assert np.allclose(joined.points_ne[-8:], plan[-8:])  # on the plan past the blend's length


def test_a_slow_start_is_joined_with_a_straight_line():
    plan = np.linspace([0.0, 0.0], [0.0, 3.0], 16)
    slow = time_parameterise(plan, np.zeros(2), 0.1, 1.5, 1.5, start_velocity_ne=np.array([0.1, 0.0]))
    assert _headings_deg(slow.points_ne)[0] == pytest.approx(90.0)


def test_a_vehicle_off_its_path_is_slowed_past_a_wall():
    line = np.linspace([0.0, 0.0], [5.0, 0.0], 30)
    traj = time_parameterise(line, line[0], 1.5, 1.8, 1.5)
    f = Follower(traj, 1.5, lateral_accel_m_s2=10.0, clearance_m=np.full(len(line), 0.45))
    on_path = f.allowed_speed_m_s(0.1)
    f.set_tracking_error(0.15)
    off_path = f.allowed_speed_m_s(0.1)
    assert on_path == pytest.approx(0.6 + 2.4 * (0.45 - 0.25))
    assert off_path == pytest.approx(0.6 + 2.4 * (0.30 - 0.25))
    f.set_tracking_error(0.30)  # nearer the wall than the plans may pass: it creeps
    assert f.allowed_speed_m_s(0.1) == pytest.approx(max(0.2, 0.6 - 2.4 * (0.25 - 0.15)))
    f.set_tracking_error(1.0)
    assert f.allowed_speed_m_s(0.1) == pytest.approx(0.2)
    f.set_tracking_error(0.0)
    assert f.allowed_speed_m_s(0.1) == pytest.approx(on_path)


def test_a_turn_near_a_wall_is_flown_slower_than_the_same_turn_in_the_open_or_a_straight_past_the_wall():
    """The vehicle follows a change of heading late and slides off the path by about speed x TURN_LAG_S x the turn:
    where that would eat the clearance (a turn through a door), the turn is flown slower."""
    from onboard.trajectory import CLEAR_FROM_M, TURN_LAG_S

    corner = np.concatenate([np.linspace([0.0, 0.0], [3.0, 0.0], 16)[:-1], np.linspace([3.0, 0.0], [3.0, 3.0], 16)])
    straight = np.linspace([0.0, 0.0], [6.0, 0.0], 31)

    def peak_cap(points: np.ndarray, clearance_m: float) -> tuple[float, float]:
        traj = time_parameterise(points, points[0], 0.0, 2.0, 1.5)
        f = Follower(traj, 0.0, lateral_accel_m_s2=100.0, clearance_m=np.full(len(traj.points_ne), clearance_m))
        at_turn = int(np.argmin(np.linalg.norm(traj.points_ne - [3.0, 0.0], axis=1)))
        return float(f.clear_caps_m_s[at_turn]), float(f.turns_rad[at_turn])

    near, turn = peak_cap(corner, 0.45)
    open_cap, _ = peak_cap(corner, 2.0)
    along, _ = peak_cap(straight, 0.45)
    assert turn == pytest.approx(math.pi / 2, abs=0.1)
    assert near == pytest.approx(max(0.2, (0.45 - CLEAR_FROM_M) / (TURN_LAG_S * turn)), rel=1e-6)
    assert near < 0.5 < along == pytest.approx(0.6 + 2.4 * (0.45 - 0.25))  # past the wall, straight: as before
    assert open_cap == pytest.approx(2.0)  # in the open the turn's own cap (lateral acceleration) is what limits
