"""The mock's EKF2-like external-vision estimate and the position-loss failsafe, as pure logic."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.autopilot.commander import Commander, LandedState, Result
from sim.autopilot.dynamics import RigidState, Target
from sim.autopilot.estimator import CONST_POS, POS_HORIZ_REL, Estimator, EvSample
from sim.autopilot.modes import FlightMode
from sim.autopilot.params import Params

INDOOR = {"EKF2_GPS_CTRL": 0, "EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "SIM_EKF_RW": 0.0}
DT = 0.004


def sample(t_s: float, pos: list[float], reset: int = 0, yaw: float = 0.0, var: float = math.nan) -> EvSample:
    return EvSample(t_s, np.array(pos, dtype=float), yaw, np.full(3, var), math.nan, reset, 0)


def run(est: Estimator, truth: RigidState, t0: float, t1: float) -> float:
    t = t0
    while t < t1:
        est.update(t, truth, DT)
        t += DT
    return t


def test_gps_on_by_default_means_the_truth() -> None:
    est = Estimator(Params())
    truth = RigidState.at_rest(np.array([1.0, 2.0, 0.0]), 0.3)
    assert est.gps and est.estimate(truth) is truth and est.xy_valid(0.0)
    assert est.fuse(0.0, sample(0.0, [9.0, 9.0, 9.0])) == "ignored_gps"


def test_without_gps_the_position_comes_only_from_ev() -> None:
    est = Estimator(Params(INDOOR))
    truth = RigidState.at_rest(np.array([1.0, 2.0, 0.0]), 0.0)
    t = run(est, truth, 0.0, 0.2)
    assert not est.xy_valid(t)  # no EV yet: no position
    assert est.status_flags(t) & CONST_POS and not est.status_flags(t) & POS_HORIZ_REL
    # The VIO's frame is 0.5 m off the truth (a VIO origin): the estimate follows the VIO, not the truth.
    assert est.fuse(t, sample(t - 0.02, [1.5, 2.0, 0.0])) == ""
    pos = est.estimate(truth).position_ned_m
    assert np.allclose(pos, [1.5, 2.0, 0.0], atol=1e-9)
    assert est.xy_valid(t) and est.status_flags(t) & POS_HORIZ_REL


def test_ev_delay_places_the_sample_in_the_past() -> None:
    """EKF2_EV_DELAY: a VIO that reports late stamps is compared with where the vehicle was then."""
    est = Estimator(Params({**INDOOR, "EKF2_EV_DELAY": 100.0}))
    t = 0.0
    for k in range(200):  # moving north at 1 m/s
        truth = RigidState.at_rest(np.array([k * DT, 0.0, 0.0]), 0.0)
        est.update(t, truth, DT)
        t += DT
    now_truth = truth.position_ned_m[0]
    # The VIO measured the current position but stamps it "now": with 100 ms delay EKF2 compares
    # it with the state 100 ms ago and so believes the vehicle is 0.1 m further on.
    est.fuse(t, sample(t, [now_truth, 0.0, 0.0]))
    assert abs(est.error_m[0] - 0.1) < 0.01


def test_gate_rejects_an_outlier_and_reset_counter_accepts_a_jump() -> None:
    est = Estimator(Params(INDOOR))
    truth = RigidState.at_rest(np.zeros(3), 0.0)
    t = run(est, truth, 0.0, 0.1)
    est.fuse(t, sample(t, [0.0, 0.0, 0.0], var=0.01**2))
    t = run(est, truth, t, t + 0.1)
    assert est.fuse(t, sample(t, [3.0, 0.0, 0.0], var=0.01**2)) == "rejected_gate"
    assert abs(est.estimate(truth).position_ned_m[0]) < 0.05
    assert est.fuse(t, sample(t, [3.0, 0.0, 0.0], reset=1, var=0.01**2)) == ""  # a VIO reset: EKF2 resets to it
    assert abs(est.estimate(truth).position_ned_m[0] - 3.0) < 1e-9


def test_noaid_timeout_invalidates_the_position() -> None:
    est = Estimator(Params({**INDOOR, "EKF2_NOAID_TOUT": 1_000_000}))
    truth = RigidState.at_rest(np.zeros(3), 0.0)
    t = run(est, truth, 0.0, 0.1)
    est.fuse(t, sample(t, [0.0, 0.0, 0.0]))
    assert est.xy_valid(t + 0.9) and not est.xy_valid(t + 1.1)


def test_ev_ctrl_choices() -> None:
    truth = RigidState.at_rest(np.zeros(3), 0.0)
    off = Estimator(Params({**INDOOR, "EKF2_EV_CTRL": 0}))
    assert off.fuse(0.0, sample(0.0, [0.0, 0.0, 0.0])) == "not_enabled"
    no_height = Estimator(Params({**INDOOR, "EKF2_EV_CTRL": 9}))  # horizontal + yaw, baro height
    run(no_height, truth, 0.0, 0.1)
    no_height.fuse(0.1, sample(0.1, [0.2, 0.0, -0.7], yaw=0.3))
    est = no_height.estimate(truth)
    assert abs(est.position_ned_m[0] - 0.2) < 1e-9 and est.position_ned_m[2] == 0.0
    assert abs(est.yaw_rad - 0.3) < 1e-9


@settings(max_examples=300, deadline=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(0, 255),
    st.integers(-1, 100),
)
def test_any_sample_is_fused_or_refused_never_breaks_the_estimate(t, pos, var, reset, quality) -> None:
    est = Estimator(Params(INDOOR))
    truth = RigidState.at_rest(np.zeros(3), 0.0)
    run(est, truth, 0.0, 0.05)
    est.fuse(0.05, EvSample(t, np.array(pos), 0.0, np.full(3, var), var, reset, quality))
    assert np.all(np.isfinite(est.estimate(truth).position_ned_m))


def hover(pos: list[float]) -> RigidState:
    s = RigidState.at_rest(np.array(pos, dtype=float), 0.0)
    return RigidState(s.position_ned_m, s.velocity_ned_m_s, s.accel_ned_m_s2, 0, 0, 0, s.rates_rad_s, 0.0, False)


def test_commander_refuses_arming_without_a_position_and_fails_safe_when_it_goes() -> None:
    params = Params(INDOOR)
    valid = [False]
    cmd = Commander(params, np.zeros(3))
    cmd.position_valid = lambda now_s: valid[0]
    ground = RigidState.at_rest(np.zeros(3), 0.0)
    assert cmd.arm(0.0, ground) == Result.DENIED
    assert any("no valid local position" in e.text for e in cmd.events)
    valid[0] = True
    assert cmd.arm(0.1, ground) == Result.ACCEPTED
    cmd.offboard_setpoint(0.2, Target(position_ned_m=np.array([0.0, 0.0, -1.5])))
    assert cmd.set_mode(0.2, ground, FlightMode.OFFBOARD) == Result.ACCEPTED
    air = hover([0.0, 0.0, -1.5])
    cmd.update(0.3, air)
    assert cmd.landed_state != LandedState.ON_GROUND and cmd.mode == FlightMode.OFFBOARD
    valid[0] = False  # EV lost long enough: EKF2 declares the position invalid
    cmd.offboard_setpoint(0.35, Target(position_ned_m=np.array([0.0, 0.0, -1.5])))
    target = cmd.update(0.4, air)
    assert cmd.mode == FlightMode.LAND and cmd.descending and cmd.failsafe == "position lost"
    assert np.all(np.isnan(target.position_ned_m)) and target.velocity_ned_m_s[2] == params["MPC_LAND_SPEED"]
    assert any("no local position, activating descend" in e.text for e in cmd.events)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 2**64 - 1),
    st.integers(0, 255),
    st.integers(0, 255),
    st.lists(finite_or_not, min_size=7, max_size=7),
    st.lists(finite_or_not, min_size=21, max_size=21),
    st.integers(0, 255),
    st.integers(-128, 127),
)
def test_any_odometry_message_is_counted_never_raises(time_usec, frame, estimator_type, v, cov, reset, quality) -> None:
    """ODOMETRY as a hostile or broken VIO sends it, through the autopilot's message handler."""
    from collections import Counter
    from types import SimpleNamespace

    from sim.autopilot.link import mavlink
    from sim.autopilot.protocol import Protocol

    params = Params(INDOOR)
    est = Estimator(params)
    counters: Counter[str] = Counter()
    truth = RigidState.at_rest(np.zeros(3), 0.0)
    proto = Protocol(Commander(params, np.zeros(3)), params, None, counters, lambda: truth, None, est)  # type: ignore[arg-type]
    run(est, truth, 0.0, 0.05)
    msg = mavlink.MAVLink_odometry_message(
        time_usec, frame, 18, v[0], v[1], v[2], v[3:7], 0, 0, 0, 0, 0, 0, cov, cov, reset, estimator_type, quality
    )
    proto.handle(SimpleNamespace(name="onboard"), None, msg, 0.05)  # type: ignore[arg-type]
    assert counters["handler_errors"] == 0
    assert np.all(np.isfinite(est.estimate(truth).position_ned_m))
