"""Quadrotor model: tracking, limits, response lag, yaw, ground contact (simulated time)."""

import math

import numpy as np
import pytest

from sim.autopilot.dynamics import IDLE, Limits, RigidState, Target, step
from sim.autopilot.params import Params

DT = 1 / 250


def run(state: RigidState, target: Target, seconds: float, params: Params | None = None) -> list[RigidState]:
    lim = Limits.from_params(params or Params())
    out = []
    for _ in range(int(seconds / DT)):
        state = step(state, target, lim, DT)
        out.append(state)
    return out


def hovering(down_m: float = -2.0) -> RigidState:
    return RigidState(np.array([0.0, 0.0, down_m]), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0, np.zeros(3), 0.0, False)


class TestStep:
    def test_position_tracking_converges(self) -> None:
        traj = run(hovering(), Target(position_ned_m=np.array([3.0, -2.0, -2.5]), yaw_rad=0.0), 12.0)
        assert np.linalg.norm(traj[-1].position_ned_m - [3.0, -2.0, -2.5]) < 0.02
        overshoot = max(s.position_ned_m[0] for s in traj) - 3.0
        assert overshoot < 0.3

    def test_velocity_limit(self) -> None:
        p = Params({"MPC_XY_VEL_MAX": 1.0})
        traj = run(hovering(), Target(position_ned_m=np.array([50.0, 0.0, -2.0])), 10.0, p)
        speeds = [np.linalg.norm(s.velocity_ned_m_s[:2]) for s in traj]
        assert max(speeds) <= 1.01  # the lag may overshoot by a hair
        assert speeds[-1] > 0.95

    def test_acceleration_limit_and_lag(self) -> None:
        p = Params({"MPC_ACC_HOR_MAX": 2.0})
        traj = run(hovering(), Target(velocity_ned_m_s=np.array([5.0, 0.0, 0.0])), 3.0, p)
        accs = [np.linalg.norm(s.accel_ned_m_s2[:2]) for s in traj]
        assert max(accs) <= 2.0 + 1e-6
        # first-order lag: 0.1 s after the step the acceleration is well below its final value
        assert accs[int(0.1 / DT)] < 0.6 * 2.0
        assert traj[-1].pitch_rad < 0  # nose down to accelerate north

    def test_velocity_setpoint_tracked(self) -> None:
        traj = run(hovering(), Target(velocity_ned_m_s=np.array([0.0, 0.8, 0.0])), 5.0)
        assert abs(traj[-1].velocity_ned_m_s[1] - 0.8) < 0.01
        assert abs(traj[-1].position_ned_m[2] + 2.0) < 0.01

    def test_yaw_rate_limited_in_auto(self) -> None:
        traj = run(hovering(), Target(position_ned_m=np.array([0.0, 0.0, -2.0]), yaw_rad=math.pi / 2), 1.0)
        max_rate = max(abs(s.rates_rad_s[2]) for s in traj)
        assert max_rate <= math.radians(45) + 1e-6
        assert 0.3 < traj[-1].yaw_rad < math.pi / 2

    def test_yaw_rate_setpoint(self) -> None:
        traj = run(hovering(), Target(position_ned_m=np.array([0.0, 0.0, -2.0]), yaw_rate_rad_s=1.0), 2.0)
        assert abs(traj[-1].rates_rad_s[2] - 1.0) < 0.01

    def test_ground_stops_descent(self) -> None:
        traj = run(hovering(-1.0), Target(velocity_ned_m_s=np.array([0.0, 0.0, 0.7])), 4.0)
        assert traj[-1].on_ground and traj[-1].position_ned_m[2] == 0.0
        assert np.all(traj[-1].velocity_ned_m_s == 0)

    def test_disarmed_falls_and_stays_on_ground(self) -> None:
        traj = run(hovering(-1.0), IDLE, 1.0)
        assert traj[-1].on_ground
        still = run(RigidState.at_rest(np.array([1.0, 2.0, 0.0]), 0.3), IDLE, 0.5)
        assert np.allclose(still[-1].position_ned_m, [1.0, 2.0, 0.0]) and abs(still[-1].yaw_rad - 0.3) < 1e-9

    def test_takes_off_from_ground_when_commanded_up(self) -> None:
        traj = run(RigidState.at_rest(np.zeros(3), 0.0), Target(position_ned_m=np.array([0.0, 0.0, -1.0])), 5.0)
        assert abs(traj[-1].position_ned_m[2] + 1.0) < 0.05 and not traj[-1].on_ground

    def test_quaternion_is_unit_and_matches_yaw(self) -> None:
        traj = run(hovering(), Target(position_ned_m=np.array([0.0, 0.0, -2.0]), yaw_rad=1.0), 5.0)
        q = traj[-1].q_wxyz
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        assert abs(2 * math.atan2(q[3], q[0]) - 1.0) < 0.01


@pytest.mark.bench
def test_bench_step(benchmark) -> None:
    """Cost of one dynamics step; the real-time loop has 1/sim_rate_hz = 4 ms for it and the rest."""
    lim = Limits.from_params(Params())
    target = Target(position_ned_m=np.array([3.0, 1.0, -2.0]), yaw_rad=0.5)
    state = benchmark(step, hovering(), target, lim, DT)
    assert np.all(np.isfinite(state.position_ned_m))
