import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from common.messages import Header, LocalMap
from common.plan_check import check_bounds, check_plan, disc_offsets, known_free_length_m, open_unknown


def free_map(rows=64, cols=64, res=0.05) -> LocalMap:
    grid = np.zeros((4, rows, cols), np.uint8)
    grid[1] = 1
    return LocalMap(Header("drone1", 1, 0), grid, res, 0.0, 0.0, 0.0, -1.0)


def with_wall(m: LocalMap, rows: slice, cols: slice) -> LocalMap:
    m.grid[0, rows, cols] = 1
    m.grid[1, rows, cols] = 0
    return m


HOME = np.zeros(2)


class TestCheckPlan:
    def test_free_straight_plan_ok(self):
        plan = np.array([[0.0, 0.0], [1.0, 0.0], [1.5, 0.0]])
        assert check_plan(plan, free_map(), 0.2, HOME, 50.0).ok

    def test_plan_through_wall_refused(self):
        # facing north: a wall 1 m ahead (row 12 = 32 - 1.0/0.05 ... rows 10..13), across the window
        m = with_wall(free_map(), slice(10, 13), slice(0, 64))
        verdict = check_plan(np.array([[0.0, 0.0], [1.5, 0.0]]), m, 0.2, HOME, 50.0)
        assert not verdict.ok and "obstacle" in verdict.reason

    def test_plan_grazing_wall_refused_by_radius(self):
        # wall column 4 cells (0.2 m) right of the path: within 0.2 m + half a cell
        m = with_wall(free_map(), slice(0, 64), slice(35, 36))
        assert not check_plan(np.array([[0.0, 0.0], [1.0, 0.0]]), m, 0.2, HOME, 50.0).ok
        m = with_wall(free_map(), slice(0, 64), slice(40, 41))  # 0.4 m away: fine
        assert check_plan(np.array([[0.0, 0.0], [1.0, 0.0]]), m, 0.2, HOME, 50.0).ok

    def test_geofence(self):
        assert "geofence" in check_plan(np.array([[0.0, 0.0], [1.0, 0.0]]), free_map(), 0.2, HOME, 0.5).reason

    @pytest.mark.parametrize("plan", [np.zeros((1, 2)), np.zeros((3, 3)), np.array([[0.0, 0.0], [np.nan, 1.0]])])
    def test_malformed(self, plan):
        assert not check_plan(plan, free_map(), 0.2, HOME, 50.0).ok

    def test_the_bounds_alone_are_the_plan_check_without_the_map(self):
        through_wall = np.array([[0.0, 0.0], [1.5, 0.0]])
        m = with_wall(free_map(), slice(10, 13), slice(0, 64))
        assert check_bounds(through_wall, HOME, 50.0).ok and not check_plan(through_wall, m, 0.2, HOME, 50.0).ok
        for plan, code in ((np.zeros((1, 2)), "shape"), (np.array([[0.0, 0.0], [math.inf, 1.0]]), "not_finite")):
            assert check_bounds(plan, HOME, 50.0).code == code == check_plan(plan, free_map(), 0.2, HOME, 50.0).code
        assert check_bounds(through_wall, HOME, 1.0).code == "geofence"

    def test_rotated_window(self):
        # window facing east: the wall 1 m ahead in the window is 1 m east in NED
        m = with_wall(free_map(), slice(10, 13), slice(0, 64))
        m.window_yaw_rad = math.pi / 2
        assert not check_plan(np.array([[0.0, 0.0], [0.0, 1.5]]), m, 0.2, HOME, 50.0).ok
        assert check_plan(np.array([[0.0, 0.0], [1.2, 0.0]]), m, 0.2, HOME, 50.0).ok


class TestEscape:
    """A plan that starts within the drone radius may lead away from the obstacle, and only away."""

    def wall_map(self) -> LocalMap:
        # a wall along column 35 (east 0.15-0.2 m of the window centre at column 32): the start is within 0.2 m
        return with_wall(free_map(), slice(0, 64), slice(35, 36))

    def test_away_from_the_wall_ok(self):
        assert check_plan(np.array([[0.0, 0.0], [0.0, -1.0]]), self.wall_map(), 0.2, HOME, 50.0).ok

    def test_diagonally_away_ok(self):
        assert check_plan(np.array([[0.0, 0.0], [0.8, -0.8]]), self.wall_map(), 0.2, HOME, 50.0).ok

    def test_along_the_wall_refused(self):
        verdict = check_plan(np.array([[0.0, 0.0], [1.0, 0.0]]), self.wall_map(), 0.2, HOME, 50.0)
        assert not verdict.ok and "0.00 m along" in verdict.reason

    def test_towards_the_wall_refused(self):
        assert not check_plan(np.array([[0.0, 0.0], [0.0, 0.1]]), self.wall_map(), 0.2, HOME, 50.0).ok

    def test_away_then_back_refused(self):
        plan = np.array([[0.0, 0.0], [0.0, -0.5], [1.0, -0.5], [1.0, 0.05]])
        assert not check_plan(plan, self.wall_map(), 0.2, HOME, 50.0).ok

    def test_too_slowly_away_refused(self):
        # leaves the radius only after more than ESCAPE_M of running along the wall
        plan = np.array([[0.0, 0.0], [1.5, -0.1]])
        assert not check_plan(plan, self.wall_map(), 0.2, HOME, 50.0).ok

    def test_no_step_closer_even_by_a_fraction_of_a_cell(self):
        # a post 0.2 m north, 0.1 m east of the drone's cell (0.22 m, inside the 0.2 m radius + half a cell); the
        # cell east of it is 0.02 m nearer: plans from each new spot could otherwise creep up to the post
        m = free_map()
        m.grid[0, 28, 34], m.grid[1, 28, 34] = 1, 0
        start = np.array([-0.025, 0.025])  # the middle of the drone's cell
        assert check_plan(np.array([start, [-0.5, -0.3]]), m, 0.2, HOME, 50.0).ok  # straight away
        assert not check_plan(np.array([start, [-0.025, 0.075], [-0.5, -0.3]]), m, 0.2, HOME, 50.0).ok


def with_unknown(m: LocalMap, rows: slice, cols: slice) -> LocalMap:
    m.grid[1, rows, cols] = 0
    m.grid[2, rows, cols] = 1
    return m


NORTH_1_5 = np.array([[0.0, 0.0], [1.5, 0.0]])  # the drone at the window's centre (row 32), facing north


class TestKnownFreeLength:
    # cell (11, 33) is centred 1.025 m north, 0.075 m east of the drone: 0.075 m beside the way north
    def test_an_unseen_cell_beside_the_way_ends_it_where_the_airframe_would_sweep_it(self):
        m = with_unknown(free_map(), slice(11, 12), slice(33, 34))
        assert known_free_length_m(NORTH_1_5, m) == pytest.approx(1.5)  # the centre line alone never meets it
        length = known_free_length_m(NORTH_1_5, m, radius_m=0.15)
        reaches_m = 1.025 - math.sqrt(0.15**2 - 0.075**2)  # where the airframe's edge first reaches the cell's centre
        assert reaches_m - 0.05 < length < reaches_m + 0.03

    def test_unknown_beyond_the_airframe_or_at_a_walls_side_does_not_end_it(self):
        far = with_unknown(free_map(), slice(11, 12), slice(36, 37))  # 0.225 m beside the way
        assert known_free_length_m(NORTH_1_5, far, radius_m=0.15) == pytest.approx(1.5)
        # the unseen side of a seen obstacle is that obstacle's: its clearance judges it (check_plan)
        wall = with_wall(with_unknown(free_map(), slice(11, 12), slice(33, 34)), slice(11, 12), slice(34, 35))
        assert known_free_length_m(NORTH_1_5, wall, radius_m=0.15) == pytest.approx(1.5)
        assert not open_unknown(wall).any()

    def test_the_airframes_own_place_is_not_judged(self):
        m = with_unknown(free_map(), slice(31, 33), slice(31, 34))  # the drone's own cells, never seen
        assert known_free_length_m(NORTH_1_5, m, skip_m=0.0) < 0.05  # the centre line alone: its own cell
        # with the airframe: the cells it is in are where it is; the way on is judged from there
        assert known_free_length_m(NORTH_1_5, m, skip_m=0.0, radius_m=0.15) == pytest.approx(1.5)
        ahead = with_unknown(free_map(), slice(28, 29), slice(33, 34))  # 0.175 m on, 0.075 m beside: not its own
        assert known_free_length_m(NORTH_1_5, ahead, skip_m=0.0, radius_m=0.15) < 0.1

    def test_open_unknown_leaves_out_a_walls_side_by_the_callers_clearance(self):
        m = with_unknown(free_map(), slice(11, 12), slice(33, 34))
        assert open_unknown(m).sum() == 1 and not open_unknown(free_map()).any()
        near_a_wall = np.full((64, 64), 0.1)  # the caller's clearance grid is the one read
        assert not open_unknown(m, near_a_wall).any()
        assert known_free_length_m(NORTH_1_5, m, radius_m=0.15, clearance_m=near_a_wall) == pytest.approx(1.5)

    def test_disc_offsets_are_the_cells_whose_centres_are_closer_than_the_radius(self):
        assert len(disc_offsets(1.0)) == 1 and len(disc_offsets(1.01)) == 5 and len(disc_offsets(1.5)) == 9
        assert len(disc_offsets(3.0)) == 25 and (np.hypot(*disc_offsets(3.0).T) < 3.0).all()

    def test_unknown_at_the_windows_edge_is_judged_inside_it_only(self):
        m = with_unknown(free_map(), slice(0, 1), slice(0, 64))  # the far edge row unseen
        edge = np.array([[0.0, 0.0], [1.55, 0.0]])  # ends in row 1, beside it
        assert known_free_length_m(edge, m, radius_m=0.15) < 1.55 - 0.05


@settings(max_examples=60, deadline=None)
@example(cells=[(32, 32, 0)], ends=[(-1.0, 0.0), (0.0, 0.0)])  # back to the start, whose cell is not free
@example(cells=[(29, 37, 0)], ends=[(0.0, 0.125), (1.0, 1.0)])  # an occupied cell in the airframe's own place
@given(
    cells=st.lists(st.tuples(st.integers(0, 63), st.integers(0, 63), st.sampled_from((0, 2))), max_size=40),
    ends=st.lists(st.tuples(st.floats(-1.6, 1.6), st.floats(-1.6, 1.6)), min_size=1, max_size=4),
)
def test_a_wider_airframe_never_flies_farther(cells, ends):
    m = free_map()
    for r, c, channel in cells:  # occupied (0) or unknown (2) cells
        if channel == 2 and (r - 32) ** 2 + (c - 32) ** 2 < 6**2:
            continue  # inside the widest airframe's own place (0.3 m round the drone's cell), which is not judged
        m.grid[:3, r, c] = 0
        m.grid[channel, r, c] = 1
    path = np.array([(0.0, 0.0), *ends])
    lengths = [known_free_length_m(path, m, radius_m=r) for r in (0.0, 0.1, 0.15, 0.3)]
    assert (np.diff(lengths) <= 0).all()


def test_an_unseen_cell_in_a_wider_airframes_own_place_is_where_that_airframe_is():
    # 0.24 m from the drone: beside the way west for a 0.15 m airframe, inside a 0.3 m one (which the drone is in)
    m = with_unknown(free_map(), slice(30, 31), slice(27, 28))
    west = np.array([[0.0, 0.0], [0.0, -1.0]])
    assert known_free_length_m(west, m, radius_m=0.15) < 0.4
    assert known_free_length_m(west, m, radius_m=0.3) == pytest.approx(1.0)
