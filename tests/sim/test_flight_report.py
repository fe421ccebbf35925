import numpy as np

from common.messages import Header, VehicleState
from sim.flight_report import (
    FlightLog,
    goal_gate,
    junction_decisions,
    mission_goal_ne,
    score_flight,
    write_picture,
)
from sim.world_gen import generate_world


def fly_along(points_ne: np.ndarray, height_m: float = 1.0, step_m: float = 0.05, gate=None) -> FlightLog:
    log = FlightLog(gate=gate)
    t = 0
    for a, b in zip(points_ne[:-1], points_ne[1:], strict=True):
        n = max(1, int(np.linalg.norm(b - a) / step_m))
        for k in range(n):
            p = a + (b - a) * k / n
            log.on_state(
                VehicleState(
                    Header("drone1", t, t * 50_000_000),
                    np.array([p[0], p[1], -height_m]),
                    np.zeros(3),
                    np.array([1.0, 0, 0, 0]),
                )
            )
            t += 1
    return log


def mission_goal_line(world):
    return np.concatenate([world.centerline_ne[:-1], mission_goal_ne(world)[None]])


def test_mission_goal_stops_short_of_the_end_wall():
    world = generate_world("maze", seed=1, route=["left", "right"], width_range_m=(1.6, 2.0))
    goal = mission_goal_ne(world)
    assert abs(np.linalg.norm(goal - world.centerline_ne[-1]) - 2.0) < 1e-9


def test_centreline_flight_takes_the_asked_exits_without_collision(tmp_path):
    world = generate_world("maze", seed=1, route=["left", "right"], width_range_m=(1.6, 2.0))
    log = fly_along(mission_goal_line(world))
    report = score_flight(world, log, 0.15, 1.0)
    assert report["collisions"] == 0
    assert report["min_clearance_m"] >= 0.7
    assert report["distance_m"] > 5
    assert report["mean_speed_m_s"] > 0.9  # 5 cm per 50 ms
    decisions = junction_decisions(world, log)
    assert [d["taken"] for d in decisions] == [d["asked"] for d in decisions] == ["left", "right"]
    write_picture(world, log, tmp_path / "r.png", 1.0)
    assert (tmp_path / "r.png").stat().st_size > 10_000


def test_flight_into_a_wall_is_a_collision_and_a_wrong_turn_is_reported():
    world = generate_world("corridor_T", seed=2, route=["left"], width_range_m=(1.6, 1.6))
    j = world.junctions[0]
    centre = np.array([j.north_m, j.east_m])
    start = world.centerline_ne[0]
    # arrive, then turn the other way (right of the arrival heading) and keep going into the wall
    right = np.array([np.cos(j.heading_in_rad + np.pi / 2), np.sin(j.heading_in_rad + np.pi / 2)])
    log = fly_along(np.array([start, centre, centre + 6.0 * right]))
    decisions = junction_decisions(world, log)
    assert decisions[0]["asked"] == "left"
    assert decisions[0]["taken"] != "left"
    if "right" not in j.exits:  # a left/straight T: the right turn ends in the wall
        assert score_flight(world, log, 0.15, 1.0)["collisions"] >= 1


def test_never_reached():
    world = generate_world("corridor_L", seed=0)
    log = fly_along(world.centerline_ne[:1].repeat(2, axis=0) + [[0, 0], [0.1, 0]])
    assert junction_decisions(world, log)[0]["taken"] == "not reached"


def _arm(j, choice):
    from sim.world_gen import _TURN

    h = j.heading_in_rad + _TURN[choice]
    return np.array([np.cos(h), np.sin(h)])


def _wide_x(seed=5):
    return generate_world("corridor_X", seed=seed, route=["left"], width_range_m=(3.6, 4.0), segment_range_m=(6, 7))


def test_wide_junction_cut_corner_is_reached_and_judged_by_its_exit():
    world = _wide_x()
    j = world.junctions[0]
    centre = np.array([j.north_m, j.east_m])
    ahead = _arm(j, "straight")
    for choice in ("left", "right", "straight"):
        arm = _arm(j, choice)
        # swing through the junction 1.5 m off its centre (cutting the corner), then along the exit arm
        cut = centre - 1.5 * ahead + 1.2 * arm if choice != "straight" else centre + 1.4 * _arm(j, "left")
        log = fly_along(np.array([world.centerline_ne[0], centre - 3.0 * ahead, cut, centre + 5.0 * arm]))
        decision = junction_decisions(world, log)[0]
        assert decision["taken"] == choice, (choice, decision)


def test_wide_exit_entered_past_the_centre_is_judged_a_turn_not_straight():
    # a narrow corridor opening onto a wide one: the drone goes 1.6 m past the centre before turning right
    world = generate_world("maze", seed=3, route=["right"], width_range_m=(1.0, 4.0), segment_range_m=(6, 7))
    j = world.junctions[0]
    centre = np.array([j.north_m, j.east_m])
    ahead, right = _arm(j, "straight"), _arm(j, "right")
    log = fly_along(np.array([world.centerline_ne[0], centre + 1.6 * ahead, centre + 1.6 * ahead + 5.0 * right]))
    assert junction_decisions(world, log)[0]["taken"] == "right"
    # and the same swing that ends up going straight on is judged straight, not right
    log = fly_along(np.array([world.centerline_ne[0], centre + 0.8 * right, centre + 0.8 * right + 5.0 * ahead]))
    assert junction_decisions(world, log)[0]["taken"] in ("straight", "not left")


def test_a_mission_that_ends_soon_after_the_turn_is_judged_by_where_it_ended():
    world = generate_world("corridor_L", seed=1, route=["right"], width_range_m=(2.0, 2.0), segment_range_m=(4, 4))
    j = world.junctions[0]
    centre = np.array([j.north_m, j.east_m])
    log = fly_along(np.array([world.centerline_ne[0], centre, centre + 1.3 * _arm(j, "right")]))
    assert junction_decisions(world, log)[0]["taken"] == "right"
    log = fly_along(np.array([world.centerline_ne[0], centre, centre + 1.3 * _arm(j, "left")]))
    assert junction_decisions(world, log)[0]["taken"] == "left"  # a wrong turn, judged as the turn it was
    log = fly_along(np.array([world.centerline_ne[0], centre + 0.2 * _arm(j, "right")]))
    assert junction_decisions(world, log)[0]["taken"] == "not left"


def test_a_wide_turn_whose_goal_line_lies_within_the_junction_is_judged_by_where_the_mission_ended():
    # corridor_L seed 5: a 3.4 m wide L whose goal line is 1.8 m past the corner, inside the junction's reach
    world = generate_world("corridor_L", seed=5)
    j = world.junctions[0]
    centre, ahead, right = np.array([j.north_m, j.east_m]), _arm(j, "straight"), _arm(j, "right")
    track = np.array([world.centerline_ne[0], centre - 1.2 * ahead + 0.9 * right, centre - 0.35 * ahead + 1.5 * right])
    log = fly_along(track)
    assert junction_decisions(world, log)[0]["taken"] == "not left"  # still in the junction, no goal reached
    log.reached_gate = True  # the mission ended there, across its goal line
    assert junction_decisions(world, log)[0]["taken"] == "right"
    wrong = fly_along(np.array([world.centerline_ne[0], centre - 1.2 * ahead, centre - 0.35 * ahead - 1.5 * right]))
    wrong.reached_gate = True
    assert junction_decisions(world, wrong)[0]["taken"] == "left"


def test_a_goal_line_crossed_while_still_nearing_the_centre_is_the_exit_taken():
    # corridor_L seed 5 flown in lockstep at 120 ms: the drone hugged the inside of the 3.4 m corner and crossed
    # the goal line with every point of its track nearer the centre than the one before
    world = generate_world("corridor_L", seed=5)
    j = world.junctions[0]
    centre, ahead, right = np.array([j.north_m, j.east_m]), _arm(j, "straight"), _arm(j, "right")
    gate = goal_gate(world)
    track = np.array([world.centerline_ne[0], centre - 4.5 * ahead + 1.2 * right, centre - 0.25 * ahead + 1.4 * right])
    log = fly_along(track, gate=gate)
    d = np.linalg.norm(log.track()[:, :2] - centre, axis=1)
    assert np.all(np.diff(d) <= 1e-9)  # never once further from the centre
    assert junction_decisions(world, log)[0]["taken"] == "not left"  # not across the goal line: undecided
    log.reached_gate = True
    assert junction_decisions(world, log)[0]["taken"] == "right"
    log.gate = None  # no goal line to judge by
    assert junction_decisions(world, log)[0]["taken"] == "not left"
    # the same corner, the goal line crossed 4 cm past the closest approach (corridor_L-5 at 120 ms, a later flight:
    # 4.9 cm), before the track was on its way out
    turned = centre - 0.3 * ahead + 1.43 * right
    past = fly_along(np.concatenate([track, [turned, turned]]), gate=gate)  # fly_along logs each segment's start
    d = np.linalg.norm(past.track()[:, :2] - centre, axis=1)
    assert past.reached_gate and 0.0 < d[-1] - d.min() < 0.05
    assert junction_decisions(world, past)[0]["taken"] == "right"
    past.gate = None
    assert junction_decisions(world, past)[0]["taken"] == "not left"


def test_turn_is_judged_in_the_route_frame_when_the_drone_comes_back_from_a_wrong_arm():
    world = _wide_x(seed=6)
    j = world.junctions[0]
    centre = np.array([j.north_m, j.east_m])
    ahead, left = _arm(j, "straight"), _arm(j, "left")
    # wrong first: straight on 5 m, back through the junction and out along the left arm (the asked exit)
    log = fly_along(np.array([world.centerline_ne[0], centre + 5.0 * ahead, centre, centre + 5.0 * left]))
    assert junction_decisions(world, log)[0]["taken"] == "straight"  # the first exit counts
    log = fly_along(np.array([world.centerline_ne[0], centre, centre + 5.0 * left]))
    assert junction_decisions(world, log)[0]["taken"] == "left"


def test_route_length_runs_from_the_start_to_the_mission_goal():
    from sim.flight_report import route_length_m

    world = generate_world("dead_end", seed=2)
    line = world.centerline_ne
    expected = float(np.linalg.norm(line[1] - line[0])) + float(np.linalg.norm(mission_goal_ne(world) - line[1]))
    assert abs(route_length_m(world) - expected) < 1e-9


def test_close_wide_junctions_flown_with_cut_corners_are_judged_by_their_exits():
    # maze seeds whose wide junctions are close together: the reach of one starts in the arriving arm
    for seed in (0, 1):
        world = generate_world("maze", seed=seed)
        line = mission_goal_line(world)
        pts = [line[0]]
        for a, b, c in zip(line[:-2], line[1:-1], line[2:], strict=True):
            pts += [b - (b - a) / np.linalg.norm(b - a), b + (c - b) / np.linalg.norm(c - b)]  # 1 m corner cuts
        pts.append(line[-1])
        decisions = junction_decisions(world, fly_along(np.array(pts)))
        assert [d["taken"] for d in decisions] == world.route, (seed, decisions)


def test_the_end_of_the_route_is_reached_across_the_way_not_only_at_its_centre_point():
    # a straight 2.4 m wide dead end; the goal is on the centre-line
    world = generate_world("dead_end", seed=0, width_range_m=(2.4, 2.4))
    gate = goal_gate(world)
    goal = mission_goal_ne(world)
    assert 2.0 <= float(np.linalg.norm(gate.a_ne - gate.b_ne)) <= 2.0 + 1e-6  # 1 m each side, inside the walls
    start = np.array([world.start.north_m, world.start.east_m])
    # 0.7 m beside the centre-line: outside the 0.5 m disc, but across the end of the route
    beside = np.array([[start[0], 0.7], [goal[0] + 0.3, 0.7]])
    assert fly_along(beside, gate=gate).reached_gate
    # short of the line, or 1.1 m beside it (beyond the gate's half width): not reached
    assert not fly_along(np.array([[start[0], 0.0], [goal[0] - 0.6, 0.0]]), gate=gate).reached_gate
    assert not fly_along(np.array([[start[0], 1.1], [goal[0] + 0.3, 1.1]]), gate=gate).reached_gate


def test_the_goal_line_stops_at_the_walls():
    world = generate_world("dead_end", seed=0, width_range_m=(1.0, 1.0))
    gate = goal_gate(world)
    assert float(np.linalg.norm(gate.a_ne - gate.b_ne)) < 1.0  # the corridor's width, not 2 m through its walls
