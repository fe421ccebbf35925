"""Pure trajectory code for the pilot: time-parameterise a checked plan and sample setpoints.

A plan is a polyline of NED (north, east) waypoints at the fixed flight height, already checked
by `common.plan_check`. It becomes a trapezoidal-speed trajectory that starts at the current
setpoint (stitching, so the vehicle never jumps) and yields position + velocity setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
CHORD_M = 0.4  # curvature is judged over chords this long (a network's small wiggles are not turns)
BRAKE_FACTOR = 2.0  # hardest braking of the setpoint: this x max_accel (PX4's MPC_ACC_HOR_MAX default is 5 m/s^2)


def point_at(pts: Array, cum: Array, s_m: float) -> tuple[Array, Array]:
    """Point and unit tangent (zeros on a zero-length segment) at arc length s_m of a polyline, clamped to its ends."""
    s = min(max(0.0, s_m), float(cum[-1]))
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2))
    seg = pts[i + 1] - pts[i]
    n = float(np.linalg.norm(seg))
    frac = (s - cum[i]) / n if n > 1e-9 else 0.0
    return pts[i] + frac * seg, (seg / n if n > 1e-9 else np.zeros(2))


@dataclass
class Trajectory:
    """Trapezoidal speed profile along a polyline; `sample(t)` -> (position (2,), velocity (2,))."""

    points_ne: Array  # (N, 2)
    cum_m: Array  # (N,) arc length at each point
    speed_m_s: float
    accel_m_s2: float
    v0_m_s: float

    @property
    def length_m(self) -> float:
        return float(self.cum_m[-1])

    def _phases(self) -> tuple[float, float, float, float, float, float]:
        """(v0, vpeak, t_accel, s_accel, t_cruise, s_cruise): accelerate from v0, cruise, brake to 0."""
        a, v0, length = self.accel_m_s2, min(self.v0_m_s, self.speed_m_s), self.length_m
        # the peak speed is limited by the length available to accelerate and then brake
        vpeak = max(v0, min(self.speed_m_s, math.sqrt(max(0.0, a * length + 0.5 * v0 * v0))))
        t1 = (vpeak - v0) / a
        s1 = v0 * t1 + 0.5 * a * t1 * t1
        s2 = max(0.0, length - s1 - 0.5 * vpeak * vpeak / a)
        return v0, vpeak, t1, s1, s2 / vpeak if vpeak > 1e-9 else 0.0, s2

    @property
    def duration_s(self) -> float:
        _, vpeak, t1, _, t2, _ = self._phases()
        return t1 + t2 + vpeak / self.accel_m_s2

    def _profile(self, t_s: float) -> tuple[float, float]:
        """Arc length (m) and speed (m/s) at time t_s."""
        a = self.accel_m_s2
        v0, vpeak, t1, s1, t2, s2 = self._phases()
        if t_s <= t1:
            return v0 * t_s + 0.5 * a * t_s * t_s, v0 + a * t_s
        if t_s <= t1 + t2:
            return s1 + vpeak * (t_s - t1), vpeak
        tb = min(t_s - t1 - t2, vpeak / a)
        return min(self.length_m, s1 + s2 + vpeak * tb - 0.5 * a * tb * tb), max(0.0, vpeak - a * tb)

    def sample(self, t_s: float) -> tuple[Array, Array]:
        s, v = self._profile(max(0.0, t_s))
        if self.length_m < 1e-9:
            return self.points_ne[-1].copy(), np.zeros(2)
        point, direction = point_at(self.points_ne, self.cum_m, s)
        return point, v * direction


BLEND_MIN_SPEED_M_S = 0.2  # below this the vehicle can turn where it is: the plan is joined with a straight line
BLEND_M = 0.3  # the stitch's curve joins the new plan this far along it (longer ones, re-begun at every plan, kept
# the vehicle on its old heading and swung it wide of turns)
BLEND_POINTS = 8


def _blend(start: Array, start_dir: Array, pts: Array) -> Array:
    """The plan from `start`, leaving it along `start_dir`: a cubic Hermite curve from the setpoint (tangent: the
    velocity it has) to the plan's point BLEND_M further on (tangent: the plan's), then the rest of the plan. The
    setpoint's velocity then changes smoothly instead of jumping to the new plan's first segment, which the vehicle
    cannot follow (it slides on, off both plans)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    nearest = int(np.argmin(np.linalg.norm(pts - start, axis=1)))
    join_m = min(float(cum[nearest]) + BLEND_M, float(cum[-1]))
    end, end_dir = point_at(pts, cum, join_m)
    span = float(np.linalg.norm(end - start))
    if span < 0.05:  # the plan ends at the setpoint
        return np.concatenate([start[None], pts[cum > join_m + 1e-6]])
    u = start_dir / float(np.linalg.norm(start_dir))
    h = np.linspace(0.0, 1.0, BLEND_POINTS + 1)[:, None]
    h00, h10, h01, h11 = 2 * h**3 - 3 * h**2 + 1, h**3 - 2 * h**2 + h, -2 * h**3 + 3 * h**2, h**3 - h**2
    curve = h00 * start + h10 * span * u + h01 * end + h11 * span * end_dir
    return np.concatenate([curve, pts[cum > join_m + 1e-6]])


def time_parameterise(
    waypoints_ne: Array,
    start_ne: Array,
    start_speed_m_s: float,
    max_speed_m_s: float,
    max_accel_m_s2: float,
    start_velocity_ne: Array | None = None,
) -> Trajectory:
    """Stitch the plan to the current setpoint and give it a trapezoidal speed profile.

    The plan's waypoints that lie behind the current setpoint (closer to the plan start than the point
    of the plan nearest to it) are dropped, so a new plan never makes the vehicle go back. With the setpoint's
    velocity given (and above BLEND_MIN_SPEED_M_S), the plan is joined along it (`_blend`): the path has no corner
    where it starts.
    """
    pts = np.asarray(waypoints_ne, dtype=np.float64)
    start = np.asarray(start_ne, dtype=np.float64)
    velocity = None if start_velocity_ne is None else np.asarray(start_velocity_ne, dtype=np.float64)
    if velocity is not None and float(np.linalg.norm(velocity)) >= BLEND_MIN_SPEED_M_S and len(pts) >= 2:
        pts = _blend(start, velocity, pts)
    else:
        nearest = int(np.argmin(np.linalg.norm(pts - start, axis=1)))
        ahead = pts[nearest + 1 :] if nearest + 1 < len(pts) else pts[-1:]
        pts = np.concatenate([start[None], ahead])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    pts = pts[keep]
    if len(pts) < 2:
        pts = np.stack([start, start])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return Trajectory(pts, cum, max_speed_m_s, max_accel_m_s2, start_speed_m_s)


def path_yaw_rad(position_ne: Array, ahead_ne: Array, fallback_yaw_rad: float, min_distance_m: float = 0.15) -> float:
    """Yaw that faces a point further along the path (the camera looks where the drone is going, and
    does not swing with every small velocity change)."""
    d = np.asarray(ahead_ne, dtype=np.float64) - np.asarray(position_ne, dtype=np.float64)
    if float(np.linalg.norm(d)) < min_distance_m:
        return fallback_yaw_rad
    return math.atan2(float(d[1]), float(d[0]))


def stopping_speed_m_s(free_m: float, reaction_s: float, accel_m_s2: float) -> float:
    """The highest speed from which the vehicle stops within `free_m` if it first flies on for
    `reaction_s` (the age of the information the free space was checked on) and then brakes at
    `accel_m_s2`: the v with v * reaction + v^2 / (2 a) = free."""
    if free_m <= 0.0:
        return 0.0
    t = max(0.0, reaction_s)
    a = accel_m_s2
    return a * (math.sqrt(t * t + 2.0 * free_m / a) - t)


def vertex_turns_rad(points_ne: Array, cum_m: Array, chord_m: float = 0.4) -> Array:
    """The heading change (rad, >= 0) at each polyline vertex between the chords `chord_m` back and `chord_m`
    ahead (the chords smooth a network's small wiggles); 0 where either chord is shorter than half that."""
    if len(points_ne) < 3 or cum_m[-1] < 1e-9:
        return np.zeros(len(points_ne))

    def at(s: Array) -> Array:
        s = np.clip(s, 0.0, cum_m[-1])
        return np.column_stack([np.interp(s, cum_m, points_ne[:, 0]), np.interp(s, cum_m, points_ne[:, 1])])

    back, ahead = points_ne - at(cum_m - chord_m), at(cum_m + chord_m) - points_ne
    ok = (np.linalg.norm(back, axis=1) > 0.5 * chord_m) & (np.linalg.norm(ahead, axis=1) > 0.5 * chord_m)
    turn = np.abs(
        (np.arctan2(ahead[:, 1], ahead[:, 0]) - np.arctan2(back[:, 1], back[:, 0]) + math.pi) % (2 * math.pi) - math.pi
    )
    return np.where(ok, turn, 0.0)


def turn_speed_caps_m_s(
    points_ne: Array, cum_m: Array, lateral_accel_m_s2: float, max_speed_m_s: float, chord_m: float = 0.4
) -> Array:
    """Speed cap at each polyline vertex from its turn: the heading change over the chords around it gives the
    radius (chord / angle), and the cap sqrt(a_lat * radius)."""
    turn = vertex_turns_rad(points_ne, cum_m, chord_m)
    with np.errstate(divide="ignore"):
        radius = np.where(turn > 1e-3, chord_m / np.maximum(turn, 1e-9), np.inf)
    return np.minimum(np.full(len(points_ne), max_speed_m_s), np.sqrt(lateral_accel_m_s2 * radius))


CLEAR_SPEED_M_S = 0.6  # speed cap where the path passes an obstacle at CLEAR_FROM_M ...
CLEAR_FROM_M = 0.25  # (the drone radius the plans are checked with) ...
CLEAR_SPEED_PER_M = 2.4  # ... changing by this per metre of clearance (full speed half a metre further) ...
CLEAR_MIN_SPEED_M_S = 0.2  # ... and never below this (a vehicle off its path, nearer than CLEAR_FROM_M, creeps)
TURN_LAG_S = 0.3  # where the path turns, the vehicle slides off it by about speed x this x the turn (rad)


def clearance_speed_caps_m_s(clearance_m: Array, max_speed_m_s: float, turn_rad: Array | None = None) -> Array:
    """Speed cap at each point from its clearance: past a wall or through a gap the vehicle's tracking error
    (which grows with speed, most in turns) is the margin left, so it is flown slower the closer it passes.
    With `turn_rad` (vertex_turns_rad), also where it turns near a wall: the vehicle follows a change of heading
    late, sliding off the path by about speed x TURN_LAG_S x the turn, which must fit in the clearance left."""
    c = np.asarray(clearance_m, dtype=np.float64)
    cap = np.maximum(CLEAR_MIN_SPEED_M_S, CLEAR_SPEED_M_S + CLEAR_SPEED_PER_M * (c - CLEAR_FROM_M))
    if turn_rad is not None:
        with np.errstate(divide="ignore"):
            slide = np.where(turn_rad > 1e-3, (c - CLEAR_FROM_M) / (TURN_LAG_S * np.maximum(turn_rad, 1e-9)), np.inf)
        cap = np.minimum(cap, np.maximum(CLEAR_MIN_SPEED_M_S, slide))
    return np.minimum(max_speed_m_s, cap)


@dataclass
class Follower:
    """Follows a trajectory's path by arc length with a governed speed (instead of its fixed profile):
    each step the speed may rise by `accel * dt` and must stay below (a) the turn caps and the clearance caps
    ahead (slower past a wall, and slower still where the path turns near one), braking at `accel` to reach
    them, (b) the speed from which it stops before the end of the checked path (and
    before it leaves the space the map has seen free) after
    flying on for `reaction_s` (the age of the newest plan's map), and (c) `extra_cap_m_s` (the pilot's
    yaw rule). So an old plan or a slow ground station slows the vehicle instead of stretching its
    stopping distance past the space that was checked."""

    trajectory: Trajectory
    speed_m_s: float
    lateral_accel_m_s2: float
    free_m: float = math.inf  # of the path, the length on space the map has seen free: the stop must fit in it
    s_m: float = 0.0
    caps_m_s: Array | None = None
    clearance_m: Array | None = None  # clearance of each trajectory point from the map's obstacles (None: not capped)
    clear_caps_m_s: Array = field(default_factory=lambda: np.zeros(0))
    accel_ne: Array = field(default_factory=lambda: np.zeros(2))  # the last step's acceleration (feed-forward)
    turn_caps_m_s: Array = field(default_factory=lambda: np.zeros(0))
    turns_rad: Array = field(default_factory=lambda: np.zeros(0))  # each point's turn (vertex_turns_rad)
    tracking_m: float = 0.0  # the vehicle's distance from its setpoint (set_tracking_error)

    def __post_init__(self) -> None:
        t = self.trajectory
        self.speed_m_s = min(self.speed_m_s, t.speed_m_s)
        self.turn_caps_m_s = turn_speed_caps_m_s(t.points_ne, t.cum_m, self.lateral_accel_m_s2, t.speed_m_s)
        self.turns_rad = vertex_turns_rad(t.points_ne, t.cum_m, CHORD_M)
        self.set_tracking_error(0.0)

    def set_tracking_error(self, error_m: float) -> None:
        """The vehicle is where it is, not where its setpoint is: the clearance caps count each point's clearance
        less the vehicle's distance from its setpoint (wind, a turn it swung wide in), so a vehicle off its path
        slows down until it is back on it."""
        t = self.trajectory
        self.tracking_m = max(0.0, error_m)
        self.clear_caps_m_s = np.full(len(t.points_ne), t.speed_m_s)
        if self.clearance_m is not None:
            self.clear_caps_m_s = clearance_speed_caps_m_s(
                self.clearance_m - self.tracking_m, t.speed_m_s, self.turns_rad
            )
        self.caps_m_s = np.minimum(self.turn_caps_m_s, self.clear_caps_m_s)

    def allowed_speed_m_s(self, reaction_s: float) -> float:
        t = self.trajectory
        assert self.caps_m_s is not None
        a = t.accel_m_s2
        ahead = t.cum_m >= self.s_m
        dist = t.cum_m[ahead] - self.s_m
        turn_cap = float(np.min(np.sqrt(self.caps_m_s[ahead] ** 2 + 2.0 * a * dist))) if ahead.any() else 0.0
        stop_cap = stopping_speed_m_s(min(t.length_m, self.free_m) - self.s_m, reaction_s, a)
        # a clearance cap holds along the whole segment it bounds, not only at its vertices
        i = int(np.clip(np.searchsorted(t.cum_m, self.s_m, side="right") - 1, 0, len(t.cum_m) - 2))
        clear_cap = float(min(self.clear_caps_m_s[i], self.clear_caps_m_s[i + 1])) if len(t.cum_m) > 1 else math.inf
        return min(t.speed_m_s, turn_cap, stop_cap, clear_cap)

    def step(self, dt_s: float, reaction_s: float, extra_cap_m_s: float = math.inf) -> tuple[Array, Array]:
        """Advance by dt_s; (position, velocity) setpoint. `accel_ne` is then the acceleration of that step:
        along the path, the speed's change; across it, speed^2 x the path's curvature (chords of CHORD_M)."""
        t = self.trajectory
        dt = max(0.0, dt_s)
        cap = min(self.allowed_speed_m_s(reaction_s), extra_cap_m_s)
        before = self.speed_m_s
        wanted = min(self.speed_m_s + t.accel_m_s2 * dt, cap)
        # a lower cap (a new, shorter plan) is reached braking at BRAKE_FACTOR x accel, what the vehicle can fly
        # (it cannot stop dead: a setpoint that does leaves it sliding on, off the plan), but never so late that
        # the setpoint would not stop by the end of the checked path at that rate
        hard = BRAKE_FACTOR * t.accel_m_s2
        last_stop = math.sqrt(2.0 * hard * max(0.0, min(t.length_m, self.free_m) - self.s_m))
        self.speed_m_s = max(0.0, min(max(wanted, self.speed_m_s - hard * dt), last_stop))
        end_m = max(self.s_m, min(t.length_m, self.free_m))  # never past the checked, seen-free path
        self.s_m = min(end_m, self.s_m + self.speed_m_s * dt)
        direction = self.direction_at(self.s_m)
        along = (self.speed_m_s - before) / dt if dt > 0 else 0.0
        self.accel_ne = along * direction + self.speed_m_s**2 * self.curvature_at(self.s_m) * direction[::-1] * [-1, 1]
        return self.position_at(self.s_m), self.speed_m_s * direction

    def curvature_at(self, s_m: float) -> float:
        """Signed curvature (1/m, positive turning clockwise seen from above: towards east from north) from the
        heading change between the chords CHORD_M behind and ahead of s_m."""
        back, here, ahead = self.position_at(s_m - CHORD_M), self.position_at(s_m), self.position_at(s_m + CHORD_M)
        a, b = here - back, ahead - here
        if float(np.linalg.norm(a)) < 0.5 * CHORD_M or float(np.linalg.norm(b)) < 0.5 * CHORD_M:
            return 0.0
        turn = (math.atan2(b[1], b[0]) - math.atan2(a[1], a[0]) + math.pi) % (2 * math.pi) - math.pi
        return turn / CHORD_M

    def position_at(self, s_m: float) -> Array:
        t = self.trajectory
        if t.length_m < 1e-9:
            return t.points_ne[-1].copy()
        return point_at(t.points_ne, t.cum_m, s_m)[0]

    def direction_at(self, s_m: float) -> Array:
        t = self.trajectory
        if t.length_m < 1e-9:
            return np.zeros(2)
        return point_at(t.points_ne, t.cum_m, s_m)[1]
