"""Flight state machine in simulated time: arming, takeoff, land, return, offboard, failsafes, auto-disarm."""

import math

import numpy as np
import pytest

from sim.autopilot.commander import Commander, LandedState, Result
from sim.autopilot.dynamics import Limits, RigidState, Target, step
from sim.autopilot.modes import FlightMode
from sim.autopilot.params import Params

DT = 1 / 250


class Sim:
    """Commander + dynamics on a simulated clock."""

    def __init__(self, **params: float) -> None:
        self.params = Params({"MIS_TAKEOFF_ALT": 1.0, **params})
        self.state = RigidState.at_rest(np.zeros(3), 0.0)
        self.t = 0.0
        self.c = Commander(self.params, self.state.position_ned_m, 0.0)
        self.lim = Limits.from_params(self.params)
        self.stream: Target | None = None  # re-sent every 48 ms, like MAVSDK's 20 Hz stream
        self.last_setpoint_s = -1.0

    def run(self, seconds: float, until=None) -> float:
        end = self.t + seconds
        while self.t < end:
            if self.stream is not None and round(self.t / DT) % 12 == 0:
                self.c.offboard_setpoint(self.t, self.stream)
                self.last_setpoint_s = self.t
            self.state = step(self.state, self.c.update(self.t, self.state), self.lim, DT)
            self.t += DT
            if until is not None and until(self):
                return self.t
        return self.t

    def takeoff(self) -> None:
        assert self.c.arm(self.t, self.state) == Result.ACCEPTED
        assert self.c.takeoff(self.t, self.state) == Result.ACCEPTED
        self.run(10.0, until=lambda s: s.c.mode == FlightMode.HOLD)
        assert self.c.mode == FlightMode.HOLD


class TestArming:
    def test_arm_and_preflight_auto_disarm(self) -> None:
        s = Sim(COM_DISARM_PRFLT=3.0)
        assert s.c.arm(0.0, s.state) == Result.ACCEPTED and s.c.armed
        t = s.run(5.0, until=lambda s: not s.c.armed)
        assert 2.9 < t < 3.1

    def test_failing_checks_deny(self) -> None:
        s = Sim()
        s.c.preflight_ok = False
        assert s.c.arm(0.0, s.state) == Result.DENIED and not s.c.armed
        assert any("Arming denied" in e.text for e in s.c.events)

    def test_not_armable_in_land(self) -> None:
        s = Sim()
        s.c.mode = FlightMode.LAND
        assert s.c.arm(0.0, s.state) == Result.DENIED

    def test_disarm_in_air_needs_force(self) -> None:
        s = Sim()
        s.takeoff()
        assert s.c.disarm(s.t, s.state) == Result.DENIED and s.c.armed
        assert s.c.disarm(s.t, s.state, force=True) == Result.ACCEPTED and not s.c.armed

    def test_takeoff_needs_arming(self) -> None:
        s = Sim()
        assert s.c.takeoff(0.0, s.state) == Result.DENIED


class TestFlight:
    def test_takeoff_to_param_altitude_then_hold(self) -> None:
        s = Sim(MIS_TAKEOFF_ALT=1.7)
        s.c.arm(0.0, s.state)
        s.c.takeoff(0.0, s.state)
        s.run(0.5)
        assert s.c.landed_state == LandedState.TAKEOFF
        s.run(10.0, until=lambda s: s.c.mode == FlightMode.HOLD)
        s.run(3.0)
        assert abs(s.state.height_m - 1.7) < 0.02
        assert s.c.landed_state == LandedState.IN_AIR

    def test_land_detect_and_auto_disarm(self) -> None:
        s = Sim()
        s.takeoff()
        assert s.c.land(s.t, s.state) == Result.ACCEPTED
        s.run(0.2)
        assert s.c.landed_state == LandedState.LANDING
        t_ground = s.run(10.0, until=lambda s: s.state.on_ground)
        t_landed = s.run(5.0, until=lambda s: s.c.landed_state == LandedState.ON_GROUND)
        t_disarm = s.run(5.0, until=lambda s: not s.c.armed)
        assert t_landed - t_ground == pytest.approx(1.0, abs=0.02)  # LNDMC_TRIG_TIME
        assert t_disarm - t_landed == pytest.approx(2.0, abs=0.02)  # COM_DISARM_LAND
        assert s.c.mode == FlightMode.HOLD  # armable again

    def test_return_climbs_flies_home_and_lands(self) -> None:
        s = Sim(RTL_RETURN_ALT=3.0, MPC_XY_CRUISE=2.0)
        s.takeoff()
        s.stream = Target(position_ned_m=np.array([4.0, 3.0, -1.0]), yaw_rad=0.0)
        s.run(0.1)
        assert s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD) == Result.ACCEPTED
        s.run(8.0)
        s.stream = None
        assert s.c.return_to_launch(s.t, s.state) == Result.ACCEPTED
        heights: list[float] = []
        speeds: list[float] = []

        def record(s: Sim) -> bool:
            heights.append(s.state.height_m)
            speeds.append(float(np.linalg.norm(s.state.velocity_ned_m_s[:2])))
            return not s.c.armed

        s.run(30.0, until=record)
        assert not s.c.armed
        assert max(heights) > 2.9 and max(speeds) < 2.05
        assert np.linalg.norm(s.state.position_ned_m[:2]) < 0.35

    def test_offboard_needs_fresh_setpoints(self) -> None:
        s = Sim()
        s.takeoff()
        assert s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD) == Result.TEMPORARILY_REJECTED
        s.c.offboard_setpoint(s.t, Target(position_ned_m=np.array([0.0, 0.0, -1.0])))
        s.run(1.2)  # older than COM_OF_LOSS_T now
        assert s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD) == Result.TEMPORARILY_REJECTED
        s.c.offboard_setpoint(s.t, Target(position_ned_m=np.array([0.0, 0.0, -1.0])))
        assert s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD) == Result.ACCEPTED

    def test_manual_modes_refused_without_rc(self) -> None:
        s = Sim()
        assert s.c.set_mode(0.0, s.state, FlightMode.POSCTL) == Result.DENIED


EXPECTED = {
    0: FlightMode.POSCTL,
    1: FlightMode.ALTCTL,
    2: FlightMode.MANUAL,
    3: FlightMode.RETURN,
    4: FlightMode.LAND,
    5: FlightMode.HOLD,
    6: FlightMode.OFFBOARD,
    7: FlightMode.OFFBOARD,
}


class TestOffboardLoss:
    @pytest.mark.parametrize("action", sorted(EXPECTED))
    def test_each_action_after_loss_time(self, action: int) -> None:
        s = Sim(COM_OBL_RC_ACT=action, COM_OF_LOSS_T=0.5)
        s.takeoff()
        s.stream = Target(position_ned_m=np.array([1.0, 0.0, -1.0]), yaw_rad=0.0)
        s.run(0.1)
        assert s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD) == Result.ACCEPTED
        s.run(2.0)
        s.stream = None
        t = s.run(3.0, until=lambda s: s.c.failsafe != "")
        assert t - s.last_setpoint_s == pytest.approx(0.5, abs=0.01)
        assert s.c.mode == EXPECTED[action]
        if action in (6, 7):  # terminate / disarm: motors off, it falls
            assert not s.c.armed
            s.run(2.0)
            assert s.state.on_ground
        else:
            assert s.c.armed
        if action == 6:
            assert s.c.arm(s.t, s.state) == Result.DENIED  # termination latches
        if action in (0, 1, 5):  # holds where it braked
            here = s.state.position_ned_m.copy()
            s.run(3.0)
            assert np.linalg.norm(s.state.position_ned_m - here) < 0.3
        if action == 4:
            s.run(10.0, until=lambda s: not s.c.armed)
            assert not s.c.armed and s.state.on_ground

    def test_no_failsafe_while_streaming(self) -> None:
        s = Sim()
        s.takeoff()
        s.stream = Target(position_ned_m=np.array([0.0, 0.0, -1.0]))
        s.run(0.1)
        s.c.set_mode(s.t, s.state, FlightMode.OFFBOARD)
        s.run(5.0)
        assert s.c.mode == FlightMode.OFFBOARD and s.c.failsafe == ""
        assert math.isnan(s.c.failsafe_at_s)
