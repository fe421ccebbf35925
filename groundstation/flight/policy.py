"""Choosing one of the k proposals: follow the operator's route at junctions, or explore.

Pure code. Each proposal is judged by where it ends, seen from the drone: its bearing in NED and
its class relative to the direction the operator wants (left / straight / right / back).

- Route mode ("rough direction known, goal unknown"): the policy keeps a desired heading in NED.
  When the valid proposals that do not retrace the past track split into two or more classes (a
  junction), or offer a single turn that is the route's next choice (an L junction), it takes that
  choice, turns the desired heading by it (a quarter turn for left/right), and does not look for a
  new junction until the drone is `junction_cooldown_m` away from where it decided (proposals see a
  junction about 3 m before and after it). A single turn the route does not name is a bend: the
  heading turns with it. Between junctions the policy follows the proposal nearest the desired
  heading, preferring one that ends near the last chosen end, so the drone does not hop between
  ways from map to map.
- Explore mode (default without a route): prefer proposals that end in unknown space, far from the
  past track, without turning back, with hysteresis towards the previous heading.
Proposals are cut before they come within the drone radius of an obstacle; what is left must be at
least `min_length_m` long to be chosen; if none is, -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.frames import turn_class, wrap_angle_rad
from common.messages import GridChannel, LocalMap, RouteChoice
from common.plan_check import check_plan, clearance_map_m, safe_length_m, truncate_polyline

TURN_RAD = {"left": -math.pi / 2, "straight": 0.0, "right": math.pi / 2}


@dataclass
class Decision:
    choice: str
    north_m: float
    east_m: float
    desired_yaw_rad: float


@dataclass
class PolicyState:
    route: list[RouteChoice] = field(default_factory=list)  # remaining junction choices
    desired_yaw_rad: float | None = None
    goal_heading_rad: float | None = None  # operator's rough goal direction, overrides exploration
    decisions: list[Decision] = field(default_factory=list)
    decided_at_ne: tuple[float, float] | None = None  # no new junction until the drone is far from here
    last_goal_ne: tuple[float, float] | None = None  # end of the last chosen proposal (hysteresis)


@dataclass(frozen=True)
class PolicyParams:
    drone_radius_m: float = 0.2
    min_length_m: float = 0.6  # shorter proposals are not a way to go
    cut_margin_m: float = 0.15  # a proposal is cut this far before it would come too close to an obstacle
    junction_cooldown_m: float = 4.5  # straight-line distance from the decision point (immune to hovering)
    way_min_length_m: float = 1.2  # a way out of a junction is an opening at least this long
    look_rad: float = math.radians(45)  # junctions and bends are judged only when the camera faces the desired heading
    hysteresis_per_m: float = 0.3  # cost per metre between a proposal's end and the last chosen end
    max_track_overlap: float = 0.3  # proposals with more of their waypoints on the past track retrace it
    geofence_radius_m: float = 1e6


def _endpoint_bearings(
    waypoints_ne: NDArray[np.float32], origin_ne: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    ends = waypoints_ne[:, -1, :].astype(np.float64) - origin_ne
    return np.arctan2(ends[:, 1], ends[:, 0]), np.linalg.norm(ends, axis=1)


def usable_proposals(
    waypoints_ne: NDArray[np.float32], local_map: LocalMap, params: PolicyParams
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Cut each proposal (k, T, 2) in NED where it first comes within the drone radius of an obstacle
    (less a margin), resampled to T points; valid = what is left is long enough and in the geofence.

    Cutting rather than dropping keeps the way a proposal shows when only its far end is blocked
    (a dead end ahead, a corner cut short)."""
    clearance = clearance_map_m(local_map)
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    cut = waypoints_ne.astype(np.float64)
    valid = np.zeros(len(cut), dtype=bool)
    for i in range(len(cut)):
        safe_m = safe_length_m(cut[i], local_map, params.drone_radius_m, clearance)
        if safe_m < math.inf:
            cut[i] = truncate_polyline(cut[i], max(0.0, safe_m - params.cut_margin_m))
        length = float(np.sum(np.linalg.norm(np.diff(cut[i], axis=0), axis=1)))
        valid[i] = (
            length >= params.min_length_m
            and check_plan(cut[i], local_map, params.drone_radius_m, origin, params.geofence_radius_m, clearance).ok
        )
    return cut.astype(np.float32), valid


def _track_overlap(waypoints_rc: NDArray[np.float32], local_map: LocalMap) -> NDArray[np.float64]:
    """Share of each proposal's waypoints (beyond the first quarter) that lie on the past track."""
    rows, cols = local_map.grid.shape[1:]
    track = local_map.grid[GridChannel.TRACK]
    t0 = waypoints_rc.shape[1] // 4  # the start is always on the track: the drone is there
    idx = np.clip(waypoints_rc[:, t0:].astype(int), 0, [rows - 1, cols - 1])
    return track[idx[..., 0], idx[..., 1]].mean(axis=1).astype(np.float64)


def _explore_gain(waypoints_rc: NDArray[np.float32], local_map: LocalMap) -> NDArray[np.float64]:
    """Unknown cells around each endpoint minus past-track cells along the path, in [−1, 1]."""
    rows, cols = local_map.grid.shape[1:]
    unknown, track = local_map.grid[GridChannel.UNKNOWN], local_map.grid[GridChannel.TRACK]
    gains = []
    for wp in waypoints_rc:
        r, c = np.clip(wp[-1].astype(int), 0, [rows - 1, cols - 1])
        patch = unknown[max(0, r - 8) : r + 9, max(0, c - 8) : c + 9]
        idx = np.clip(wp.astype(int), 0, [rows - 1, cols - 1])
        gains.append(float(patch.mean()) - float(track[idx[:, 0], idx[:, 1]].mean()))
    return np.array(gains)


def choose(
    state: PolicyState,
    local_map: LocalMap,
    waypoints_rc: NDArray[np.float32],
    waypoints_ne: NDArray[np.float32],
    scores: NDArray[np.float32],
    params: PolicyParams = PolicyParams(),
    valid: NDArray[np.bool_] | None = None,
) -> int:
    """Pick a proposal index (or -1) and update `state` (route progress, desired heading).

    `valid` comes with waypoints already cut by `usable_proposals`; without it they are cut here."""
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    if valid is None:
        waypoints_ne, valid = usable_proposals(waypoints_ne, local_map, params)
    if not valid.any():
        return -1
    bearings, lengths = _endpoint_bearings(waypoints_ne, origin)
    if state.desired_yaw_rad is None:
        state.desired_yaw_rad = local_map.window_yaw_rad
    if state.goal_heading_rad is not None and not state.route:
        state.desired_yaw_rad = state.goal_heading_rad
    cooling = state.decided_at_ne is not None and math.dist(state.decided_at_ne, origin) < params.junction_cooldown_m
    # a drone turned away from its heading (swinging round a corner) sees ways that are not the junction's
    cooling = cooling or abs(float(wrap_angle_rad(local_map.window_yaw_rad - state.desired_yaw_rad))) > params.look_rad

    relative = np.array([wrap_angle_rad(b - state.desired_yaw_rad) for b in bearings])
    classes = [turn_class(r) for r in relative]
    fresh = (
        valid
        & (lengths >= params.way_min_length_m)
        & (_track_overlap(waypoints_rc, local_map) <= params.max_track_overlap)
    )
    ways = {classes[i] for i in np.flatnonzero(fresh)} - {"back"}

    # a junction: several ways; or a bend the route names (an L junction offers one way, and it is the choice)
    turn = next(iter(ways)) if len(ways) == 1 and ways <= {"left", "right"} else ""
    if state.route and not cooling and (len(ways) >= 2 or turn == state.route[0]):
        choice = state.route[0]
        candidates = [int(i) for i in np.flatnonzero(fresh) if classes[i] == choice]
        if candidates:  # else the asked way is not (yet) visible: keep the choice for later
            state.route.pop(0)
            target = state.desired_yaw_rad + TURN_RAD[choice]
            # the way most aligned with the asked turn, the longer the better
            turned = min(candidates, key=lambda i: abs(float(wrap_angle_rad(bearings[i] - target))) - 0.05 * lengths[i])
            # turn by the choice itself: a proposal's end cuts the corner and would under-turn the heading
            state.desired_yaw_rad = float(wrap_angle_rad(target))
            state.decisions.append(Decision(choice, float(origin[0]), float(origin[1]), state.desired_yaw_rad))
            state.decided_at_ne = (float(origin[0]), float(origin[1]))
            state.last_goal_ne = (float(waypoints_ne[turned, -1, 0]), float(waypoints_ne[turned, -1, 1]))
            return turned
    if turn and not cooling:
        # the corridor bends (and the route does not name it): turn the heading with it, once
        state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + TURN_RAD[turn]))
        state.decided_at_ne = (float(origin[0]), float(origin[1]))
        relative = np.array([wrap_angle_rad(b - state.desired_yaw_rad) for b in bearings])
        classes = [turn_class(r) for r in relative]

    cost = np.abs(relative) - 0.1 * lengths - 0.2 * scores.astype(np.float64)
    cost[np.array(classes) == "back"] += 2.0  # turning back is the last resort in every mode
    if not state.route and state.goal_heading_rad is None:
        cost -= 1.0 * _explore_gain(waypoints_rc, local_map)
    if state.last_goal_ne is not None:
        cost += params.hysteresis_per_m * np.linalg.norm(
            waypoints_ne[:, -1, :].astype(np.float64) - state.last_goal_ne, axis=1
        )
    cost[~valid] = np.inf
    best = int(np.argmin(cost))
    state.last_goal_ne = (float(waypoints_ne[best, -1, 0]), float(waypoints_ne[best, -1, 1]))
    if not state.route and state.goal_heading_rad is None:
        # exploring: the heading drifts with the chosen way (hysteresis, not a fixed goal)
        state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + 0.5 * relative[best]))
    return best
