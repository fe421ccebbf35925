"""Guidance for the mock autopilot's auto and manual modes: mission items, orbit, virtual-RC sticks.

Pure functions and small classes after PX4's navigator (mission.cpp, mission_block.cpp), its Orbit flight
task (FlightTaskOrbit) and the manual position/altitude flight tasks. Each returns a dynamics.Target;
the commander decides which one applies. Positions are local NED metres, angles radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.autopilot import mission as m
from sim.autopilot.dynamics import RigidState, Target
from sim.autopilot.params import Params

NAV_MC_ALT_RAD_M = 0.8  # PX4 NAV_MC_ALT_RAD: vertical acceptance radius of multicopter waypoints
FACE_TARGET_MIN_M = 2.0  # farther than this from the target, auto modes yaw towards it (MPC_YAW_MODE 0)
STICK_DEADZONE = 0.1  # PX4 MPC_HOLD_DZ
BRAKED_M_S = 0.3  # centred sticks: hold the position once slower than this
MAN_YAW_MAX_RAD_S = math.radians(150.0)  # PX4 MPC_MAN_Y_MAX
MAN_TILT_MAX_RAD = math.radians(35.0)  # PX4 MPC_MAN_TILT_MAX
ORBIT_RADIUS_MIN_M = 1.0
ORBIT_RADIUS_MAX_M = 1000.0  # PX4 MC_ORBIT_RAD_MAX
ORBIT_DEFAULT_SPEED_M_S = 1.0


def bearing_rad(from_ned_m: np.ndarray, to_ned_m: np.ndarray) -> float:
    d = to_ned_m[:2] - from_ned_m[:2]
    return math.atan2(float(d[1]), float(d[0]))


def goto_target(state: RigidState, goal_ned_m: np.ndarray, yaw_rad: float, speed_m_s: float) -> Target:
    """Fly straight to goal (NaN axes: hold the current value) at speed; NaN yaw = face the goal."""
    goal = np.where(np.isfinite(goal_ned_m), goal_ned_m, state.position_ned_m)
    yaw = yaw_rad
    if not math.isfinite(yaw):
        far = float(np.linalg.norm(goal[:2] - state.position_ned_m[:2])) > FACE_TARGET_MIN_M
        yaw = bearing_rad(state.position_ned_m, goal) if far else state.yaw_rad
    return Target(position_ned_m=goal, yaw_rad=yaw, max_xy_speed_m_s=speed_m_s)


# ---------------------------------------------------------------------- orbit (MAV_CMD_DO_ORBIT)


@dataclass
class Orbit:
    """PX4 Orbit: circle `centre` at `radius_m`; speed > 0 clockwise seen from above.

    yaw_behaviour (ORBIT_YAW_BEHAVIOUR): 0 front to centre, 1 initial heading, 2 uncontrolled,
    3 front tangent to the circle, 4 RC controlled (held here).
    """

    centre_ned_m: np.ndarray  # (3,), down = the orbit altitude
    radius_m: float
    speed_m_s: float
    yaw_behaviour: int
    initial_yaw_rad: float

    def target(self, state: RigidState, params: Params) -> Target:
        d = state.position_ned_m[:2] - self.centre_ned_m[:2]
        dist = float(np.linalg.norm(d))
        u = d / dist if dist > 1e-3 else np.array([1.0, 0.0])
        sign = 1.0 if self.speed_m_s >= 0 else -1.0
        tangent = sign * np.array([-u[1], u[0]])  # clockwise in NED: north -> east
        speed = abs(self.speed_m_s)
        radial_v = -params["MPC_XY_P"] * (dist - self.radius_m)
        vel = tangent * speed + u * radial_v
        acc = -u * speed * speed / self.radius_m  # centripetal feed-forward
        yaw = {0: math.atan2(-u[1], -u[0]), 1: self.initial_yaw_rad, 3: math.atan2(tangent[1], tangent[0])}.get(
            self.yaw_behaviour, math.nan
        )
        return Target(
            position_ned_m=np.array([np.nan, np.nan, self.centre_ned_m[2]]),
            velocity_ned_m_s=np.array([vel[0], vel[1], np.nan]),
            accel_ned_m_s2=np.array([acc[0], acc[1], np.nan]),
            yaw_rad=yaw,
        )


def orbit_speed_limit_m_s(radius_m: float, params: Params) -> float:
    """PX4 limits the orbit speed so that the centripetal acceleration stays within the horizontal limit."""
    return min(math.sqrt(radius_m * params["MPC_ACC_HOR_MAX"]), params["MPC_XY_VEL_MAX"])


# ---------------------------------------------------------------------- virtual RC (MANUAL_CONTROL)


@dataclass(frozen=True)
class Sticks:
    """MANUAL_CONTROL normalised: pitch (x, forward +), roll (y, right +), yaw (r) in [-1, 1];
    throttle (z) in [0, 1], 0.5 = centre (PX4 reads MANUAL_CONTROL z 0..1000 as throttle)."""

    pitch: float = 0.0
    roll: float = 0.0
    throttle: float = 0.5
    yaw: float = 0.0


def _dz(value: float) -> float:
    """PX4's stick expo is skipped; a deadzone keeps centred sticks centred."""
    if abs(value) < STICK_DEADZONE:
        return 0.0
    return math.copysign((abs(value) - STICK_DEADZONE) / (1.0 - STICK_DEADZONE), value)


@dataclass
class ManualHold:
    """Position/altitude captured when the sticks return to centre (PX4 brakes, then holds)."""

    xy_ned_m: np.ndarray | None = None
    down_m: float | None = None


def manual_target(
    sticks: Sticks, state: RigidState, params: Params, hold: ManualHold, position_hold: bool, tilt_control: bool
) -> Target:
    """POSCTL (position_hold), ALTCTL, or MANUAL/STABILIZED (tilt_control) from the sticks."""
    fwd, right = _dz(sticks.pitch), _dz(sticks.roll)
    climb = _dz((sticks.throttle - 0.5) * 2.0)
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    pos = np.full(3, np.nan)
    vel = np.full(3, np.nan)
    acc = np.full(3, np.nan)
    if tilt_control:  # stick = tilt angle; horizontal acceleration g * tan(tilt)
        a_fwd = 9.80665 * math.tan(fwd * MAN_TILT_MAX_RAD)
        a_right = 9.80665 * math.tan(right * MAN_TILT_MAX_RAD)
        acc[:2] = (c * a_fwd - s * a_right, s * a_fwd + c * a_right)
        vel[:2] = state.velocity_ned_m_s[:2]  # no velocity feedback: the stick sets the tilt
        hold.xy_ned_m = None
    elif fwd == 0.0 and right == 0.0 and position_hold:
        # PX4 brakes first and holds where the vehicle stops (a hold captured at speed would pull it back)
        if hold.xy_ned_m is None and float(np.linalg.norm(state.velocity_ned_m_s[:2])) < BRAKED_M_S:
            hold.xy_ned_m = state.position_ned_m[:2].copy()
        if hold.xy_ned_m is None:
            vel[:2] = 0.0
        else:
            pos[:2] = hold.xy_ned_m
    else:
        v_max = params["MPC_VEL_MANUAL"]
        vel[:2] = (v_max * (c * fwd - s * right), v_max * (s * fwd + c * right))
        hold.xy_ned_m = None
    if climb == 0.0:
        if hold.down_m is None and abs(float(state.velocity_ned_m_s[2])) < BRAKED_M_S:
            hold.down_m = float(state.position_ned_m[2])
        if hold.down_m is None:
            vel[2] = 0.0
        else:
            pos[2] = hold.down_m
    else:
        vel[2] = -climb * (params["MPC_Z_VEL_MAX_UP"] if climb > 0 else params["MPC_Z_VEL_MAX_DN"])
        hold.down_m = None
    yaw_rate = _dz(sticks.yaw) * MAN_YAW_MAX_RAD_S
    return Target(position_ned_m=pos, velocity_ned_m_s=vel, accel_ned_m_s2=acc, yaw_rate_rad_s=yaw_rate)


# ---------------------------------------------------------------------- missions (AUTO.MISSION)

ToLocal = Callable[[float, float, float], np.ndarray]  # (lat_deg, lon_deg, alt_amsl_m) -> NED


@dataclass
class Step:
    """What the mission wants this step: a target, or a hand-over to another mode."""

    target: Target | None = None
    action: str = ""  # "", "land", "return", "done"


@dataclass
class MissionRunner:
    """Executes the stored mission from `seq`, one item at a time, like PX4's Mission navigator mode.

    Rules (PX4 mission.cpp / mission_block.cpp, multicopter):
    - Started on the ground with a position item first: climb vertically to that item's altitude
      (at least MIS_TAKEOFF_ALT) before flying to it (PX4 inserts this takeoff itself).
    - NAV_WAYPOINT / NAV_LOITER_TIME: reached inside the acceptance radius (param2 > 0, else
      NAV_ACC_RAD) and NAV_MC_ALT_RAD vertically; then wait the hold / loiter time (param1 s).
      Yaw param4 in degrees, NaN = face the waypoint. Lat/lon 0/0 on a loiter = where the vehicle is.
    - NAV_TAKEOFF: climb to its altitude, raised to MIS_TAKEOFF_ALT above home if lower.
    - NAV_LAND: fly to its lat/lon (if given) at the current altitude, then land.
    - NAV_RETURN_TO_LAUNCH: hand over to Return. DO_CHANGE_SPEED: param2 m/s (-1 no change,
      -2 default) is the cruise speed from then on. Camera/gimbal items are stepped over.
    - After the last item: Hold (the commander's job, action "done").
    """

    items: list[m.Item]
    seq: int
    home_ned_m: np.ndarray
    home_amsl_m: float
    to_local: ToLocal
    cruise_m_s: float
    reached: list[int] = field(default_factory=list)  # seqs reached since the last poll
    _goal: np.ndarray | None = None
    _arrived_at_s: float | None = None
    _climb_first: bool = False
    _started: bool = False
    _land_started: bool = False

    def _goal_of(self, item: m.Item, state: RigidState) -> np.ndarray:
        if item.z != item.z:  # NaN altitude: keep the current one
            down = float(state.position_ned_m[2])
            alt_amsl = self.home_amsl_m - (down - float(self.home_ned_m[2]))
        else:
            alt_amsl = item.z + self.home_amsl_m if item.relative_alt else item.z
        here = (item.x == 0 and item.y == 0) or item.x == m.INT32_MAX
        if here:
            goal = state.position_ned_m.copy()
            goal[2] = self.to_local(0.0, 0.0, alt_amsl)[2] if item.z == item.z else goal[2]
            return goal
        return self.to_local(item.lat_deg, item.lon_deg, alt_amsl)

    def _advance(self, now_s: float) -> None:
        self.reached.append(self.seq)
        self.seq += 1
        self._goal = None
        self._arrived_at_s = None
        self._land_started = False

    def step(self, now_s: float, state: RigidState, on_ground: bool, params: Params) -> Step:
        for _ in range(len(self.items) + 1):  # DO_ items take no time: run through them in one step
            if self.seq >= len(self.items):
                return Step(action="done")
            item = self.items[self.seq]
            if item.command == m.DO_CHANGE_SPEED:
                if item.param2 > 0:
                    self.cruise_m_s = min(float(item.param2), params["MPC_XY_VEL_MAX"])
                elif item.param2 == -2:
                    self.cruise_m_s = params["MPC_XY_CRUISE"]
                self._advance(now_s)
                continue
            if item.command in m.SKIPPED:
                self._advance(now_s)
                continue
            break
        if not self._started:
            self._started = True
            self._climb_first = on_ground and item.command not in (m.NAV_TAKEOFF, m.NAV_LAND)
        if item.command == m.NAV_RETURN_TO_LAUNCH:
            self._advance(now_s)
            return Step(action="return")
        if self._goal is None:
            self._goal = self._goal_of(item, state)
        goal = self._goal
        min_down = float(self.home_ned_m[2]) - params["MIS_TAKEOFF_ALT"]
        if item.command == m.NAV_TAKEOFF or self._climb_first:
            climb_to = min(float(goal[2]), min_down)
            target = Target(
                position_ned_m=np.array([state.position_ned_m[0], state.position_ned_m[1], climb_to]),
                yaw_rad=state.yaw_rad,
                max_up_speed_m_s=params["MPC_TKO_SPEED"],
            )
            if abs(float(state.position_ned_m[2]) - climb_to) < NAV_MC_ALT_RAD_M:
                if item.command == m.NAV_TAKEOFF:
                    self._advance(now_s)
                self._climb_first = False
            return Step(target)
        if item.command == m.NAV_LAND:
            horizontal = np.isfinite(goal[:2]).all() and not (item.x == 0 and item.y == 0)
            if horizontal and not self._land_started:
                goal_xy = np.array([goal[0], goal[1], state.position_ned_m[2]])
                if float(np.linalg.norm(goal_xy[:2] - state.position_ned_m[:2])) > params["NAV_ACC_RAD"]:
                    return Step(goto_target(state, goal_xy, math.nan, self.cruise_m_s))
            self._land_started = True
            if on_ground:
                self._advance(now_s)
                return Step(action="done")
            return Step(action="land")
        yaw = math.radians(item.param4) if math.isfinite(item.param4) else math.nan
        target = goto_target(state, goal, yaw, self.cruise_m_s)
        radius = item.param2 if item.command == m.NAV_WAYPOINT and item.param2 > 0 else params["NAV_ACC_RAD"]
        horizontal_m = float(np.linalg.norm(goal[:2] - state.position_ned_m[:2]))
        vertical_m = abs(float(goal[2] - state.position_ned_m[2]))
        if self._arrived_at_s is None and horizontal_m < radius and vertical_m < NAV_MC_ALT_RAD_M:
            self._arrived_at_s = now_s
        if item.command == m.NAV_LOITER_UNLIM or self._arrived_at_s is None:
            return Step(target)
        wait_s = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
        if now_s - self._arrived_at_s >= wait_s:
            self._advance(now_s)
        return Step(target)
