"""Flight state machine of the mock autopilot, after PX4's commander and navigator.

Arming (with checks), modes (hold with reposition, takeoff, land, return, mission, orbit, offboard,
manual modes on virtual RC), land detection, failsafes (offboard loss COM_OF_LOSS_T -> COM_OBL_RC_ACT,
RC loss COM_RC_LOSS_T -> NAV_RCL_ACT, geofence GF_ACTION) and auto-disarm (COM_DISARM_LAND,
COM_DISARM_PRFLT). Pure logic: every call takes the time and the true state;
`update()` runs once per dynamics step and returns the Target the controller tracks.
MAVLink encoding lives elsewhere; results are MAV_RESULT numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sim.autopilot import geofence
from sim.autopilot.dynamics import IDLE, RigidState, Target
from sim.autopilot.mission import MissionType, Plans
from sim.autopilot.modes import FlightMode
from sim.autopilot.navigator import (
    ManualHold,
    MissionRunner,
    Orbit,
    Sticks,
    goto_target,
    manual_target,
)
from sim.autopilot.params import Params
from sim.autopilot.telemetry import Origin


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
# NAV_RCL_ACT -> what happens (PX4's numbering; 4 is unused)
RC_LOSS_ACTIONS: dict[int, str] = {0: "none", 1: "hold", 2: "return", 3: "land", 5: "terminate", 6: "disarm"}
MANUAL_MODES = (FlightMode.MANUAL, FlightMode.STABILIZED, FlightMode.ALTCTL, FlightMode.POSCTL)
# Modes that need a valid local (horizontal) position estimate: PX4 refuses to arm in them without
# one, and leaves them (position-loss failsafe) when it goes invalid in flight.
POSITION_MODES = (
    FlightMode.POSCTL,
    FlightMode.ORBIT,
    FlightMode.MISSION,
    FlightMode.HOLD,
    FlightMode.TAKEOFF,
    FlightMode.RETURN,
    FlightMode.OFFBOARD,
)
RCL_EXCEPT_BITS = {FlightMode.MISSION: 1, FlightMode.HOLD: 2, FlightMode.OFFBOARD: 4}  # COM_RCL_EXCEPT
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

    def __init__(
        self, params: Params, home_ned_m: np.ndarray, now_s: float = 0.0, origin: Origin | None = None
    ) -> None:
        self.params = params
        self.origin = origin or Origin()
        self.plans = Plans()  # mission, fence and rally plans (the protocol uploads into it)
        self.fence = geofence.Fence()
        self.fence_breached = False
        self.mission_reached: list[int] = []  # MISSION_ITEM_REACHED to send
        self._fence_version = -1
        self._mission: MissionRunner | None = None
        self.mission_finished = False  # the last item was reached (MISSION_CURRENT then says COMPLETE)
        self._orbit: Orbit | None = None
        self._sticks = Sticks()
        self._sticks_stamp_s = -math.inf
        self._rc_since_arming = False
        self._manual_hold = ManualHold()
        self.armed = False
        self.mode = FlightMode.HOLD  # PX4 boots into Hold when it has a position estimate
        self.landed_state = LandedState.ON_GROUND
        self.home_ned_m = np.asarray(home_ned_m, dtype=np.float64).copy()
        self.preflight_ok = True  # False = a failing pre-arm check (for tests of arming refusal)
        self.terminated = False  # flight termination latches until restart, as in PX4
        self.failsafe: str = ""  # active failsafe reason, "" if none
        # The estimator's "horizontal position valid" (EKF2's, through the vehicle); always valid by default.
        self.position_valid: Callable[[float], bool] = lambda now_s: True
        self.descending = False  # Descend: PX4's landing without a position (reported as Land)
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
        # PX4 only fails safe on a loss of RC it had while armed, not on RC that was never there.
        self._rc_since_arming = self._rc_fresh(now_s)
        self.fence_breached = False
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
        # PX4 navigator takeoff.cpp: no altitude -> MIS_TAKEOFF_ALT above home; an altitude below that
        # minimum is raised to it (with a critical message), never refused; never descend to take off.
        min_height = self.params["MIS_TAKEOFF_ALT"]
        height = min_height
        if math.isfinite(altitude_amsl_m):
            height = altitude_amsl_m - home_amsl_m
            if height >= 10000.0:
                return Result.DENIED
            if height < min_height - 0.1:
                self._say(2, f"Using minimum takeoff altitude: {min_height:.2f} m")
            height = max(height, min_height)
        else:
            self._say(6, f"Using minimum takeoff altitude: {min_height:.2f} m")
        current_height = float(self.home_ned_m[2] - state.position_ned_m[2])
        if height < current_height:
            self._say(2, "Already higher than takeoff altitude")
            height = current_height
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
            if not self._rc_fresh(now_s):
                self._say(4, f"Switching to {mode.name} is currently not available: no RC")
                return Result.DENIED
            self._manual_hold = ManualHold()
            self._rc_since_arming = self._rc_since_arming or self.armed
            self._set_mode(mode)
            return Result.ACCEPTED
        if mode == FlightMode.ORBIT:
            return Result.DENIED  # PX4 enters Orbit only through MAV_CMD_DO_ORBIT
        if mode == FlightMode.MISSION:
            return self.start_mission(now_s, state)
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

    def start_mission(self, now_s: float, state: RigidState) -> Result:
        """AUTO.MISSION (DO_SET_MODE 4/4 or MISSION_START): PX4 refuses it without a valid mission."""
        items = self.plans.plans[MissionType.MISSION]
        if not items:
            self._say(4, "Switching to Mission is currently not available: no valid mission")
            return Result.DENIED
        self._mission = MissionRunner(
            items,
            min(self.plans.current_seq, len(items) - 1),
            self.home_ned_m.copy(),
            self.origin.to_global(self.home_ned_m)[2],
            self._to_local,
            self.params["MPC_XY_CRUISE"],
        )
        self._mission_version = self.plans.version
        self.mission_finished = False
        self._set_mode(FlightMode.MISSION)
        return Result.ACCEPTED

    @property
    def mission_seq(self) -> int:
        """MISSION_CURRENT.seq: the item being flown (or the one a start would fly); the item count once
        finished (PX4 does this, and MAVSDK's is_mission_finished() reads it)."""
        if self.mission_finished:
            return len(self.plans.plans[MissionType.MISSION])
        return self._mission.seq if self._mission is not None else self.plans.current_seq

    def reposition(
        self, now_s: float, state: RigidState, goal_ned_m: np.ndarray, speed_m_s: float, yaw_rad: float
    ) -> Result:
        """MAV_CMD_DO_REPOSITION with the change-mode flag: fly to goal in Hold (PX4 navigator).

        NaN axes of goal keep the current position on that axis; speed <= 0 or NaN = MPC_XY_CRUISE;
        NaN yaw = face the goal while flying. On the ground PX4 switches to Hold and ignores the point.
        """
        goal = np.where(np.isfinite(goal_ned_m), goal_ned_m, state.position_ned_m)
        if self.armed and self.landed_state != LandedState.ON_GROUND:
            if self._fence_blocks(goal):
                self._say(4, "Reposition is outside the geofence")
                return Result.DENIED
            speed = speed_m_s if math.isfinite(speed_m_s) and speed_m_s > 0 else self.params["MPC_XY_CRUISE"]
            speed = min(speed, self.params["MPC_XY_VEL_MAX"])
            self._hold_target = goto_target(state, goal, yaw_rad, speed)
            self._set_mode(FlightMode.HOLD)
            return Result.ACCEPTED
        return self.set_mode(now_s, state, FlightMode.HOLD)

    def orbit(
        self,
        now_s: float,
        state: RigidState,
        centre_ned_m: np.ndarray,
        radius_m: float,
        speed_m_s: float,
        yaw_behaviour: float,
    ) -> Result:
        """MAV_CMD_DO_ORBIT. NaN fields (MAVLink spec, as PX4 reads them): radius, speed, yaw behaviour
        and centre keep the current orbit's values, else the defaults (radius 1 m, 1 m/s, front to
        centre, centre = the current position, altitude = the current altitude)."""
        if not self.armed or self.landed_state == LandedState.ON_GROUND:
            self._say(4, "Orbit is currently not available: not flying")
            return Result.DENIED
        from sim.autopilot.navigator import (  # noqa: PLC0415 (keeps the import list short)
            ORBIT_DEFAULT_SPEED_M_S,
            ORBIT_RADIUS_MAX_M,
            ORBIT_RADIUS_MIN_M,
            orbit_speed_limit_m_s,
        )

        old = self._orbit if self.mode == FlightMode.ORBIT else None
        centre = np.where(
            np.isfinite(centre_ned_m), centre_ned_m, old.centre_ned_m if old is not None else state.position_ned_m
        )
        if math.isfinite(radius_m):
            clockwise = radius_m >= 0  # PX4: a negative radius means counter-clockwise
            radius = abs(radius_m)
        else:
            clockwise = old is None or old.speed_m_s >= 0
            radius = old.radius_m if old is not None else ORBIT_RADIUS_MIN_M
        if not ORBIT_RADIUS_MIN_M <= radius <= ORBIT_RADIUS_MAX_M:
            return Result.DENIED
        if math.isfinite(speed_m_s):
            speed = abs(speed_m_s)
            clockwise = clockwise == (speed_m_s >= 0)  # a negative speed also reverses the direction
        else:
            speed = abs(old.speed_m_s) if old is not None else ORBIT_DEFAULT_SPEED_M_S
        speed = min(speed, orbit_speed_limit_m_s(radius, self.params))
        behaviour = int(yaw_behaviour) if math.isfinite(yaw_behaviour) else (old.yaw_behaviour if old else 0)
        if not 0 <= behaviour <= 4:
            return Result.DENIED
        if self._fence_blocks(centre):
            self._say(4, "Orbit centre is outside the geofence")
            return Result.DENIED
        self._orbit = Orbit(centre, radius, speed if clockwise else -speed, behaviour, state.yaw_rad)
        self._set_mode(FlightMode.ORBIT)
        return Result.ACCEPTED

    def manual_control(self, now_s: float, sticks: Sticks) -> None:
        """MANUAL_CONTROL from a GCS joystick or MAVSDK: PX4 treats it as RC input."""
        self._sticks = sticks
        self._sticks_stamp_s = now_s
        if self.armed:
            self._rc_since_arming = True
        if self.failsafe == "rc lost":
            self.failsafe = ""
            self._say(6, "Manual control regained")

    def load_fence(self) -> None:
        """Rebuild the geofence from the fence plan (after an upload or clear)."""
        items = self.plans.plans[MissionType.FENCE]
        self.fence = geofence.from_items(items, lambda lat, lon: tuple(self.origin.to_local(lat, lon, 0.0)[:2]))
        self._fence_version = self.plans.version

    @property
    def fence_ok(self) -> bool:
        """SYS_STATUS geofence health: healthy unless the vehicle is in breach."""
        return not self.fence_breached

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
        if self.armed and self._rc_since_arming and self.failsafe != "rc lost" and not self._rc_fresh(now_s):
            self._rc_lost(now_s, state)
        if self.armed:
            self._check_fence(now_s, state)
        if self.armed and self.mode in POSITION_MODES and not self.position_valid(now_s):
            self._position_lost(now_s, state)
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
        if self.mode in POSITION_MODES and not self.position_valid(now_s):
            return "no valid local position estimate"
        return ""

    def _rc_fresh(self, now_s: float) -> bool:
        return now_s - self._sticks_stamp_s <= self.params["COM_RC_LOSS_T"]

    def _to_local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        return self.origin.to_local(lat_deg, lon_deg, alt_amsl_m)

    def _fence_breach_at(self, position_ned_m: np.ndarray) -> bool:
        if self._fence_version != self.plans.version:
            self.load_fence()
        return self.fence.breached(position_ned_m) or geofence.breached_limits(
            position_ned_m, self.home_ned_m, self.params["GF_MAX_HOR_DIST"], self.params["GF_MAX_VER_DIST"]
        )

    def _fence_blocks(self, goal_ned_m: np.ndarray) -> bool:
        """PX4's navigator refuses a reposition / orbit outside the fence when GF_ACTION is not 0."""
        return int(self.params["GF_ACTION"]) != 0 and self._fence_breach_at(goal_ned_m)

    def _check_fence(self, now_s: float, state: RigidState) -> None:
        """GF_ACTION once on every new breach (in the air only); the health bit follows the breach."""
        breached = self.landed_state != LandedState.ON_GROUND and self._fence_breach_at(state.position_ned_m)
        if breached == self.fence_breached:
            return
        self.fence_breached = breached
        if not breached:
            return
        action = geofence.GF_ACTIONS.get(int(self.params["GF_ACTION"]), "hold")
        if action == "none":
            return
        self._say(2, "Geofence violated" + ("" if action == "warning" else f", activating {action}"))
        if action == "warning":
            return
        self.failsafe = "geofence"
        self.failsafe_at_s = now_s
        self._apply_failsafe(action, now_s, state)

    def _rc_lost(self, now_s: float, state: RigidState) -> None:
        """No MANUAL_CONTROL for COM_RC_LOSS_T -> NAV_RCL_ACT, except in the COM_RCL_EXCEPT modes."""
        if int(self.params["COM_RCL_EXCEPT"]) & RCL_EXCEPT_BITS.get(self.mode, 0):
            return
        if self.mode not in MANUAL_MODES and self.mode not in RCL_EXCEPT_BITS and self.mode != FlightMode.ORBIT:
            return  # Takeoff, Land, Return: already the failsafe's destination
        self.failsafe = "rc lost"
        self.failsafe_at_s = now_s
        action = RC_LOSS_ACTIONS.get(int(self.params["NAV_RCL_ACT"]), "return")
        self._say(2, f"Failsafe: manual control lost, activating {action}")
        if action != "none":
            self._apply_failsafe(action, now_s, state)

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
        if not self.position_valid(self._now_s):
            self._start_descend(state)
            return
        self.descending = False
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
        if mode == FlightMode.MISSION:
            return self._mission_target(now_s, state)
        if mode == FlightMode.ORBIT and self._orbit is not None:
            return self._orbit.target(state, self.params)
        if mode in MANUAL_MODES and self._rc_fresh(now_s):
            on_ground = self.landed_state == LandedState.ON_GROUND
            if not (on_ground and self._sticks.throttle <= 0.6):  # throttle up to take off, like PX4
                return manual_target(
                    self._sticks,
                    state,
                    self.params,
                    self._manual_hold,
                    position_hold=mode == FlightMode.POSCTL,
                    tilt_control=mode in (FlightMode.MANUAL, FlightMode.STABILIZED),
                )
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

    def _mission_target(self, now_s: float, state: RigidState) -> Target:
        runner = self._mission
        if runner is None:
            self._hold_in(FlightMode.HOLD, state)
            return self._hold_target
        if self._mission_version != self.plans.version:  # a new upload or MISSION_SET_CURRENT while flying
            runner.items = self.plans.plans[MissionType.MISSION]
            runner.seq = self.plans.current_seq
            runner._goal = None
            self._mission_version = self.plans.version
        on_ground = self.landed_state == LandedState.ON_GROUND and state.on_ground
        step = runner.step(now_s, state, on_ground, self.params)
        self.mission_reached.extend(runner.reached)
        runner.reached.clear()
        self.plans.current_seq = min(runner.seq, max(len(runner.items) - 1, 0))
        if step.action in ("return", "done") and runner.seq >= len(runner.items):
            self.mission_finished = True
        if step.action == "return":
            self._mission = None
            self._start_return(state)
            return self._hold_target
        if step.action == "land":
            if self._hold_target.velocity_ned_m_s[2] != self.params["MPC_LAND_SPEED"]:
                self._hold_target = Target(
                    position_ned_m=np.array([state.position_ned_m[0], state.position_ned_m[1], np.nan]),
                    velocity_ned_m_s=np.array([np.nan, np.nan, self.params["MPC_LAND_SPEED"]]),
                    yaw_rad=state.yaw_rad,
                )
            if self.landed_state == LandedState.IN_AIR:
                self._set_landed(LandedState.LANDING)
            return self._hold_target
        if step.action == "done":
            self._mission = None
            self._say(6, "Mission finished")
            self._hold_in(FlightMode.HOLD, state)
            if self.landed_state == LandedState.ON_GROUND:
                return Target(velocity_ned_m_s=np.array([0.0, 0.0, 0.5]))
            return self._hold_target
        assert step.target is not None
        self._hold_target = step.target
        return step.target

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
        landing_mission = (
            self.mode == FlightMode.MISSION
            and self._hold_target.velocity_ned_m_s[2] == self.params["MPC_LAND_SPEED"]
            and np.isnan(self._hold_target.position_ned_m[2])
        )
        if (
            self.mode == FlightMode.LAND
            or landing_mission
            or (self.mode == FlightMode.RETURN and self._return_phase == "land")
        ):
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

    def _position_lost(self, now_s: float, state: RigidState) -> None:
        """Local position invalid in a mode that needs it (PX4 failsafe framework, multicopter):
        Position mode with RC -> COM_POSCTL_NAVL (0 Altitude, 1 Descend); every other mode -> Land,
        which itself needs a position, so PX4 falls back to Descend (level, MPC_LAND_SPEED down,
        reported as AUTO.LAND) and lands and disarms from there."""
        self.failsafe = "position lost"
        self.failsafe_at_s = now_s
        if self.mode == FlightMode.POSCTL and self._rc_fresh(now_s) and int(self.params["COM_POSCTL_NAVL"]) == 0:
            self._say(2, "Failsafe: no local position, activating altitude mode")
            self._hold_in(FlightMode.ALTCTL, state)
            return
        self._say(2, "Failsafe: no local position, activating descend")
        self._start_descend(state)

    def _start_descend(self, state: RigidState) -> None:
        self._hold_target = Target(
            velocity_ned_m_s=np.array([np.nan, np.nan, self.params["MPC_LAND_SPEED"]]), yaw_rad=state.yaw_rad
        )
        self.descending = True
        self._set_mode(FlightMode.LAND)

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
