"""Flight state machine of the mock autopilot, after PX4's commander and navigator.

Arming (with checks), modes (hold, takeoff, land, return, offboard, stick-centred manual modes),
land detection, offboard-loss failsafe (COM_OF_LOSS_T -> COM_OBL_RC_ACT) and auto-disarm
(COM_DISARM_LAND, COM_DISARM_PRFLT). Pure logic: every call takes the time and the true state;
`update()` runs once per dynamics step and returns the Target the controller tracks.
MAVLink encoding lives elsewhere; results are MAV_RESULT numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sim.autopilot.dynamics import IDLE, RigidState, Target
from sim.autopilot.modes import FlightMode
from sim.autopilot.params import Params


class Result(IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(IntEnum):
    """MAV_LANDED_STATE values."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


# COM_OBL_RC_ACT -> what happens (PX4's numbering)
OFFBOARD_LOSS_ACTIONS: dict[int, str] = {
    0: "position",
    1: "altitude",
    2: "manual",
    3: "return",
    4: "land",
    5: "hold",
    6: "terminate",
    7: "disarm",
}
MANUAL_MODES = (FlightMode.MANUAL, FlightMode.STABILIZED, FlightMode.ALTCTL, FlightMode.POSCTL)
LIFTOFF_HEIGHT_M = 0.1  # above this the land detector says "in air"
TAKEOFF_DONE_M = 0.1  # takeoff ends (-> hold) this close to its altitude, like PX4's navigator
RETURN_REACHED_M = 0.3  # return: start landing this close to home horizontally


@dataclass
class Event:
    """Something to tell the operator (sent as STATUSTEXT)."""

    severity: int  # MAV_SEVERITY: 2 critical, 4 warning, 6 info
    text: str


class Commander:
    """Arming state, flight mode and landed state of one vehicle."""

    def __init__(self, params: Params, home_ned_m: np.ndarray, now_s: float = 0.0) -> None:
        self.params = params
        self.armed = False
        self.mode = FlightMode.HOLD  # PX4 boots into Hold when it has a position estimate
        self.landed_state = LandedState.ON_GROUND
        self.home_ned_m = np.asarray(home_ned_m, dtype=np.float64).copy()
        self.preflight_ok = True  # False = a failing pre-arm check (for tests of arming refusal)
        self.terminated = False  # flight termination latches until restart, as in PX4
        self.failsafe: str = ""  # active failsafe reason, "" if none
        self.failsafe_at_s = math.nan
        self.events: list[Event] = []
        self.version = 0  # bumps on every arm/mode/landed change: send a heartbeat at once
        self._offboard_target: Target | None = None
        self._offboard_stamp_s = -math.inf
        self._hold_target: Target = IDLE
        self._return_phase = ""
        self._return_down_m = 0.0
        self._armed_at_s = now_s
        self._took_off = False
        self._ground_since_s: float | None = None
        self._landed_at_s: float | None = None
        self._now_s = now_s

    # ------------------------------------------------------------------ requests (MAVLink commands)

    def arm(self, now_s: float, state: RigidState, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        reason = self._arming_refusal(now_s)
        if reason and not force:
            self._say(4, f"Arming denied: {reason}")
            return Result.DENIED if reason != "no offboard setpoints" else Result.TEMPORARILY_REJECTED
        self.armed = True
        self._armed_at_s = now_s
        self._took_off = not state.on_ground
        self._landed_at_s = None
        self.home_ned_m = state.position_ned_m.copy()  # PX4 sets home on arming
        self.failsafe = ""
        if self.mode == FlightMode.HOLD:
            self._hold_here(state)
        self._say(6, "Armed by external command")
        self._changed()
        return Result.ACCEPTED

    def disarm(self, now_s: float, state: RigidState, force: bool = False, reason: str = "external command") -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if self.landed_state != LandedState.ON_GROUND and not force:
            self._say(4, "Disarming denied: not landed")
            return Result.DENIED
        self.armed = False
        self._say(6, f"Disarmed by {reason}")
        if self.mode in (FlightMode.LAND, FlightMode.RETURN, FlightMode.TAKEOFF):
            self.mode = FlightMode.HOLD  # so the next arming is allowed
        self._changed()
        return Result.ACCEPTED

    def takeoff(
        self, now_s: float, state: RigidState, altitude_amsl_m: float = math.nan, home_amsl_m: float = 0.0
    ) -> Result:
        if not self.armed:
            self._say(4, "Takeoff denied: disarm")
            return Result.DENIED
        height = self.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(altitude_amsl_m):
            height = altitude_amsl_m - home_amsl_m
        if not 0.0 < height < 1000.0:
            return Result.DENIED
        pos = state.position_ned_m.copy()
        pos[2] = self.home_ned_m[2] - height
        self._hold_target = Target(
            position_ned_m=pos, yaw_rad=state.yaw_rad, max_up_speed_m_s=self.params["MPC_TKO_SPEED"]
        )
        self._set_mode(FlightMode.TAKEOFF)
        return Result.ACCEPTED

    def land(self, now_s: float, state: RigidState) -> Result:
        if not self.armed:
            return Result.DENIED
        self._start_land(state)
        return Result.ACCEPTED

    def return_to_launch(self, now_s: float, state: RigidState) -> Result:
        if not self.armed:
            return Result.DENIED
        self._start_return(state)
        return Result.ACCEPTED

    def set_mode(self, now_s: float, state: RigidState, mode: FlightMode) -> Result:
        """DO_SET_MODE / SET_MODE."""
        if mode == self.mode and mode != FlightMode.TAKEOFF:
            return Result.ACCEPTED
        if mode == FlightMode.OFFBOARD:
            if not self._offboard_fresh(now_s):
                self._say(4, "Switching to Offboard is currently not available: no setpoints")
                return Result.TEMPORARILY_REJECTED
            self._set_mode(FlightMode.OFFBOARD)
            return Result.ACCEPTED
        if mode in MANUAL_MODES:
            self._say(4, f"Switching to {mode.name} is currently not available: no RC")
            return Result.DENIED
        if mode == FlightMode.HOLD:
            self._hold_here(state)
            self._set_mode(FlightMode.HOLD)
            return Result.ACCEPTED
        if not self.armed:
            return Result.TEMPORARILY_REJECTED
        if mode == FlightMode.TAKEOFF:
            return self.takeoff(now_s, state)
        if mode == FlightMode.LAND:
            return self.land(now_s, state)
        return self.return_to_launch(now_s, state)

    def offboard_setpoint(self, now_s: float, target: Target) -> None:
        """A valid offboard setpoint arrived (already converted to a Target)."""
        self._offboard_target = target
        self._offboard_stamp_s = now_s

    def offboard_age_s(self, now_s: float) -> float:
        return now_s - self._offboard_stamp_s

    # ------------------------------------------------------------------ the per-step update

    def update(self, now_s: float, state: RigidState) -> Target:
        self._now_s = now_s
        self._detect_landing(now_s, state)
        if self.armed:
            self._auto_disarm(now_s, state)
        if self.armed and self.mode == FlightMode.OFFBOARD and not self._offboard_fresh(now_s):
            self._offboard_lost(now_s, state)
        if not self.armed:
            return IDLE
        return self._target(now_s, state)

    # ------------------------------------------------------------------ internals

    def _arming_refusal(self, now_s: float) -> str:
        if self.terminated:
            return "flight termination active, restart the autopilot"
        if not self.preflight_ok:
            return "preflight checks failed"
        if self.landed_state != LandedState.ON_GROUND:
            return "not landed"
        if self.mode in (FlightMode.LAND, FlightMode.RETURN):
            return f"{self.mode.name} mode is not armable"
        if self.mode == FlightMode.OFFBOARD and not self._offboard_fresh(now_s):
            return "no offboard setpoints"
        return ""

    def _offboard_fresh(self, now_s: float) -> bool:
        return self._offboard_target is not None and self.offboard_age_s(now_s) <= self.params["COM_OF_LOSS_T"]

    def _say(self, severity: int, text: str) -> None:
        self.events.append(Event(severity, text))

    def _changed(self) -> None:
        self.version += 1

    def _set_mode(self, mode: FlightMode) -> None:
        if mode != self.mode:
            self.mode = mode
            self._changed()
        if mode == FlightMode.TAKEOFF and self.landed_state == LandedState.ON_GROUND:
            self._set_landed(LandedState.TAKEOFF)

    def _set_landed(self, landed: LandedState) -> None:
        if landed != self.landed_state:
            self.landed_state = landed
            self._changed()

    def _hold_here(self, state: RigidState) -> None:
        """Hold where a braking vehicle stops (PX4 brakes, then holds)."""
        pos = state.position_ned_m.copy()
        v_xy = state.velocity_ned_m_s[:2]
        speed = float(np.linalg.norm(v_xy))
        if speed > 0.0:
            pos[:2] += v_xy * speed / (2.0 * self.params["MPC_ACC_HOR_MAX"])
        self._hold_target = Target(position_ned_m=pos, yaw_rad=state.yaw_rad)

    def _start_land(self, state: RigidState) -> None:
        self._hold_target = Target(
            position_ned_m=np.array([state.position_ned_m[0], state.position_ned_m[1], np.nan]),
            velocity_ned_m_s=np.array([np.nan, np.nan, self.params["MPC_LAND_SPEED"]]),
            yaw_rad=state.yaw_rad,
        )
        self._set_mode(FlightMode.LAND)

    def _start_return(self, state: RigidState) -> None:
        self._hold_here(state)  # the climb happens over the braking point
        self._return_phase = "climb"
        self._set_mode(FlightMode.RETURN)

    def _return_target(self, state: RigidState) -> Target:
        """Climb to at least RTL_RETURN_ALT, cruise home at that height, then land at home."""
        home = self.home_ned_m
        if self._return_phase == "climb":
            return_down = min(home[2] - self.params["RTL_RETURN_ALT"], float(state.position_ned_m[2]))
            climb_xy = self._hold_target.position_ned_m[:2]
            if state.position_ned_m[2] - return_down < 0.3:
                self._return_phase = "cruise"
                self._return_down_m = return_down
            return Target(position_ned_m=np.array([climb_xy[0], climb_xy[1], return_down]), yaw_rad=state.yaw_rad)
        if self._return_phase == "cruise":
            target = np.array([home[0], home[1], self._return_down_m])
            if np.linalg.norm(state.position_ned_m[:2] - home[:2]) < RETURN_REACHED_M:
                self._return_phase = "land"
            return Target(position_ned_m=target, yaw_rad=state.yaw_rad, max_xy_speed_m_s=self.params["MPC_XY_CRUISE"])
        return Target(
            position_ned_m=np.array([home[0], home[1], np.nan]),
            velocity_ned_m_s=np.array([np.nan, np.nan, self.params["MPC_LAND_SPEED"]]),
            yaw_rad=state.yaw_rad,
        )

    def _target(self, now_s: float, state: RigidState) -> Target:
        mode = self.mode
        if mode == FlightMode.OFFBOARD and self._offboard_target is not None:
            return self._offboard_target
        if mode == FlightMode.RETURN:
            return self._return_target(state)
        if mode == FlightMode.TAKEOFF:
            goal_down = float(self._hold_target.position_ned_m[2])
            if abs(float(state.position_ned_m[2]) - goal_down) < TAKEOFF_DONE_M:
                self._say(6, "Takeoff complete, holding")
                self._set_mode(FlightMode.HOLD)  # keep the takeoff target as the hold target
            return self._hold_target
        if self.landed_state == LandedState.ON_GROUND and mode != FlightMode.LAND:
            # Armed on the ground in Hold or a manual mode: motors idle, stays put.
            return Target(velocity_ned_m_s=np.array([0.0, 0.0, 0.5]))
        if mode in (FlightMode.MANUAL, FlightMode.STABILIZED):
            # Sticks centred, no RC: level attitude, hover thrust; velocity decays (drag stand-in).
            return Target(velocity_ned_m_s=np.zeros(3))
        if mode == FlightMode.ALTCTL:
            return Target(
                position_ned_m=np.array([np.nan, np.nan, self._hold_target.position_ned_m[2]]),
                velocity_ned_m_s=np.array([0.0, 0.0, np.nan]),
            )
        return self._hold_target  # HOLD, POSCTL, LAND

    def _detect_landing(self, now_s: float, state: RigidState) -> None:
        """PX4's land detector, reduced: on the ground and still for LNDMC_TRIG_TIME = landed."""
        if state.height_m > LIFTOFF_HEIGHT_M:
            self._took_off = True
        if self.landed_state == LandedState.ON_GROUND:
            if not state.on_ground and state.height_m > LIFTOFF_HEIGHT_M:
                self._landed_at_s = None
                self._set_landed(self._air_state())
            return
        if not state.on_ground:
            self._ground_since_s = None
            self._set_landed(self._air_state())
            return
        if self._ground_since_s is None:
            self._ground_since_s = now_s
        if now_s - self._ground_since_s >= self.params["LNDMC_TRIG_TIME"]:
            self._ground_since_s = None
            self._landed_at_s = now_s
            self._set_landed(LandedState.ON_GROUND)
            self._say(6, "Landing detected")

    def _air_state(self) -> LandedState:
        if self.mode == FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode == FlightMode.LAND or (self.mode == FlightMode.RETURN and self._return_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _auto_disarm(self, now_s: float, state: RigidState) -> None:
        if self.landed_state != LandedState.ON_GROUND:
            return
        after_land = self.params["COM_DISARM_LAND"]
        preflight = self.params["COM_DISARM_PRFLT"]
        if self._took_off and self._landed_at_s is not None and after_land >= 0:
            if now_s - self._landed_at_s >= after_land:
                self.disarm(now_s, state, reason="auto disarm on land")
        elif not self._took_off and preflight >= 0 and now_s - self._armed_at_s >= preflight:
            self.disarm(now_s, state, reason="auto preflight disarming")

    def _offboard_lost(self, now_s: float, state: RigidState) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        name = OFFBOARD_LOSS_ACTIONS.get(action, "hold")
        self.failsafe = "offboard lost"
        self.failsafe_at_s = now_s
        self._say(2, f"Failsafe: no offboard setpoints for {self.params['COM_OF_LOSS_T']:.1f} s, activating {name}")
        self._apply_failsafe(name, now_s, state)

    def _apply_failsafe(self, name: str, now_s: float, state: RigidState) -> None:
        actions: dict[str, Callable[[], None]] = {
            "position": lambda: self._hold_in(FlightMode.POSCTL, state),
            "altitude": lambda: self._hold_in(FlightMode.ALTCTL, state),
            "manual": lambda: self._hold_in(FlightMode.MANUAL, state),
            "return": lambda: self._start_return(state),
            "land": lambda: self._start_land(state),
            "hold": lambda: self._hold_in(FlightMode.HOLD, state),
            "terminate": lambda: self._terminate(now_s, state),
            "disarm": lambda: self._force_disarm(now_s, state, "failsafe"),
        }
        actions[name]()

    def _force_disarm(self, now_s: float, state: RigidState, reason: str) -> None:
        self.disarm(now_s, state, force=True, reason=reason)

    def _hold_in(self, mode: FlightMode, state: RigidState) -> None:
        self._hold_here(state)
        self._set_mode(mode)

    def _terminate(self, now_s: float, state: RigidState) -> None:
        self.terminated = True
        self._force_disarm(now_s, state, "flight termination")
