"""Choosing one of the k proposals: follow the operator's route at junctions, or explore.

Pure code. Each proposal is judged by where it ends, seen from the drone: its bearing in NED and
its class relative to the direction the operator wants (left / straight / right / back).

- Route mode ("rough direction known, goal unknown"): the policy keeps a desired heading in NED.
  When the valid proposals that do not retrace the past track split into two or more classes (a
  junction), or offer a single turn that is the route's next choice (an L junction), it takes that
  choice, turns the desired heading by it (a quarter turn for left/right), and does not look for a
  new junction until the drone is `junction_cooldown_m` away from where it decided (proposals see a
  junction about 3 m before and after it). A single turn the route does not name is a bend: the
  heading turns with it (`_bends`: not judged where a proposal was cut to nothing at the drone, beside a
  corner, and only where a way of the turn ends heading the turn's way, not behind the drone). Between junctions
  the policy follows the proposal nearest the desired heading, preferring one that ends near the last chosen end,
  so the drone does not hop between ways from map to map.
  Once the route's choices are used up the policy stays in route mode: the end of the route is the
  way on from the last junction (straight on through junctions it meets, turning with bends) until the
  operator lands the drone. A junction's size (the free space around the chosen way) stretches the
  cooldown, so a wide junction's other arms do not take the route's next choice.
  A way out of a junction is an opening: a proposal at least `way_min_length_m` long that does not retrace the
  track, ends ahead of the drone or beside it (at most `way_behind_m` behind: not in an arm already passed), and
  has `way_room_m` of room past its end in its class's direction (not a short path to a side wall). Until the
  drone is out of the junction (past its cooldown, and no longer among proposals that lead more than one way) the
  commitment is to the way chosen, not to a path: each map takes that way's proposal most aligned with it, as the
  choice did (and not one back into an arm behind where it arrived), so the path does not slide with the
  proposals into a wide junction's other arm; once no proposal leads the chosen way (a dead end) the junction is
  over.
  A 'straight' choice is looked at again once the drone is `phantom_check_m` on: if none of the ways it left runs
  through seen space and still opens in the map by then, the junction was the edge of the seen space (the first
  maps' wedge at take-off: phantoms.py) and the choice goes back to the route.
- Goal-heading mode (operator gives a rough direction, no junction choices: rooms, floor plans) and
  explore mode (neither): prefer proposals that end in unknown space and in places not visited before
  (a world-fixed visited map over the whole flight, not only the map's short past track), towards the
  goal heading if there is one. Where the operator also gave the goal's distance and the goal is in plain view
  (seen free and clear, within `goal_way_max_m`), the straight way to it is offered among the proposals
  (`_offer_goal_way`): a goal in a seen pocket, a room's corner, is where no proposal leads.
- Commitment in every mode: the proposal that continues the last chosen path (its next metres stay within
  `continue_radius_m` of it, `_departure_m`) is kept unless another is better by `switch_margin` plus
  `switch_per_m` per metre the other departs from the path being flown, so the choice does not flip between
  two ways from map to map, least of all between the two sides of an obstacle right in front of it (the
  far ends of proposals move with every map: they are not what is compared). Every proposal also pays
  `hysteresis_per_m` per metre of departure.
- Places given up (goal heading): a room whose only door leads away from the goal holds the drone (turning back
  costs more than any visited place); after `trapped_maps` maps about one place it is given up, and ways ending
  there cost `given_up_cost` more from then on; until the drone is out of it, its heading is back the way it came.
- Dead ends: with no valid proposal for `stuck_maps` maps in a row, the policy backs out along the
  drone's own flown positions (free space by construction), turns its heading round and marks the
  place visited, so exploration does not go back into it.
Obstacles, for the policy, are the occupied cells and the unknown ones next to them (`policy_clearance_m`): the
unseen side of what the camera saw, round a corner or along a thin stroke.
Every proposal that clears the drone radius (as given, or once pushed clear as below) is then pushed off obstacles
to `prefer_clearance_m` where the free space allows (kept so only if that leaves it clear). A proposal that comes
within the drone radius of an obstacle is first pushed off it (`push_clear`: a shortest path hugs the corners it
turns round, and a doorway or narrow side exit is entered only by a path that clears them); if that does not clear
it, it is cut before it comes that close. What is left must be at least
`min_length_m` long to be chosen; if none is, -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.frames import GridSpec, WindowPose, grid_to_ned, ned_to_grid, turn_class, wrap_angle_rad
from common.grid_geometry import arc_length, clearance_cells
from common.messages import GridChannel, LocalMap, RouteChoice
from common.plan_check import (
    WALL_SIDE_M,
    check_bounds,
    check_plan,
    clearance_map_m,
    known_free_length_m,
    safe_length_m,
    truncate_polyline,
)
from groundstation.flight import kernels, phantoms

BEND_CUT_M = 0.05  # a proposal shorter than this was cut at the drone: the drone is beside an obstacle (_bends)
BEND_TAIL_M = 1.0  # a bend's way ends heading the turn's way over its last metre ...
BEND_TAIL_RAD = math.radians(45)  # ... to within this
BEND_BEHIND_M = 0.5  # ... and ends no further than this behind the drone (a corridor bends on ahead, not back)
TURN_RAD = {"left": -math.pi / 2, "straight": 0.0, "right": math.pi / 2}


@dataclass
class Decision:
    choice: str
    north_m: float
    east_m: float
    desired_yaw_rad: float


VISIT_CELL_M = 0.5  # visited-map cell
PUSH_ITERATIONS = 12  # push_clear's steps (each moves a point at most a cell)


@dataclass
class PolicyState:
    route: list[RouteChoice] = field(default_factory=list)  # remaining junction choices
    route_given: bool = False  # a route was set: route mode to its end, even with no choice left
    desired_yaw_rad: float | None = None
    goal_heading_rad: float | None = None  # operator's rough goal direction, overrides exploration
    goal_distance_m: float = 0.0  # how far the goal is along it from where the drone was when pointed (0: not known)
    goal_ne: tuple[float, float] | None = None  # that point, placed at the first map after the pointing (choose)
    decisions: list[Decision] = field(default_factory=list)
    decided_at_ne: tuple[float, float] | None = None  # no new junction until the drone is far from here
    last_path_ne: NDArray[np.float64] | None = None  # the last chosen proposal (N, 2): commitment
    last_desired_rad: float = 0.0  # the desired heading when it was chosen
    cooldown_m: float = 0.0  # progress along the new heading needed before the next junction
    visited: dict[tuple[int, int], int] = field(default_factory=dict)  # world-fixed cells -> maps spent there
    flown_ne: list[tuple[float, float]] = field(default_factory=list)  # positions, at least 0.2 m apart
    stuck: int = 0  # maps in a row without a valid proposal
    retreats: int = 0  # backings out of a dead end so far (_retreat)
    given_up_ne: list[tuple[float, float]] = field(default_factory=list)  # centres of places given up (see choose)
    escape_yaw_rad: float | None = None  # the way out of the place last given up, until the drone is out of it
    in_junction: bool = False  # a route choice was taken and the drone is not yet out of its junction (_cooling)
    arrival_yaw_rad: float = 0.0  # the desired heading the drone arrived at that junction with
    # a 'straight' choice to look at again (_recheck_phantom): where it was taken, the heading, the ways it left
    # (class, NED points), until the drone is `phantom_check_m` on
    unconfirmed: tuple[tuple[float, float], float, list[tuple[str, NDArray[np.float32]]]] | None = None

    def __post_init__(self) -> None:
        self.route_given = self.route_given or bool(self.route)

    def point(self, heading_rad: float, distance_m: float = 0.0) -> None:
        """The operator points: the goal's rough direction and, where known, its distance (0: not known)."""
        self.goal_heading_rad = self.desired_yaw_rad = heading_rad
        self.goal_distance_m = max(0.0, distance_m)
        self.goal_ne = None

    def visit(self, north_m: float, east_m: float, weight: int = 1) -> None:
        key = (math.floor(north_m / VISIT_CELL_M), math.floor(east_m / VISIT_CELL_M))
        self.visited[key] = self.visited.get(key, 0) + weight
        if not self.flown_ne or math.dist(self.flown_ne[-1], (north_m, east_m)) >= 0.2:
            self.flown_ne.append((north_m, east_m))
            del self.flown_ne[:-400]

    def visits_near(self, points_ne: NDArray[np.float64], radius_cells: int = 1) -> NDArray[np.float64]:
        """Maps spent within `radius_cells` cells of each point (a measure of having been there)."""
        out = np.zeros(len(points_ne))
        for k, (n, e) in enumerate(points_ne):
            i, j = math.floor(n / VISIT_CELL_M), math.floor(e / VISIT_CELL_M)
            out[k] = sum(
                self.visited.get((i + a, j + b), 0)
                for a in range(-radius_cells, radius_cells + 1)
                for b in range(-radius_cells, radius_cells + 1)
            )
        return out


@dataclass(frozen=True)
class PolicyParams:
    drone_radius_m: float = 0.2
    min_length_m: float = 0.6  # shorter proposals are not a way to go
    cut_margin_m: float = 0.15  # a proposal is cut this far before it would come too close to an obstacle
    margin_m: float = 0.05  # proposals clear obstacles by the drone radius plus this (the pilot checks the radius):
    # what the vehicle's tracking error and the map's edges (a door frame seen edge-on) take
    push_margin_m: float = 0.08  # ... unless pushed off the obstacle it clears the radius by this (push_clear)
    junction_cooldown_m: float = 4.5  # straight-line distance from the decision point (immune to hovering)
    way_min_length_m: float = 1.2  # a way out of a junction is an opening at least this long ...
    way_room_m: float = 1.0  # ... that goes on past its end, in its class's direction, at least this far (_opens)
    way_behind_m: float = 1.0  # ... and ends no further than this behind the drone (an arm beside it, not one passed)
    look_rad: float = math.radians(45)  # junctions and bends are judged only when the camera faces the desired heading
    # (or, a turn flown round once no cooldown holds, the heading turned by it)
    hysteresis_per_m: float = 0.3  # cost per metre a proposal strays from the last chosen path (see _departure_m)
    max_track_overlap: float = 0.3  # proposals with more of their waypoints on the past track retrace it
    geofence_radius_m: float = 1e6
    switch_margin: float = 0.35  # another proposal must beat the one continuing the last choice by this ...
    switch_per_m: float = 0.6  # ... plus this per metre it departs from the last chosen path (switch_extra_max more):
    # swapping one side of a pillar for the other right in front of it is what the vehicle cannot fly
    switch_extra_max: float = 0.5  # so a way 50 deg or more worse than another is left even so
    recommit_rad: float = math.radians(20)  # the heading turned by more since the last choice: choose afresh
    continue_radius_m: float = 0.4  # a proposal that departs less than this from the last chosen path continues it
    goal_explore_weight: float = 0.4  # weight of unknown space when a goal direction is given (1 when exploring)
    visited_weight: float = 0.04  # cost per map already spent near a proposal's end (explore, goal heading)
    visited_cap: float = 1.5  # ... at most this much
    stuck_maps: int = 20  # maps in a row without a valid proposal before backing out (2 s at 10 Hz; a narrow
    # way is often blocked for a moment, and backing out of a place that is not a dead end loses the route)
    retreat_m: float = 2.5  # how far back along the flown positions a retreat goes
    prefer_clearance_m: float = 0.45  # paths are pushed this far off obstacles where there is room (a 0.9 m door's
    # middle): the vehicle cuts inside a turn by up to 0.2 m at 1 m/s (rooms-1: 0.14 m from a door frame on a path
    # that cleared it by 0.3 m)
    trapped_maps: int = 200  # goal heading: this many maps (20 s) spent within trapped_cells visited cells (3 m, a
    trapped_cells: int = 6  # room) of one place and the place is given up: the goal's direction leads into a dead end
    given_up_m: float = 2.5  # proposals ending this close to a place given up ...
    given_up_cost: float = 3.0  # ... cost this much more (more than any heading error that does not turn back)
    goal_way_max_m: float = 3.0  # a goal this near, in plain view (seen free, clear), is offered the straight way ...
    goal_way_past_m: float = 0.5  # ... to it, and on this far past it where the space allows (_offer_goal_way)
    phantom_edge_share: float = 0.5  # a way with at least this share along unseen space's edge is not seen ...
    phantom_check_m: float = 1.5  # ... and a 'straight' choice none of whose other ways is seen and still opens
    # this far on is given back to the route (a phantom junction at take-off: phantoms.py)
    hidden_side_m: float = WALL_SIDE_M  # unknown cells this close to an occupied one count as obstacle
    # (policy_clearance_m; the pilot's rule for a wall's unseen side too; 0.3 m left a drone hovering at the start of a
    # narrow maze corridor no way to go: maze-0 never moved)


def _endpoint_bearings(
    waypoints_ne: NDArray[np.float32], origin_ne: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    ends = waypoints_ne[:, -1, :].astype(np.float64) - origin_ne
    return np.arctan2(ends[:, 1], ends[:, 0]), np.linalg.norm(ends, axis=1)


def usable_proposals(
    waypoints_ne: NDArray[np.float32],
    local_map: LocalMap,
    params: PolicyParams,
    clearance_m: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Cut each proposal (k, T, 2) in NED where it first comes within the drone radius of an obstacle
    (less a margin), resampled to T points; valid = what is left is long enough and in the geofence.
    `clearance_m`: the map's `policy_clearance_m`, where the caller has it (computed here otherwise).

    Cutting rather than dropping keeps the way a proposal shows when only its far end is blocked
    (a dead end ahead, a corner cut short)."""
    clearance = policy_clearance_m(local_map, params.hidden_side_m) if clearance_m is None else clearance_m
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    cut = waypoints_ne.astype(np.float64)
    valid = np.zeros(len(cut), dtype=bool)
    radius_m = params.drone_radius_m + params.margin_m
    pushing: PushField | None = None  # made on the first push
    for i in range(len(cut)):
        safe_m = safe_length_m(cut[i], local_map, radius_m, clearance)
        if safe_m < math.inf:
            pushing = pushing or push_field(clearance, local_map.resolution_m)
            pushed = push_clear(cut[i], local_map, pushing, radius_m + params.push_margin_m)
            if safe_length_m(pushed, local_map, radius_m, clearance) == math.inf:
                cut[i], safe_m = pushed, math.inf
            else:
                cut[i] = truncate_polyline(cut[i], max(0.0, safe_m - params.cut_margin_m))
        if safe_m == math.inf and params.prefer_clearance_m > radius_m:
            # a shortest path passes a corner at the least clearance the planner allows, and the vehicle cuts
            # inside a turn: where the free space allows, the path is moved off the corner (a doorway's middle)
            pushing = pushing or push_field(clearance, local_map.resolution_m)
            roomy = push_clear(cut[i], local_map, pushing, params.prefer_clearance_m)
            if safe_length_m(roomy, local_map, radius_m, clearance) == math.inf:
                cut[i] = roomy
        length = float(np.sum(np.linalg.norm(np.diff(cut[i], axis=0), axis=1)))
        # cut[i] is the polyline last measured safe when safe_m is inf: only its bounds are left to check
        verdict = (
            check_bounds(cut[i], origin, params.geofence_radius_m)
            if safe_m == math.inf
            else check_plan(cut[i], local_map, radius_m, origin, params.geofence_radius_m, clearance)
        )
        valid[i] = length >= params.min_length_m and verdict.ok
    return cut.astype(np.float32), valid


def policy_clearance_m(local_map: LocalMap, hidden_side_m: float) -> NDArray[np.float64]:
    """Distance (m) from each cell to the nearest obstacle, where obstacles are the occupied cells and the unknown
    cells within `hidden_side_m` of one: the side of an obstacle the camera has not seen yet (round a corner, the
    far part of a thin stroke, a door frame seen edge-on). A shortest path hugs unknown space by a cell or two, so
    round the corner of a seen face it would run along the unseen face at that distance; once the camera sees it,
    the drone is already too close to turn away."""
    occupied = local_map.grid[GridChannel.OCCUPIED].astype(bool)
    if hidden_side_m > 0 and occupied.any():
        unknown = local_map.grid[GridChannel.UNKNOWN].astype(bool)
        near = clearance_cells(occupied) * local_map.resolution_m <= hidden_side_m
        occupied = occupied | (unknown & near)
    return clearance_cells(occupied) * local_map.resolution_m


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
    clearance_m: NDArray[np.float64] | None = None,
) -> int:
    """Pick a proposal index (or -1) and update `state` (route progress, desired heading).

    `valid` comes with waypoints already cut by `usable_proposals`; without it they are cut here. `clearance_m`:
    the map's `policy_clearance_m` where the caller has it (one distance transform per map, not two). Backing out
    of a dead end replaces proposal 0 of `waypoints_ne` (and `valid`), in place, by the way back."""
    origin = np.array([local_map.window_north_m, local_map.window_east_m])
    given_ne = waypoints_ne
    if clearance_m is None:
        clearance_m = policy_clearance_m(local_map, params.hidden_side_m)
    if valid is None:
        waypoints_ne, valid = usable_proposals(waypoints_ne, local_map, params, clearance_m)
    state.visit(float(origin[0]), float(origin[1]))
    if state.desired_yaw_rad is None:
        state.desired_yaw_rad = local_map.window_yaw_rad
    if not valid.any():
        state.stuck += 1
        if state.stuck < params.stuck_maps:
            return -1
        chosen = _retreat(state, origin, waypoints_ne, valid, params)
        given_ne[0] = waypoints_ne[0]  # the retreat is what goes out
        return chosen
    state.stuck = 0
    route_mode = state.route_given or bool(state.route)
    goal_mode = state.goal_heading_rad is not None and not state.route
    if goal_mode:
        assert state.goal_heading_rad is not None
        _give_up_if_trapped(state, origin, params)
        # leaving a place given up, the heading is the way out (back along the flown path), not the goal's
        if state.escape_yaw_rad is not None and not _in_given_up(state, origin[None], params)[0]:
            state.escape_yaw_rad = None
        state.desired_yaw_rad = state.goal_heading_rad if state.escape_yaw_rad is None else state.escape_yaw_rad
        if state.goal_ne is None and state.goal_distance_m > 0:
            state.goal_ne = (
                float(origin[0] + state.goal_distance_m * math.cos(state.goal_heading_rad)),
                float(origin[1] + state.goal_distance_m * math.sin(state.goal_heading_rad)),
            )
        _offer_goal_way(
            state, local_map, origin, (waypoints_rc, waypoints_ne, given_ne), scores, valid, clearance_m, params
        )
    bearings, lengths = _endpoint_bearings(waypoints_ne, origin)
    _recheck_phantom(state, local_map, origin, clearance_m, params)
    cooling = near_decision = _cooling(state, origin, params)
    # a drone turned away from its heading (swinging round a corner) sees ways that are not the junction's
    turned_away = not _faces(local_map, state.desired_yaw_rad, params)
    cooling = cooling or turned_away

    relative = np.array([wrap_angle_rad(b - state.desired_yaw_rad) for b in bearings])
    classes = [turn_class(r) for r in relative]
    fresh = (
        valid
        & (lengths >= params.way_min_length_m)
        & (_track_overlap(waypoints_rc, local_map) <= params.max_track_overlap)
    )
    # the drone is in a junction (or open space) while its proposals lead more than one way: until it is out of
    # the one where the route chose, it keeps to the way chosen (below), however early the choice was taken
    in_view = {classes[i] for i in np.flatnonzero(fresh)} - {"back"}
    state.in_junction = state.in_junction and (near_decision or len(in_view) >= 2)
    # a route choice is taken only at an opening that goes on past the proposal's end (not a path to a side wall)
    # and ends ahead of the drone, beside it or at most `way_behind_m` behind it: one that ends further behind
    # leads into an arm already passed, the last junction's when that is wide
    fresh &= _opens(waypoints_ne, classes, state.desired_yaw_rad, local_map, clearance_m, params)
    fresh &= lengths * np.cos(relative) >= -params.way_behind_m
    ways = {classes[i] for i in np.flatnonzero(fresh)} - {"back"}

    # a junction: several ways; or a bend the route names (an L junction offers one way, and it is the choice)
    turn = next(iter(ways)) if len(ways) == 1 and ways <= {"left", "right"} else ""
    if turn and turned_away and not near_decision and _faces(local_map, state.desired_yaw_rad + TURN_RAD[turn], params):
        # the drone followed the one way round a corner before the policy judged it (a junction's cooldown still
        # ran there): the camera looks along the turn, and the turn is judged (lockstep maze-27 flew an L junction
        # 4.2 m after the last choice and kept its old heading, so the next junction's 'left' went right)
        cooling = False
    if state.route and not cooling and (len(ways) >= 2 or turn == state.route[0]):
        choice = state.route[0]
        candidates = [int(i) for i in np.flatnonzero(fresh) if classes[i] == choice]
        if candidates:  # else the asked way is not (yet) visible: keep the choice for later
            state.route.pop(0)
            # turn by the choice itself: a proposal's end cuts the corner and would under-turn the heading
            state.arrival_yaw_rad = state.desired_yaw_rad
            state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + TURN_RAD[choice]))
            turned = _most_aligned(candidates, bearings, lengths, state.desired_yaw_rad)
            state.decisions.append(Decision(choice, float(origin[0]), float(origin[1]), state.desired_yaw_rad))
            _start_cooldown(state, origin, local_map, waypoints_ne[turned], params)
            if choice == "straight":
                left_ways = ways - {choice}
                others = [(classes[i], waypoints_ne[i].copy()) for i in np.flatnonzero(fresh)]
                others = [(c, way) for c, way in others if c in left_ways]
                state.unconfirmed = ((float(origin[0]), float(origin[1])), state.desired_yaw_rad, others)
            state.last_path_ne = waypoints_ne[turned].astype(np.float64)
            state.in_junction = True
            return turned
    # the way chosen leads out of the junction ahead of where the drone arrived, not back into an arm it passed
    # (two junctions close together: the first one's arm is still in view at the second)
    arrived = lengths * np.cos(bearings - state.arrival_yaw_rad) >= -params.way_behind_m
    way = [int(i) for i in np.flatnonzero(fresh & arrived) if classes[i] == "straight"]
    # no proposal at all leading the way chosen (a dead end, or the drone turned away): the junction is over, and
    # the proposals are judged as anywhere else (held to it, a drone in a dead end went back and forth);
    # only short ones for a moment (round the corner into it) is not the end of it
    leads = valid & arrived & (np.array(classes) == "straight")
    state.in_junction = state.in_junction and bool(leads.any())
    if state.in_junction and way:
        # in a junction the commitment is to the way the route chose, not to a path: each map takes the proposal
        # of that way most aligned with it, as the choice did. A wide junction's proposals slide, map by map, from
        # the chosen arm towards another one, and the path continuing the last one slid with them (into an arm
        # not asked for); between junctions it holds
        best = _most_aligned(way, bearings, lengths, state.desired_yaw_rad)
        state.last_path_ne = waypoints_ne[best].astype(np.float64)
        state.last_desired_rad = state.desired_yaw_rad
        return best
    bend = route_mode and turn and not cooling and not ways & {"straight"}
    if bend and _bends(waypoints_ne, lengths, classes, fresh, turn, state.desired_yaw_rad):
        # the corridor bends (and the route does not name it): turn the heading with it, once
        state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + TURN_RAD[turn]))
        best_turn = min((int(i) for i in np.flatnonzero(fresh) if classes[i] == turn), key=lambda i: -float(lengths[i]))
        _start_cooldown(state, origin, local_map, waypoints_ne[best_turn], params)
        relative = np.array([wrap_angle_rad(b - state.desired_yaw_rad) for b in bearings])
        classes = [turn_class(r) for r in relative]

    cost = np.abs(relative) - 0.1 * lengths - 0.2 * scores.astype(np.float64)
    cost[np.array(classes) == "back"] += 2.0  # turning back is the last resort in every mode
    ends = waypoints_ne[:, -1, :].astype(np.float64)
    if not route_mode:
        # explore / goal heading: unknown space and places not been to; the heading is a pull, not a rail
        # with a goal direction, unknown space is worth less than the direction: a hall's unseen sides are not
        # the way; where the direction is blocked (a wall between rooms) the visited map and unknown space lead
        cost -= (params.goal_explore_weight if goal_mode else 1.0) * _explore_gain(waypoints_rc, local_map)
        cost += np.minimum(params.visited_cap, params.visited_weight * state.visits_near(ends))
        if goal_mode:
            cost += params.given_up_cost * _in_given_up(state, ends, params)
    departure = _departure_m(waypoints_ne, state.last_path_ne)
    cost += params.hysteresis_per_m * np.minimum(departure, 3.0)
    cost[~valid] = np.inf
    best = int(np.argmin(cost))
    if state.last_path_ne is not None:
        # commit: keep continuing the last choice unless another way is clearly better; the further the other
        # way departs from the path being flown, the clearer (a late swap round an obstacle is the dangerous one)
        near = np.where(valid, departure, np.inf)
        incumbent = int(np.argmin(near))
        margin = params.switch_margin + min(params.switch_extra_max, params.switch_per_m * float(departure[best]))
        # a new heading (a junction's turn, the operator pointing again) is a new choice: no commitment to the old
        turned = abs(float(wrap_angle_rad(state.desired_yaw_rad - state.last_desired_rad))) > params.recommit_rad
        if not turned and near[incumbent] <= params.continue_radius_m and cost[incumbent] <= cost[best] + margin:
            best = incumbent
    state.last_path_ne = waypoints_ne[best].astype(np.float64)
    state.last_desired_rad = state.desired_yaw_rad
    if not route_mode and not goal_mode:
        # exploring: the heading drifts with the chosen way (hysteresis, not a fixed goal)
        state.desired_yaw_rad = float(wrap_angle_rad(state.desired_yaw_rad + 0.5 * relative[best]))
    return best


def _offer_goal_way(
    state: PolicyState,
    local_map: LocalMap,
    origin: NDArray[np.float64],
    proposals: tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]],
    scores: NDArray[np.float32],
    valid: NDArray[np.bool_],
    clearance_m: NDArray[np.float64],
    params: PolicyParams,
) -> None:
    """The straight way to the goal, offered where the goal is in plain view.

    The networks propose ways out into unknown space; a goal in a seen pocket (a room's corner, the end of a dead
    end) is where none of them leads, and the drone turned back 1 m short of it. So where the goal's place is known
    (`goal_ne`) and at most `goal_way_max_m` away, the straight line from the drone to it and on, up to
    `goal_way_past_m` past it (a goal line is crossed, not touched), through seen free cells and clear of obstacles
    by the radius plus margin (cut `cut_margin_m` short), is offered where it reaches the goal. It replaces a
    proposal in place (an invalid one, else the one most off its direction: in `proposals` (grid, NED as judged,
    NED as given), `scores` (0: not the network's) and `valid`), and is judged with the others."""
    if state.goal_ne is None:
        return
    to_goal = np.asarray(state.goal_ne) - origin
    goal_m = float(np.linalg.norm(to_goal))
    if goal_m < 1e-6 or goal_m > params.goal_way_max_m:
        return
    waypoints_rc, waypoints_ne, given_ne = proposals
    heading = to_goal / goal_m
    line = origin + np.array([[0.0], [goal_m + params.goal_way_past_m]]) * heading
    radius_m = params.drone_radius_m + params.margin_m
    free_m = known_free_length_m(line, local_map)
    reach_m = min(free_m, safe_length_m(line, local_map, radius_m, clearance_m) - params.cut_margin_m)
    if reach_m < max(goal_m, params.min_length_m):
        return
    way = origin + np.linspace(0.0, reach_m, waypoints_ne.shape[1])[:, None] * heading
    if not check_bounds(way, origin, params.geofence_radius_m).ok:  # its safety on the map: measured just above
        return
    if (~valid).any():
        i = int(np.flatnonzero(~valid)[0])
    else:
        bearings, _ = _endpoint_bearings(waypoints_ne, origin)
        towards = math.atan2(float(heading[1]), float(heading[0]))
        i = int(np.argmax([abs(float(wrap_angle_rad(b - towards))) for b in bearings]))
    waypoints_ne[i] = way
    given_ne[i] = way
    waypoints_rc[i] = ned_to_grid_points(way, local_map)
    scores[i] = 0.0
    valid[i] = True


def _most_aligned(
    candidates: list[int], bearings: NDArray[np.float64], lengths: NDArray[np.float64], heading_rad: float
) -> int:
    """The candidate whose end is most aligned with `heading_rad`, the longer the better."""
    return min(candidates, key=lambda i: abs(float(wrap_angle_rad(bearings[i] - heading_rad))) - 0.05 * lengths[i])


def _in_given_up(state: PolicyState, ends_ne: NDArray[np.float64], params: PolicyParams) -> NDArray[np.float64]:
    """1 for each end within `given_up_m` of a place given up, else 0."""
    if not state.given_up_ne:
        return np.zeros(len(ends_ne))
    d = np.linalg.norm(ends_ne[:, None, :] - np.asarray(state.given_up_ne)[None], axis=2)
    return (d.min(axis=1) < params.given_up_m).astype(np.float64)


def _give_up_if_trapped(state: PolicyState, origin: NDArray[np.float64], params: PolicyParams) -> None:
    """With a goal direction, the heading pull keeps the drone in a room whose only door leads away from the goal
    (turning back costs more than any visited place): once it has spent `trapped_maps` maps about one place, that
    place is given up, and ways ending there cost `given_up_cost` more from then on, wherever the drone is. Its
    visits are forgotten (the cost stands for them), so the way out is not given up too."""
    r = params.trapped_cells
    if float(state.visits_near(origin[None], radius_cells=r)[0]) < params.trapped_maps:
        return
    state.given_up_ne.append((float(origin[0]), float(origin[1])))
    back = next((p for p in reversed(state.flown_ne) if math.dist(p, origin) >= params.given_up_m), None)
    if back is None:  # never that far from here: turn round
        state.escape_yaw_rad = float(wrap_angle_rad((state.goal_heading_rad or 0.0) + math.pi))
    else:
        state.escape_yaw_rad = math.atan2(back[1] - float(origin[1]), back[0] - float(origin[0]))
    i, j = math.floor(origin[0] / VISIT_CELL_M), math.floor(origin[1] / VISIT_CELL_M)
    for a in range(-r, r + 1):
        for b in range(-r, r + 1):
            state.visited.pop((i + a, j + b), None)


def _departure_m(
    waypoints_ne: NDArray[np.float32],
    last_path_ne: NDArray[np.float64] | None,
    along_m: tuple[float, ...] = (0.75, 1.5),
) -> NDArray[np.float64]:
    """How far each proposal departs from the last chosen path: the largest distance, from the last path's
    polyline, of the proposal's points `along_m` metres along it (its end where it is shorter). Judged on
    the first metres, where the vehicle goes next, not at the far end, which moves with every map."""
    if last_path_ne is None or len(last_path_ne) < 2:
        return np.zeros(len(waypoints_ne))
    a, b = last_path_ne[:-1], last_path_ne[1:]
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    out = np.zeros(len(waypoints_ne))
    for i, wp in enumerate(waypoints_ne.astype(np.float64)):
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
        s = np.minimum(np.asarray(along_m), cum[-1])
        pts = np.column_stack([np.interp(s, cum, wp[:, 0]), np.interp(s, cum, wp[:, 1])])
        t = np.clip(np.einsum("pkj,kj->pk", pts[:, None, :] - a[None], ab) / ab2, 0.0, 1.0)
        d = np.linalg.norm(pts[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
        out[i] = float(d.max())
    return out


def _opens(
    waypoints_ne: NDArray[np.float32],
    classes: list[str],
    desired_yaw_rad: float,
    local_map: LocalMap,
    clearance: NDArray[np.float64],
    params: PolicyParams,
) -> NDArray[np.bool_]:
    """Whether each proposal is an opening: the drone fits (policy clearance at least its radius) all along
    `way_room_m` beyond the proposal's end, in the direction of its class (the desired heading turned by it;
    outside the map counts as open). A shortest path in a wide corridor often ends at the side wall, 1.5-2 m
    away and 45-70 deg off the heading: a 'right' that leads nowhere, which made a junction of a straight
    corridor and used the route's choice there, metres before the junction (whose other arm the next choice then
    fell to). A side arm, or the corridor ahead, goes on past the end of a way into it."""
    out = np.zeros(len(waypoints_ne), dtype=bool)
    rows, cols = clearance.shape
    res = local_map.resolution_m
    s = np.arange(res, params.way_room_m + 1e-9, res)
    for i, c in enumerate(classes):
        if c == "back":
            continue
        heading = desired_yaw_rad + TURN_RAD[c]
        pts = waypoints_ne[i, -1].astype(np.float64) + s[:, None] * np.array([math.cos(heading), math.sin(heading)])
        rc = np.floor(ned_to_grid_points(pts, local_map)).astype(int)
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
        out[i] = bool(np.all(clearance[rc[inside, 0], rc[inside, 1]] >= params.drone_radius_m))
    return out


def _faces(local_map: LocalMap, yaw_rad: float, params: PolicyParams) -> bool:
    """Whether the camera (the map's window) looks within `look_rad` of a heading."""
    return abs(float(wrap_angle_rad(local_map.window_yaw_rad - yaw_rad))) <= params.look_rad


def _bends(
    waypoints_ne: NDArray[np.float32],
    lengths: NDArray[np.float64],
    classes: list[str],
    fresh: NDArray[np.bool_],
    turn: str,
    desired_yaw_rad: float,
) -> bool:
    """Whether the one way the proposals offer is the corridor bending. Not judged from a map where a proposal was
    cut to nothing at the drone: beside a corner its ways on are cut at the start (lockstep corridor_T-5 took a
    junction's wide side for a bend, the north way cut). And only where a way of the turn ends heading the turn's
    way (over `BEND_TAIL_M` before its end): one that swings out and back into a corridor ahead ends heading on (maze-8,
    from a side arm, took the way into the arm ahead for a bend to the right). And only where that way ends at most
    `BEND_BEHIND_M` behind the drone: in the demo's real loop a way back and to the left, into space beside the
    corridor the map had not marked, ending 0.9 m behind and 134 deg off the heading, was taken for a bend at the
    second junction, and the drone flew back to its start."""
    if bool(np.any(lengths < BEND_CUT_M)):
        return False
    want = desired_yaw_rad + TURN_RAD[turn]
    ahead = np.array([math.cos(desired_yaw_rad), math.sin(desired_yaw_rad)])
    for i in np.flatnonzero(fresh):
        if classes[i] != turn:
            continue
        way = waypoints_ne[i].astype(np.float64)
        if float((way[-1] - way[0]) @ ahead) < -BEND_BEHIND_M:
            continue
        tail = way[-1] - truncate_polyline(way[::-1], BEND_TAIL_M)[-1]  # the last metre's direction
        if abs(float(wrap_angle_rad(math.atan2(tail[1], tail[0]) - want))) <= BEND_TAIL_RAD:
            return True
    return False


def _recheck_phantom(
    state: PolicyState,
    local_map: LocalMap,
    origin: NDArray[np.float64],
    clearance_m: NDArray[np.float64],
    params: PolicyParams,
) -> None:
    """Once the drone is `phantom_check_m` from where it chose 'straight', the ways it left are looked at again in
    the map it has now: a real junction's side way runs through seen space (phantoms.py) and still opens
    (`_opens`); if none does, the junction was the edge of the seen space at take-off, or a wide corridor's side
    wall not yet seen: the choice goes back to the front of the route, and the next junction is looked for at
    once. Undoing 'straight' changes no heading: the drone flew on as it would have."""
    if state.unconfirmed is None:
        return
    (north_m, east_m), heading_rad, others = state.unconfirmed
    if math.dist((float(origin[0]), float(origin[1])), (north_m, east_m)) < params.phantom_check_m:
        return
    state.unconfirmed = None
    near = phantoms.near_unknown(local_map)
    ways = np.stack([way for _, way in others])
    opens = _opens(ways, [c for c, _ in others], heading_rad, local_map, clearance_m, params)
    # a way no longer in the map cannot be judged: it stands as seen
    seen = [not phantoms.edge_share(local_map, way, near) >= params.phantom_edge_share for _, way in others]
    if any(o and v for o, v in zip(opens, seen, strict=True)):
        return
    if state.decisions and (state.decisions[-1].north_m, state.decisions[-1].east_m) == (north_m, east_m):
        state.decisions.pop()
    state.route.insert(0, "straight")
    state.decided_at_ne, state.cooldown_m, state.in_junction = None, 0.0, False


def _cooling(state: PolicyState, origin: NDArray[np.float64], params: PolicyParams) -> bool:
    """No new junction until the drone is `junction_cooldown_m` (straight line) from the last decision
    and has gone `state.cooldown_m` along the new heading: both immune to hovering."""
    if state.decided_at_ne is None or state.desired_yaw_rad is None:
        return False
    d = origin - np.asarray(state.decided_at_ne)
    along = float(d @ [math.cos(state.desired_yaw_rad), math.sin(state.desired_yaw_rad)])
    return float(np.linalg.norm(d)) < params.junction_cooldown_m or along < state.cooldown_m


def _start_cooldown(
    state: PolicyState,
    origin: NDArray[np.float64],
    local_map: LocalMap,
    way_ne: NDArray[np.float32],
    params: PolicyParams,
) -> None:
    """The junction is as big as the free space around the way taken: the next junction is looked for
    only once the drone has gone that far plus the proposals' reach along the new heading."""
    clearance = clearance_map_m(local_map)
    rc = ned_to_grid_points(way_ne.astype(np.float64), local_map)
    rows, cols = clearance.shape
    idx = np.clip(rc.astype(int), 0, [rows - 1, cols - 1])
    half_width_m = float(clearance[idx[:, 0], idx[:, 1]].max())
    state.decided_at_ne = (float(origin[0]), float(origin[1]))
    state.cooldown_m = min(params.junction_cooldown_m, 2.5 + half_width_m)


def ned_to_grid_points(points_ne: NDArray[np.float64], local_map: LocalMap) -> NDArray[np.float64]:
    rows, cols = local_map.grid.shape[1:]
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    return ned_to_grid(points_ne, window, GridSpec(rows, cols, local_map.resolution_m))


@dataclass(frozen=True)
class PushField:
    """What `push_clear` reads of a map, computed once per map: the clearance in cells (capped at 10 m) and its
    gradient along rows and columns."""

    clear_cells: NDArray[np.float64]
    grad_r: NDArray[np.float64]
    grad_c: NDArray[np.float64]


def push_field(clearance_m: NDArray[np.float64], resolution_m: float) -> PushField:
    """`PushField` of a map from its policy clearance (m) and cell size (m)."""
    clear = np.minimum(clearance_m, 10.0) / resolution_m
    grad_r, grad_c = (np.asarray(g, dtype=np.float64) for g in np.gradient(clear))
    return PushField(clear, grad_r, grad_c)


def push_clear(
    path_ne: NDArray[np.float64], local_map: LocalMap, field: PushField, target_m: float
) -> NDArray[np.float64]:
    """The path (N, 2) with its points pushed away from obstacles, up the clearance map's gradient, until they
    clear `target_m` where the free space allows; the first point (the drone) stays. A shortest path round a
    corner hugs it: pushed off it, the same way round clears the drone radius instead of being cut at the corner
    (a narrow side exit or doorway is then entered, not stopped short of). Resampled to N points."""
    clear, grad_r, grad_c = field.clear_cells, field.grad_r, field.grad_c
    rows, cols = clear.shape
    res = local_map.resolution_m
    spec = GridSpec(rows, cols, res)
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    arc = arc_length(path_ne)
    s = np.linspace(0.0, float(arc[-1]), max(2, int(arc[-1] / res) + 1))  # a point a cell
    dense = np.column_stack([np.interp(s, arc, path_ne[:, 0]), np.interp(s, arc, path_ne[:, 1])])
    rc = ned_to_grid(dense, window, spec)
    kernels.push_points(rc, clear, grad_r, grad_c, target_m / res, PUSH_ITERATIONS)
    out = grid_to_ned(rc, window, spec)
    out[0] = path_ne[0]
    return _resample(out, len(path_ne))


def push_steps_reference(rc: NDArray[np.float64], field: PushField, target_cells: float) -> None:
    """`push_clear`'s PUSH_ITERATIONS steps on the points rc (N, 2) in cells, in place, in numpy: the rule
    `kernels.push_points` compiles (the tests hold it to this)."""
    rows, cols = field.clear_cells.shape
    for _ in range(PUSH_ITERATIONS):
        idx = np.clip(np.floor(rc).astype(int), 0, [rows - 1, cols - 1])
        deficit = target_cells - field.clear_cells[idx[:, 0], idx[:, 1]]
        g = np.column_stack([field.grad_r[idx[:, 0], idx[:, 1]], field.grad_c[idx[:, 0], idx[:, 1]]])
        norm = np.linalg.norm(g, axis=1)
        move = (deficit > 0) & (norm > 1e-6)
        move[0] = False
        rc[move] += (np.minimum(deficit[move], 1.0) / norm[move])[:, None] * g[move]
        rc[1:-1] = 0.5 * rc[1:-1] + 0.25 * (rc[:-2] + rc[2:])  # keep it a path, not a zigzag


def _resample(path_ne: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    arc = arc_length(path_ne)
    s = np.linspace(0.0, float(arc[-1]), n)
    return np.column_stack([np.interp(s, arc, path_ne[:, 0]), np.interp(s, arc, path_ne[:, 1])])


def _retreat(
    state: PolicyState,
    origin: NDArray[np.float64],
    waypoints_ne: NDArray[np.float32],
    valid: NDArray[np.bool_],
    params: PolicyParams,
) -> int:
    """Back out of a dead end along the flown positions: proposal 0 is replaced, in place, by that path
    (its waypoints and `valid`), the heading turns round and the dead end is marked visited."""
    back: list[tuple[float, float]] = [(float(origin[0]), float(origin[1]))]
    length = 0.0
    for p in reversed(state.flown_ne[:-1]):
        length += math.dist(back[-1], p)
        back.append(p)
        if length >= params.retreat_m:
            break
    if length < params.min_length_m:
        return -1
    path = np.asarray(back)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.linspace(0.0, cum[-1], waypoints_ne.shape[1])
    waypoints_ne[0] = np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
    valid[0] = True
    end = path[-1] - origin
    state.desired_yaw_rad = math.atan2(float(end[1]), float(end[0]))
    state.visit(float(origin[0]), float(origin[1]), weight=40)
    state.last_path_ne = waypoints_ne[0].astype(np.float64)
    state.stuck = 0
    state.retreats += 1
    return 0
