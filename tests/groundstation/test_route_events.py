import math

from groundstation.flight.policy import Decision, PolicyState, choose
from groundstation.flight.route_events import RouteSnapshot, route_events
from tests.groundstation.test_policy import BACK, LEFT, RIGHT, STRAIGHT, fly_into_a_dead_end, free_map, proposals


def test_a_junction_taken_is_one_line_with_its_place_and_heading():
    m = free_map()
    rc, ne, scores = proposals(m, [LEFT, STRAIGHT, RIGHT])
    state = PolicyState(route=["left", "right"])
    before = RouteSnapshot.of(state)
    choose(state, m, rc, ne, scores)
    assert route_events(before, state, m) == ["junction at (0.0, 0.0) N/E: took left, heading -90 deg"]


def test_nothing_changed_is_no_line_and_exploring_drift_is_not_an_event():
    m = free_map()
    rc, ne, scores = proposals(m, [STRAIGHT])
    state = PolicyState(route=["left"])
    choose(state, m, rc, ne, scores)  # a corridor: no junction, no bend
    before = RouteSnapshot.of(state)
    choose(state, m, rc, ne, scores)
    assert route_events(before, state, m) == []
    exploring = PolicyState()
    exploring.desired_yaw_rad = 0.0
    before = RouteSnapshot.of(exploring)
    exploring.desired_yaw_rad = 0.4  # the heading drifting with the ways chosen
    assert route_events(before, exploring, m) == []


def test_a_bend_and_a_choice_given_back_are_logged():
    m = free_map(2.0, 1.0)
    state = PolicyState(route=["left"], desired_yaw_rad=0.0)
    before = RouteSnapshot.of(state)
    state.desired_yaw_rad = math.pi / 2  # a bend to the right, no route choice used
    assert route_events(before, state, m) == [
        "at (2.0, 1.0) N/E: heading turned +90 deg to 90 deg (no route choice used)"
    ]
    state = PolicyState(route=["left"], desired_yaw_rad=0.0)
    state.decisions.append(Decision("straight", 0.5, 0.0, 0.0))
    before = RouteSnapshot.of(state)
    state.decisions.pop()
    state.route.insert(0, "straight")  # what the phantom re-check does
    assert route_events(before, state, m) == [
        "at (2.0, 1.0) N/E: 'straight' given back (that junction was none), route ['straight', 'left']"
    ]


def test_backing_out_of_a_dead_end_is_logged_once_with_the_new_heading():
    state = PolicyState()
    m, rc, ne, scores = fly_into_a_dead_end(state)
    lines = []
    for _ in range(22):
        before = RouteSnapshot.of(state)
        choose(state, m, rc, ne.copy(), scores)
        lines += route_events(before, state, m)
    assert lines == ["at (3.0, 0.0) N/E: no way on for 20 maps: backing out, heading 180 deg"]


def test_a_way_back_taken_in_route_mode_is_logged_when_it_begins():
    m = free_map()
    state = PolicyState(route=["left"], desired_yaw_rad=0.0)
    rc, ne, scores = proposals(m, [BACK])  # the only way: behind the drone
    before = RouteSnapshot.of(state)
    assert choose(state, m, rc, ne, scores) == 0
    assert route_events(before, state, m) == [
        "at (0.0, 0.0) N/E: the way chosen leads back (no valid way on), heading 0 deg"
    ]
    before = RouteSnapshot.of(state)
    choose(state, m, rc, ne, scores)
    assert route_events(before, state, m) == []  # once, when it begins


def test_a_bend_after_a_few_maps_without_a_way_is_a_bend_not_a_retreat():
    m = free_map()
    state = PolicyState(route=["left"], desired_yaw_rad=0.0)
    state.stuck = 3  # a narrow way blocked for a moment
    before = RouteSnapshot.of(state)
    state.stuck, state.desired_yaw_rad = 0, math.pi / 2  # then a valid map, and the corridor bends right
    assert route_events(before, state, m) == [
        "at (0.0, 0.0) N/E: heading turned +90 deg to 90 deg (no route choice used)"
    ]
    state = PolicyState(route=["left"], desired_yaw_rad=0.0)
    state.stuck = 25  # stuck past stuck_maps where the flown path was too short to back out along
    before = RouteSnapshot.of(state)
    state.stuck, state.desired_yaw_rad = 0, math.pi / 2
    assert route_events(before, state, m) == [
        "at (0.0, 0.0) N/E: heading turned +90 deg to 90 deg (no route choice used)"
    ]
