import math

import numpy as np

from common.frames import GridSpec, WindowPose, grid_to_ned, ned_to_grid
from common.messages import Header, LocalMap
from groundstation.flight.policy import PolicyState, choose

SPEC = GridSpec(64, 64, 0.05)


def free_map(north=0.0, east=0.0, yaw=0.0) -> LocalMap:
    grid = np.zeros((4, 64, 64), np.uint8)
    grid[1] = 1
    return LocalMap(Header("drone1", 1, 0), grid, 0.05, north, east, yaw, -1.0)


def straight_line(end_rc, t=8):
    start = np.array([32.0, 32.0])
    return np.linspace(start, np.asarray(end_rc, float), t).astype(np.float32)


def proposals(m: LocalMap, ends_rc):
    rc = np.stack([straight_line(e) for e in ends_rc])
    window = WindowPose(m.window_north_m, m.window_east_m, m.window_yaw_rad)
    ne = np.stack([grid_to_ned(p, window, SPEC) for p in rc]).astype(np.float32)
    return rc, ne, np.full(len(ends_rc), 0.5, np.float32)


LEFT, STRAIGHT, RIGHT, BACK = (32, 4), (4, 32), (32, 60), (60, 32)


def test_route_choices_at_junction():
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT, BACK])
    state = PolicyState(route=["left", "right"])
    assert choose(state, m, rc, ne, scores) == 0
    assert state.route == ["right"]
    assert state.decisions[0].choice == "left"
    assert abs(state.desired_yaw_rad + math.pi / 2) < 1e-6  # a quarter turn, not the proposal's bearing
    # still at the junction (cooldown): keep going left, do not consume "right"
    assert choose(state, m, rc, ne, scores) == 0
    assert state.route == ["right"]


def test_next_junction_relative_to_new_heading():
    state = PolicyState(route=["left", "right"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT])
    choose(state, m, rc, ne, scores)
    # 5 m west (past the cooldown), facing west now: a new junction; "right" relative to west is north
    m2 = free_map(0.0, -5.0, -math.pi / 2)
    rc, ne, scores = proposals(m2, [LEFT, STRAIGHT, RIGHT])
    chosen = choose(state, m2, rc, ne, scores)
    end = ne[chosen, -1] - np.array([0.0, -5.0])
    assert end[0] > 1.0 and abs(end[1]) < 0.2  # north
    assert [d.choice for d in state.decisions] == ["left", "right"]


def test_corridor_follows_the_only_way_without_consuming_route():
    m = free_map()
    rc, ne, scores = proposals(m, [STRAIGHT, STRAIGHT])
    state = PolicyState(route=["left"])
    assert choose(state, m, rc, ne, scores) in (0, 1)
    assert state.route == ["left"]


def test_bend_updates_desired_heading():
    m = free_map()
    rc, ne, scores = proposals(m, [RIGHT, BACK])
    state = PolicyState(route=["left"])
    assert choose(state, m, rc, ne, scores) == 0
    assert abs(state.desired_yaw_rad - math.pi / 2) < 1e-6
    assert state.route == ["left"]


def test_no_bend_is_judged_beside_a_corner_where_the_way_on_was_cut_at_the_drone():
    # corridor_T-5: the straight way's proposals cut to nothing at the drone, beside the narrower corridor's corner;
    # the one way left, into a wide junction's side, was taken for a bend
    m = free_map()
    rc, ne, scores = proposals(m, [RIGHT, STRAIGHT])
    ne[1] = ne[1, :1]  # cut at its first point
    valid = np.array([True, False])
    state = PolicyState(route=["left"])
    assert choose(state, m, rc, ne, scores, valid=valid) == 0
    assert abs(state.desired_yaw_rad) < 1e-6 and state.route == ["left"]
    ne[1] = ne[0]  # the way on not cut: the one way right is the corridor bending
    state = PolicyState(route=["left"])
    choose(state, m, rc, ne, scores, valid=np.array([True, True]))
    assert abs(state.desired_yaw_rad - math.pi / 2) < 1e-6


def test_a_way_that_swings_out_and_ends_heading_on_is_not_a_bend():
    # maze-8, from a side arm: the one way ends 49 deg right of the heading, in the corridor ahead, heading on
    m = free_map()
    swing = np.concatenate([np.linspace([32.0, 32.0], [32.0, 54.0], 4), np.linspace([28.0, 55.0], [12.0, 55.0], 4)])
    window = WindowPose(0.0, 0.0, 0.0)
    ne = grid_to_ned(swing, window, SPEC).astype(np.float32)[None]
    state = PolicyState(route=["left"])
    assert choose(state, m, swing[None].astype(np.float32), ne, np.full(1, 0.5, np.float32)) == 0
    assert abs(state.desired_yaw_rad) < 1e-6  # the heading stays: not a bend


def test_a_way_back_beside_the_corridor_is_not_a_bend():
    # the demo's real loop, its second junction: the one fresh way ended 0.9 m behind the drone and 134 deg left of
    # the heading (its last metre 44 deg off a left turn), into space beside the corridor the map had not marked
    m = free_map()
    behind_left = (32 + 0.92 / 0.05, 32 - 0.97 / 0.05)
    rc, ne, scores = proposals(m, [behind_left, BACK])
    state = PolicyState(route=["right"])
    choose(state, m, rc, ne, scores)
    assert abs(state.desired_yaw_rad) < 1e-6 and state.route == ["right"]  # the heading stays: not a bend
    rc, ne, scores = proposals(m, [LEFT, BACK])  # the same way ending beside the drone: the corridor bends left
    state = PolicyState(route=["right"])
    choose(state, m, rc, ne, scores)
    assert abs(state.desired_yaw_rad + math.pi / 2) < 1e-6 and state.route == ["right"]


def test_an_l_junction_flown_round_before_it_was_judged_still_takes_the_route_choice():
    # maze-27: the drone followed the one way north round an L junction while the heading was still east (the last
    # choice's cooldown ran there); facing along the turn, the turn is the route's 'left' and the heading north
    m = free_map()  # the camera faces north
    rc, ne, scores = proposals(m, [STRAIGHT])
    state = PolicyState(route=["left", "right"])
    state.desired_yaw_rad = math.pi / 2
    assert choose(state, m, rc, ne, scores) == 0
    assert state.route == ["right"] and abs(state.desired_yaw_rad) < 1e-6
    # still looking 45 deg or more off both the heading and the turn: nothing judged
    m2 = free_map(0.0, 0.0, -math.pi / 4 - 0.1)
    state = PolicyState(route=["left", "right"])
    state.desired_yaw_rad = math.pi / 2
    choose(state, m2, *proposals(m2, [STRAIGHT]))
    assert state.route == ["left", "right"]


def test_blocked_proposals_never_chosen():
    m = free_map()
    m.grid[0, 2:24, 28:36] = 1  # wall ahead
    m.grid[1, 2:24, 28:36] = 0
    rc, ne, scores = proposals(m, [STRAIGHT, RIGHT])
    state = PolicyState()
    assert choose(state, m, rc, ne, scores) == 1
    rc, ne, scores = proposals(m, [STRAIGHT, STRAIGHT])
    assert choose(PolicyState(), m, rc, ne, scores) == -1


def test_explore_prefers_unknown_and_avoids_track():
    m = free_map()
    m.grid[1, :, :20] = 0
    m.grid[2, :, :20] = 1  # unknown to the left
    rc, ne, scores = proposals(m, [LEFT, RIGHT])
    assert choose(PolicyState(), m, rc, ne, scores) == 0
    m = free_map()
    m.grid[3, 32, 32:64] = 1  # came from the right
    rc, ne, scores = proposals(m, [LEFT, RIGHT])
    assert choose(PolicyState(), m, rc, ne, scores) == 0


def test_goal_heading():
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT])
    state = PolicyState(goal_heading_rad=math.pi / 2)  # east = right when facing north
    assert choose(state, m, rc, ne, scores) == 2


def test_way_back_along_the_track_is_not_a_junction():
    m = free_map()
    m.grid[3, 32:64, 30:35] = 1  # came from behind-right... along the back edge
    m.grid[3, 32, 32:64] = 1  # and from the right
    rc, ne, scores = proposals(m, [STRAIGHT, RIGHT])
    state = PolicyState(route=["right"])
    assert choose(state, m, rc, ne, scores) == 0  # straight on; the right is where we came from
    assert state.route == ["right"]


def test_no_second_decision_at_the_same_junction():
    state = PolicyState(route=["left", "right"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT])
    choose(state, m, rc, ne, scores)
    m2 = free_map(0.0, -2.0, -math.pi / 2)  # 2 m on, the junction's other branches still in view
    rc, ne, scores = proposals(m2, [LEFT, STRAIGHT, RIGHT])
    choose(state, m2, rc, ne, scores)
    assert state.route == ["right"]


def test_proposal_blocked_at_its_far_end_is_cut_not_dropped():
    from groundstation.flight.policy import PolicyParams, usable_proposals

    m = free_map()
    m.grid[0, 0:6, :] = 1  # a wall across the window 1.3 m ahead
    m.grid[1, 0:6, :] = 0
    rc, ne, scores = proposals(m, [STRAIGHT])
    cut, valid = usable_proposals(ne, m, PolicyParams(drone_radius_m=0.2))
    assert valid[0]
    reach = float(cut[0, -1, 0])  # north of the drone
    assert 0.6 < reach < 1.3 - 0.2 - 0.05  # stops short of the wall by the radius and the margin
    assert cut.shape == ne.shape
    assert choose(PolicyState(), m, rc, ne, scores) == 0


def test_commits_to_a_choice_instead_of_flipping_between_two_near_equal_ways():
    # a pillar ahead: ways left and right of it, nearly equal; the scores flip slightly from map to map
    m = free_map()
    state = PolicyState()
    picks = []
    for k in range(10):
        rc, ne, _ = proposals(m, [(8, 26), (8, 38)])
        scores = np.array([0.5 + 0.1 * (-1) ** k, 0.5 - 0.1 * (-1) ** k], np.float32)
        picks.append(choose(state, m, rc, ne, scores))
    assert len(set(picks)) == 1, picks


def test_after_the_last_choice_the_route_goes_on_straight_not_exploring():
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    state = PolicyState(route=["straight"])
    assert choose(state, m, rc, ne, scores) == 1 and state.route == []
    # 6 m on: a side way into unknown space is not taken; the route ends straight on
    m2 = free_map(6.0, 0.0, 0.0)
    m2.grid[1, :, :20] = 0
    m2.grid[2, :, :20] = 1
    rc, ne, scores = proposals(m2, [LEFT, STRAIGHT])
    assert choose(state, m2, rc, ne, scores) == 1
    assert abs(state.desired_yaw_rad) < 1e-6


def fly_into_a_dead_end(state: PolicyState):
    """Fly `state` north up to a wall (3 m); the dead end's map there and its proposals (none valid)."""
    for n in np.arange(0.0, 3.0, 0.1):  # flown north up to a wall
        m = free_map(float(n), 0.0, 0.0)
        rc, ne, scores = proposals(m, [STRAIGHT])
        choose(state, m, rc, ne, scores)
    m = free_map(3.0, 0.0, 0.0)
    # a dead end: the wall right ahead, walls 0.25 m either side: nothing is valid (a plan may lead away from a wall
    # the drone is at, common.plan_check's escape, but there is no room to either side to lead it to)
    for rows, cols in ((slice(0, 31), slice(None)), (slice(0, 40), slice(0, 27)), (slice(0, 40), slice(38, None))):
        m.grid[0, rows, cols] = 1
        m.grid[1, rows, cols] = 0
    return (m, *proposals(m, [STRAIGHT, LEFT]))


def test_backs_out_of_a_dead_end_along_its_own_flown_path():
    state = PolicyState()
    m, rc, ne, scores = fly_into_a_dead_end(state)
    results = []
    for _ in range(22):
        ne_k = ne.copy()
        results.append((choose(state, m, rc, ne_k, scores), ne_k))
    assert [r for r, _ in results[:19]] == [-1] * 19  # waits a moment first (a narrow way may be blocked briefly)
    chosen, ne_k = next((r, w) for r, w in results if r >= 0)
    path = ne_k[chosen]
    assert path[0, 0] == 3.0 and path[-1, 0] < 1.0 and np.abs(path[:, 1]).max() < 1e-6  # back south on the track
    assert abs(abs(state.desired_yaw_rad) - math.pi) < 0.05
    assert state.visits_near(np.array([[3.0, 0.0]]))[0] >= 40  # the dead end is remembered


def test_exploration_remembers_where_it_has_been_beyond_the_maps_track():
    state = PolicyState()
    # a loop: the drone spent a long time 2 m west of here, long enough ago to be off the map's track channel
    for _ in range(60):
        state.visit(1.5, -1.6)
    m = free_map()
    rc, ne, scores = proposals(m, [(4, 4), (4, 60)])  # north-west, where it was; north-east, new
    assert choose(state, m, rc, ne, scores) == 1


def test_goal_heading_pulls_but_a_blocked_way_is_explored_around():
    m = free_map()
    m.grid[0, 0:24, 24:40] = 1  # a wall straight ahead, towards the goal
    m.grid[1, 0:24, 24:40] = 0
    rc, ne, scores = proposals(m, [STRAIGHT, LEFT, RIGHT])
    state = PolicyState(goal_heading_rad=0.0)
    chosen = choose(state, m, rc, ne, scores)
    assert chosen in (1, 2) and state.desired_yaw_rad == 0.0


def test_a_wide_junction_keeps_the_next_choice_until_the_drone_is_out_of_it():
    state = PolicyState(route=["left", "right"])
    m = free_map()  # all free: a wide junction
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT])
    choose(state, m, rc, ne, scores)
    assert state.cooldown_m > 4.0
    # 3.5 m into the exit arm (west), a 4.5 m straight-line from the decision: the old junction's arms still show
    m2 = free_map(-2.9, -3.5, -math.pi / 2)
    rc, ne, scores = proposals(m2, [LEFT, STRAIGHT, RIGHT])
    choose(state, m2, rc, ne, scores)
    assert state.route == ["right"]


def _end_rc(bearing_deg: float, reach_cells: float = 28.0) -> tuple[float, float]:
    b = math.radians(bearing_deg)
    return (32.0 - reach_cells * math.cos(b), 32.0 + reach_cells * math.sin(b))


def test_keeps_its_side_of_an_obstacle_as_the_other_side_grows_more_attractive():
    # approaching a pillar: the way left of it bends ever more left, the way right stays near the heading;
    # swapping sides close to the pillar is what the vehicle cannot fly, so the first side is kept
    for state in (PolicyState(route_given=True), PolicyState(goal_heading_rad=0.0)):
        picks = []
        for k in range(12):
            m = free_map(0.1 * k, 0.0, 0.0)
            rc, ne, _ = proposals(m, [_end_rc(-25.0 - 5.0 * k), _end_rc(25.0)])
            picks.append(choose(state, m, rc, ne, np.array([1.0, 0.0], np.float32)))
        assert picks == [0] * 12, picks


def test_switches_when_the_way_being_flown_is_blocked():
    state = PolicyState()
    m = free_map()
    rc, ne, _ = proposals(m, [_end_rc(-30.0), _end_rc(30.0)])
    assert choose(state, m, rc, ne, np.array([1.0, 0.0], np.float32)) == 0
    m.grid[0, 10:20, 14:22] = 1  # an obstacle seen on the left way
    m.grid[1, 10:20, 14:22] = 0
    assert choose(state, m, rc, ne, np.array([1.0, 0.0], np.float32)) == 1


def test_a_path_hugging_a_doorway_corner_is_pushed_clear_and_enters_it_instead_of_being_cut_at_the_corner():
    from common.plan_check import check_plan
    from groundstation.flight.policy import PolicyParams, usable_proposals

    spec = GridSpec(128, 128, 0.05)
    grid = np.zeros((4, 128, 128), np.uint8)
    grid[1] = 1
    grid[0, :50, :] = 1  # a wall 0.7 m north of the drone (row 64) ...
    grid[0, :50, 70:88] = 0  # ... with a 0.9 m corridor going north through it, its west side 0.3 m east
    grid[1] = 1 - grid[0]
    m = LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)
    # the shortest way in: along the corridor's west corner and wall, 0.1 m off them
    rc = np.concatenate([np.linspace([64.0, 64.0], [51.0, 72.0], 6), np.linspace([49.0, 72.0], [8.0, 72.0], 10)])
    window = WindowPose(0.0, 0.0, 0.0)
    ne = grid_to_ned(rc, window, spec)[None].astype(np.float32)
    params = PolicyParams(drone_radius_m=0.25)
    cut, valid = usable_proposals(ne, m, params)
    assert valid[0]
    assert cut[0, -1, 0] > 2.0  # it goes up the corridor (the entrance is 0.7 m north), not to the corner
    assert check_plan(cut[0].astype(np.float64), m, 0.25, np.zeros(2), 1e6).ok
    assert np.allclose(cut[0, 0], ne[0, 0])  # from the drone


def test_with_a_goal_direction_an_open_way_towards_it_beats_unknown_space_off_to_the_side():
    m = free_map()
    m.grid[1, :, 44:] = 0
    m.grid[2, :, 44:] = 1  # unknown space to the east (a hall's unseen side)
    rc, ne, scores = proposals(m, [STRAIGHT, _end_rc(50.0)])
    assert choose(PolicyState(goal_heading_rad=0.0), m, rc, ne, scores) == 0


def test_pointed_a_new_way_it_chooses_afresh_instead_of_keeping_to_the_old_choice():
    state = PolicyState(goal_heading_rad=0.0)
    m = free_map()
    rc, ne, scores = proposals(m, [_end_rc(-20.0), _end_rc(40.0)])
    assert choose(state, m, rc, ne, scores) == 0
    state.goal_heading_rad = math.radians(45.0)  # the operator points again
    assert choose(state, m, rc, ne, scores) == 1


def test_a_path_round_a_seen_corner_keeps_the_drone_radius_from_the_unseen_side_behind_it():
    from common.grid_geometry import clearance_cells, polyline_points
    from groundstation.flight.policy import PolicyParams, policy_clearance_m, usable_proposals

    spec = GridSpec(128, 128, 0.05)
    grid = np.zeros((4, 128, 128), np.uint8)
    grid[1] = 1
    grid[0, 30:51, 70:72] = 1  # the seen west face of an obstacle, 0.3 m east of the drone and ahead of it
    grid[1, 30:51, 70:72] = 0
    grid[1, 30:56, 72:] = 0  # behind it and round its south end: not seen (where its south face may be)
    grid[2, 30:56, 72:] = 1
    grid[1, 51:56, 70:72] = 0
    grid[2, 51:56, 70:72] = 1
    m = LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)
    # a shortest path's way round the corner: 0.35 m from the face's end, one cell off the unknown space
    rc = np.concatenate([np.linspace([64.0, 64.0], [57.0, 64.0], 4), np.linspace([57.0, 66.0], [57.0, 120.0], 12)])
    ne = grid_to_ned(rc, WindowPose(0.0, 0.0, 0.0), spec)[None].astype(np.float32)
    params = PolicyParams(drone_radius_m=0.25)
    cut, valid = usable_proposals(ne, m, params)
    hidden = (grid[2] == 1) & (clearance_cells(grid[0].astype(bool)) * 0.05 <= params.hidden_side_m)
    assert hidden.any()
    hidden_clear_m = clearance_cells(hidden) * 0.05
    dense = polyline_points(cut[0].astype(np.float64), 0.025)
    pts = np.floor(ned_to_grid(dense, WindowPose(0.0, 0.0, 0.0), spec)).astype(int)
    pts = np.clip(pts, 0, 127)
    radius_m = params.drone_radius_m + params.margin_m
    assert hidden_clear_m[pts[:, 0], pts[:, 1]].min() >= radius_m - 0.025  # clear of the unseen side, or cut before
    assert (policy_clearance_m(m, 0.3) <= policy_clearance_m(m, 0.0)).all()  # it only ever adds obstacles
    assert valid[0] and np.allclose(cut[0, 0], ne[0, 0])  # still a way to go, from the drone


def test_a_path_past_a_door_frame_is_moved_to_the_middle_of_the_door_where_there_is_room():
    from common.grid_geometry import clearance_cells, polyline_points
    from groundstation.flight.policy import PolicyParams, usable_proposals

    spec = GridSpec(128, 128, 0.05)
    grid = np.zeros((4, 128, 128), np.uint8)
    grid[0, 44:48, :] = 1  # a wall 0.85 m ahead of the drone (row 64) ...
    grid[0, 44:48, 58:80] = 0  # ... with a 1.1 m door in it, its west frame 0.3 m west of the drone
    grid[1] = 1 - grid[0]
    m = LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)
    # shortest paths through the door, 0.31 m from its west frame (clear of the drone radius, barely) and 0.21 m
    # (too close: pushed clear first)
    for col in (64.0, 62.0):
        rc = np.linspace([64.0, col], [10.0, col], 12)
        ne = grid_to_ned(rc, WindowPose(0.0, 0.0, 0.0), spec)[None].astype(np.float32)
        params = PolicyParams(drone_radius_m=0.25)
        cut, valid = usable_proposals(ne, m, params)
        clear_m = clearance_cells(grid[0].astype(bool)) * 0.05
        pts = np.floor(ned_to_grid(polyline_points(cut[0].astype(np.float64), 0.025), WindowPose(0, 0, 0), spec))
        pts = np.clip(pts.astype(int), 0, 127)
        in_door = (pts[:, 0] >= 44) & (pts[:, 0] < 48)
        assert valid[0] and in_door.any()
        assert clear_m[pts[in_door, 0], pts[in_door, 1]].min() >= 0.45  # through the door's middle (0.55 m of room)
        assert np.allclose(cut[0, 0], ne[0, 0]) and cut[0, -1, 0] > 2.0  # from the drone, and on through the door


def test_with_a_goal_direction_a_room_it_keeps_circling_in_is_given_up_and_left_the_way_it_came():
    # a room whose only door is behind the drone, the goal beyond its far wall: the way towards the goal ends in
    # the room (bounded by its wall), the way out through the door turns back
    state = PolicyState(goal_heading_rad=0.0)
    for k in range(20):  # in through the door, 3 m behind
        m = free_map(-3.0 + 0.15 * k, 0.0, 0.0)
        rc, ne, scores = proposals(m, [STRAIGHT])
        choose(state, m, rc, ne, scores)
    picks = []
    for k in range(300):
        m = free_map(0.02 * (k % 5), 0.0, 0.0)  # hovering about one place, map after map
        rc, ne, scores = proposals(m, [_end_rc(10.0, 20.0), BACK])
        picks.append(choose(state, m, rc, ne, scores))
    assert picks[0] == 0  # towards the goal while the place is new
    assert picks[-1] == 1  # given up: out the way it came
    assert state.given_up_ne
    m = free_map(-2.0, 0.0, 0.0)  # back at the door, the room ahead again
    rc, ne, scores = proposals(m, [STRAIGHT, RIGHT])
    assert choose(state, m, rc, ne, scores) == 1  # the room given up costs more than a way off the goal's direction


def test_a_short_way_to_the_side_wall_of_a_wide_corridor_is_not_a_junction():
    # a 3 m wide corridor: its right wall 1.5 m east of the drone; a shortest path 1.4 m long ends 0.45 m from
    # that wall, 50 deg right of the heading: a 'right' that leads nowhere, not a junction's way
    m = free_map()
    m.grid[0, :, 62:] = 1
    m.grid[1, :, 62:] = 0
    rc, ne, scores = proposals(m, [STRAIGHT, _end_rc(50.0)])
    state = PolicyState(route=["straight", "left"])
    assert choose(state, m, rc, ne, scores) == 0
    assert state.route == ["straight", "left"]  # kept for the junction ahead
    # where the right wall has a gap beside the end of that way, it is an arm: the junction takes the choice
    m.grid[0, :24, 62:] = 0
    m.grid[1, :24, 62:] = 1
    assert choose(state, m, rc, ne, scores) == 0
    assert state.route == ["left"]


def test_a_way_into_an_arm_the_drone_has_passed_is_not_the_next_junction():
    # past a wide junction's left arm (its way ends 1.2 m behind the drone), the route's next choice 'left' is
    # kept for the junction ahead; an arm beside the drone (its way ending ahead of it, or a little behind) is one
    spec = GridSpec(128, 128, 0.05)
    grid = np.zeros((4, 128, 128), np.uint8)
    grid[1] = 1
    m = LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)

    def ways(*bearings_deg: float):
        rad = [math.radians(b) for b in bearings_deg]
        ends = [(64.0 - 48.0 * math.cos(b), 64.0 + 48.0 * math.sin(b)) for b in rad]
        rc = np.stack([np.linspace([64.0, 64.0], e, 8) for e in ends]).astype(np.float32)
        ne = np.stack([grid_to_ned(p, WindowPose(0.0, 0.0, 0.0), spec) for p in rc]).astype(np.float32)
        return rc, ne, np.full(len(ends), 0.5, np.float32)

    state = PolicyState(route=["left"])
    assert choose(state, m, *ways(0.0, -120.0)) == 0
    assert state.route == ["left"]
    assert choose(state, m, *ways(0.0, -105.0)) == 1  # 0.6 m behind: the arm beside the drone
    assert state.route == []


def test_in_a_junction_it_keeps_to_the_way_chosen_as_the_path_it_flies_slides_into_another_arm():
    # straight asked at a wide junction: map after map the path continuing the last one bends further left,
    # into the left arm, while a way 20 deg right of the heading goes on straight
    state = PolicyState(route=["straight"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, _end_rc(-10.0), _end_rc(20.0)])
    assert choose(state, m, rc, ne, scores) == 1 and state.route == []
    picks = []
    for k in range(1, 12):
        m = free_map(0.1 * k, 0.0, 0.0)
        rc, ne, _ = proposals(m, [_end_rc(-10.0 - 4.0 * k), _end_rc(20.0)])
        picks.append(choose(state, m, rc, ne, np.array([1.0, 0.0], np.float32)))
    assert picks[-1] == 1, picks  # straight on (the other way ends 54 deg left by now)
    # out of the junction (its cooldown past), the commitment holds again: a pillar's side is kept
    picks = []
    for k in range(12):
        m = free_map(6.0 + 0.1 * k, 0.0, 0.0)
        rc, ne, _ = proposals(m, [_end_rc(-25.0 - 5.0 * k), _end_rc(25.0)])
        picks.append(choose(state, m, rc, ne, np.array([1.0, 0.0], np.float32)))
    assert picks == [0] * 12, picks


def test_a_choice_taken_early_is_kept_while_the_drone_is_still_in_open_space_past_its_cooldown():
    # straight asked, the choice taken at the first sign of a junction; 5 m on (its cooldown past) the drone is
    # still among several ways (the junction itself: a left arm in view) and the path it flies slides right
    state = PolicyState(route=["straight"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    assert choose(state, m, rc, ne, scores) == 1 and state.route == []
    picks = []
    for k in range(10):
        m = free_map(5.0 + 0.1 * k, 0.0, 0.0)
        rc, ne, _ = proposals(m, [_end_rc(-70.0), _end_rc(10.0 + 4.0 * k), _end_rc(-15.0)])
        picks.append(choose(state, m, rc, ne, np.array([0.0, 1.0, 0.0], np.float32)))
    assert picks[-1] == 2, picks  # straight on, not 46 deg right with the sliding path
    # once the way on is the only one in view, the junction is over
    m = free_map(7.0, 0.0, 0.0)
    rc, ne, scores = proposals(m, [STRAIGHT])
    choose(state, m, rc, ne, scores)
    assert not state.in_junction


def test_the_junction_is_over_once_the_way_chosen_leads_nowhere():
    # left taken; the left arm turns out a dead end: with no proposal leading west the drone is no longer held to it
    state = PolicyState(route=["left"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    assert choose(state, m, rc, ne, scores) == 0 and state.in_junction
    m2 = free_map(0.0, -1.0, -math.pi / 2)
    rc, ne, scores = proposals(m2, [BACK])  # facing west: the only way is back east
    assert choose(state, m2, rc, ne, scores) == 0
    assert not state.in_junction


def test_the_clearance_a_caller_passes_is_the_one_the_opening_rule_uses():
    # the node and the lockstep loop compute the map's policy clearance once and pass it to both steps
    from groundstation.flight.policy import PolicyParams, policy_clearance_m, usable_proposals

    m = free_map()
    m.grid[0, :, 62:] = 1  # the wide corridor's right wall, a gap beside the end of the right way
    m.grid[1, :, 62:] = 0
    m.grid[0, :24, 62:] = 0
    m.grid[1, :24, 62:] = 1
    rc, ne, scores = proposals(m, [STRAIGHT, _end_rc(50.0)])
    params = PolicyParams()
    clearance = policy_clearance_m(m, params.hidden_side_m)
    cut, valid = usable_proposals(ne, m, params, clearance)
    state = PolicyState(route=["straight", "left"])
    assert choose(state, m, rc, cut, scores, params, valid, clearance) == 0 and state.route == ["left"]
    blocked = clearance.copy()
    blocked[:24, 40:] = 0.0  # the same map, its gap given as blocked: the right way opens onto nothing
    state = PolicyState(route=["straight", "left"])
    assert choose(state, m, rc, cut, scores, params, valid, blocked) == 0 and state.route == ["straight", "left"]


def _seen_strip_map(north: float = 0.0) -> LocalMap:
    """Take-off: the camera has seen a strip straight ahead (north), the rest of the window is unknown."""
    m = free_map(north)
    m.grid[1] = 0
    m.grid[2] = 1
    m.grid[1, :, 26:38] = 1
    m.grid[2, :, 26:38] = 0
    return m


def test_a_straight_choice_at_the_edge_of_the_seen_space_goes_back_to_the_route():
    # at take-off a way runs off into the unseen space beside the seen strip: a 'junction' that takes 'straight'
    state = PolicyState(route=["straight", "left"])
    m = _seen_strip_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    assert choose(state, m, rc, ne, scores) == 1
    assert state.route == ["left"]
    # 1 m on that way is still unseen: nothing decided yet
    m1 = _seen_strip_map(1.0)
    rc, ne, scores = proposals(m1, [STRAIGHT])
    choose(state, m1, rc, ne, scores)
    assert state.route == ["left"]
    # 1.5 m on it never came into seen space: no junction was there, 'straight' is the next junction's again
    m2 = _seen_strip_map(1.5)
    rc, ne, scores = proposals(m2, [STRAIGHT])
    choose(state, m2, rc, ne, scores)
    assert state.route == ["straight", "left"]
    assert state.decisions == []
    # and that junction is judged at once (no cooldown left from the phantom)
    m3 = free_map(2.5)
    rc, ne, scores = proposals(m3, [LEFT, STRAIGHT, RIGHT])
    assert choose(state, m3, rc, ne, scores) == 1
    assert state.route == ["left"]


def test_a_straight_choice_past_a_seen_side_way_or_a_turn_at_the_edge_is_kept():
    # the side way runs through seen free space: a real junction, the choice stands
    state = PolicyState(route=["straight", "left"])
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    choose(state, m, rc, ne, scores)
    m2 = free_map(2.0)
    rc, ne, scores = proposals(m2, [STRAIGHT])
    choose(state, m2, rc, ne, scores)
    assert state.route == ["left"] and [d.choice for d in state.decisions] == ["straight"]
    # a turn is never given back, whatever the ways it left (the drone has flown it)
    state = PolicyState(route=["left", "right"])
    m = _seen_strip_map()
    m.grid[1, 26:38, :] = 1
    m.grid[2, 26:38, :] = 0
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT])
    assert choose(state, m, rc, ne, scores) == 0
    m2 = free_map(0.0, -2.0, -math.pi / 2)
    m2.grid[1] = 0
    m2.grid[2] = 1
    rc, ne, scores = proposals(m2, [STRAIGHT])
    choose(state, m2, rc, ne, scores)
    assert state.route == ["right"] and [d.choice for d in state.decisions] == ["left"]


def _pocket_map() -> LocalMap:
    """Seen all round, a wall 1.4 m ahead (north): a goal in a room's corner, where no proposal leads."""
    m = free_map()
    m.grid[0, :4, :] = 1
    m.grid[1, :4, :] = 0
    return m


def _pointed(distance_m: float) -> PolicyState:
    state = PolicyState()
    state.point(0.0, distance_m)  # the goal straight ahead (north), this far
    return state


def test_a_goal_in_plain_view_in_a_seen_pocket_no_proposal_leads_into_is_flown_to_straight():
    m = _pocket_map()
    rc, ne, scores = proposals(m, [LEFT, RIGHT, BACK])
    state = _pointed(0.9)
    chosen = choose(state, m, rc, ne, scores)
    assert state.goal_ne == (0.9, 0.0)  # placed from the drone's position at the first map
    assert chosen == 2  # the proposal most off the goal's direction gave way to the goal's
    way = ne[chosen]
    assert np.allclose(way[:, 1], 0.0, atol=1e-5) and np.all(np.diff(way[:, 0]) > 0)  # straight north, from the drone
    assert 0.9 <= way[-1, 0] <= 1.425 - 0.25  # to the goal and on, short of the wall by the radius and margin
    assert scores[chosen] == 0.0


def test_the_goal_way_is_offered_only_to_a_known_goal_in_plain_view():
    def offered(m: LocalMap, state: PolicyState) -> bool:
        rc, ne, scores = proposals(m, [LEFT, RIGHT, BACK])
        choose(state, m, rc, ne, scores)
        return not np.allclose(ne, proposals(m, [LEFT, RIGHT, BACK])[1])

    assert offered(_pocket_map(), _pointed(0.9))
    assert not offered(_pocket_map(), _pointed(0.0))  # the distance not known
    assert not offered(_pocket_map(), _pointed(2.0))  # behind the pocket's wall
    assert not offered(free_map(), _pointed(3.5))  # further than goal_way_max_m: the proposals' business
    unseen = free_map()
    unseen.grid[1, :24, :] = 0
    unseen.grid[2, :24, :] = 1  # unknown from 0.4 m ahead
    assert not offered(unseen, _pointed(0.9))
    assert not offered(_pocket_map(), PolicyState())  # exploring: no goal
    state = _pointed(0.9)
    state.point(math.pi / 2, 0.0)  # pointed again, without a distance: the old goal is forgotten
    assert state.goal_ne is None and not offered(_pocket_map(), state)
