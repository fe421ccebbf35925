"""Choosing one of the k proposals: follow the operator's route at junctions, or explore.

Pure code. Each proposal is judged by where it ends, seen from the drone: its bearing in NED and
its class relative to the direction the operator wants (left / straight / right / back).

- Route mode ("rough direction known, goal unknown"): the policy keeps a desired heading in NED.
  When the valid proposals that do not retrace the past track split into two or more classes (a
  junction), it takes the next choice of the route, turns the desired heading by that choice (a
  quarter turn for left/right), and does not look for a new junction until the drone has flown
  `junction_cooldown_m` on (proposals see a junction about 3 m before and after it). Between junctions it follows
  the proposal nearest the desired heading and lets the heading follow bends of the corridor.
- Explore mode (default without a route): prefer proposals that end in unknown space, far from the
  past track, without turning back, with hysteresis towards the previous heading.
Invalid proposals (crossing inflated obstacles) are never chosen; if none is valid, -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.frames import turn_class, wrap_angle_rad
from common.messages import LocalMap
from common.plan_check import check_plan, clearance_map_m

TURN_RAD = {"left": -math.pi / 2, "straight": 0.0, "right": math.pi / 2}


@dataclass
class Decision:
    choice: str
    north_m: float
    east_m: float
    desired_yaw_rad: float


@dataclass
class PolicyState:
    route: list[str] = field(default_factory=list)  # remaining junction choices
    desired_yaw_rad: float | None = None
    goal_heading_rad: float | None = None  # operator's rough goal direction, overrides exploration
    decisions: list[Decision] = field(default_factory=list)
    odometer_m: float = 0.0  # distance the drone has moved, from map to map
    last_ne: tuple[float, float] | None = None
    cooldown_until_m: float = -1.0  # no junction detection until the odometer passes this


@dataclass(frozen=True)
class PolicyParams:
    drone_radius_m: float = 0.2
    min_length_m: float = 0.6  # shorter proposals are not a way to go
    junction_cooldown_m: float = 4.0
    max_track_overlap: float = 0.3  # proposals with more of their waypoints on the past track retrace it
    follow_bend_rad: float = math.radians(50)  # no proposal this close to the desired heading: follow the bend
    geofence_radius_m: float = 1e6


def _endpoint_bearings(waypoints_ne: NDArray[np.float32], origin_ne: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    ends = waypoints_ne[:, -1, :].astype(np.float64) - origin_ne
    return np.arctan2(ends[:, 1], ends[:, 0]), np.linalg.norm(ends, axis=1)


def valid_proposals(waypoints_ne: NDArray[np.float32], local_map: LocalMap, params: PolicyParams) -> NDArray[np.bool_]:
    """Which proposals are long enough and clear of inflated obstacles on this map."""
    clearance = clearance_map_m(local_map)
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    _, lengths = _endpoint_bearings(waypoints_ne, origin)
    ok = [
        lengths[i] >= params.min_length_m
        and check_plan(waypoints_ne[i].astype(np.float64), local_map, params.drone_radius_m, origin,
                       params.geofence_radius_m, clearance).ok
        for i in range(len(waypoints_ne))
    ]
    return np.array(ok, dtype=bool)


def _track_overlap(waypoints_rc: NDArray[np.float32], local_map: LocalMap) -> NDArray[np.float64]:
    """Share of each proposal's waypoints (beyond the first quarter) that lie on the past track."""
    rows, cols = local_map.grid.shape[1:]
    track = local_map.grid[3]
    t0 = waypoints_rc.shape[1] // 4  # the start is always on the track: the drone is there
    idx = np.clip(waypoints_rc[:, t0:].astype(int), 0, [rows - 1, cols - 1])
    return track[idx[..., 0], idx[..., 1]].mean(axis=1).astype(np.float64)


def _explore_gain(waypoints_rc: NDArray[np.float32], local_map: LocalMap) -> NDArray[np.float64]:
    """Unknown cells around each endpoint minus past-track cells along the path, in [−1, 1]."""
    rows, cols = local_map.grid.shape[1:]
    unknown, track = local_map.grid[2], local_map.grid[3]
    gains = []
    for wp in waypoints_rc:
        r, c = np.clip(wp[-1].astype(int), 0, [rows - 1, cols - 1])
        patch = unknown[max(0, r - 8): r + 9, max(0, c - 8): c + 9]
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
) -> int:
    """Pick a proposal index (or -1) and update `state` (route progress, desired heading)."""
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    valid = valid_proposals(waypoints_ne, local_map, params)
    if not valid.any():
        return -1
    bearings, lengths = _endpoint_bearings(waypoints_ne, origin)
    if state.desired_yaw_rad is None:
        state.desired_yaw_rad = local_map.window_yaw_rad
    if state.goal_heading_rad is not None and not state.route:
        state.desired_yaw_rad = state.goal_heading_rad
    if state.last_ne is not None:
        state.odometer_m += math.dist(state.last_ne, origin)
    state.last_ne = (float(origin[0]), float(origin[1]))
    cooling = state.odometer_m < state.cooldown_until_m

    relative = np.array([wrap_angle_rad(b - state.desired_yaw_rad) for b in bearings])
    classes = [turn_class(r) for r in relative]
    fresh = valid & (_track_overlap(waypoints_rc, local_map) <= params.max_track_overlap)
    ways = {classes[i] for i in np.flatnonzero(fresh)} - {"back"}

    if state.route and len(ways) >= 2 and not cooling:
        choice = state.route.pop(0)
        candidates = [int(i) for i in np.flatnonzero(fresh) if classes[i] == choice]
        if candidates:
            # the way most aligned with the asked turn, the longer the better
            target = state.desired_yaw_rad + TURN_RAD[choice]
            turned = min(candidates, key=lambda i: abs(float(wrap_angle_rad(bearings[i] - target))) - 0.05 * lengths[i])
            # turn by the choice itself: a proposal's end cuts the corner and would under-turn the heading
            state.desired_yaw_rad = float(wrap_angle_rad(target))
            state.decisions.append(Decision(choice, float(origin[0]), float(origin[1]), state.desired_yaw_rad))
            state.cooldown_until_m = state.odometer_m + params.junction_cooldown_m
            return turned
        state.route.insert(0, choice)  # the asked way is not (yet) visible: keep the choice for later

    cost = np.abs(relative) - 0.1 * lengths - 0.2 * scores.astype(np.float64)
    if not state.route and state.goal_heading_rad is None:
        cost -= 1.0 * _explore_gain(waypoints_rc, local_map)
        cost[np.array(classes) == "back"] += 2.0
    cost[~valid] = np.inf
    best = int(np.argmin(cost))
    if abs(relative[best]) > params.follow_bend_rad and not cooling:
        state.desired_yaw_rad = float(wrap_angle_rad(bearings[best]))  # the corridor bends: follow it
    elif not state.route and state.goal_heading_rad is None:
        # exploring: the heading drifts with the chosen way (hysteresis, not a fixed goal)
        state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + 0.5 * relative[best]))
    return best
