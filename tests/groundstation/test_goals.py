"""Goal detection on hand-made scenes with a known number of choices."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.datagen.goals import GoalParams, _split_by_bearing, detect_goals
from groundstation.flight import geodesic as geo
from groundstation.flight.geodesic import bearing_rad

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import datagen_shapes as shapes  # noqa: E402

START = (64.0, 64.0)


class TestDetectGoals:
    def test_dead_end_has_no_way_on(self) -> None:
        assert len(detect_goals(shapes.dead_end())) <= 1
        assert len(detect_goals(shapes.dead_end())) == 0  # the way back is on the track, so not a choice

    def test_corridor_one(self) -> None:
        goals = detect_goals(shapes.corridor())
        assert len(goals) == 1
        assert goals[0, 0] < 10  # ahead, at the far edge
        assert abs(goals[0, 1] - 64) < 3  # in the middle of the corridor

    def test_corridor_into_unknown_goal_at_frontier(self) -> None:
        goals = detect_goals(shapes.corridor_into_unknown())
        assert len(goals) == 1
        assert 20 <= goals[0, 0] <= 24  # two cells off the unknown, which starts at row 20 (exclusive)

    def test_t_junction_two(self) -> None:
        goals = detect_goals(shapes.t_junction())
        assert len(goals) == 2
        assert goals[0, 1] < 10 and goals[1, 1] > 118  # left then right (sorted by bearing)

    def test_x_junction_three(self) -> None:
        goals = detect_goals(shapes.x_junction())
        assert len(goals) == 3
        b = np.degrees(bearing_rad(goals, START))
        assert np.all(np.diff(b) > 0)
        assert b[0] < -45 and abs(b[1]) < 10 and b[2] > 45  # left, straight, right

    def test_open_room_several(self) -> None:
        goals = detect_goals(shapes.open_room())
        assert 3 <= len(goals) <= 8
        b = bearing_rad(goals, START)
        gaps = np.diff(np.sort(b))
        assert gaps.min() > math.radians(20)  # distinct headings, not one exit twice

    def test_goals_are_reachable_and_far_enough(self) -> None:
        for make in (shapes.corridor, shapes.t_junction, shapes.x_junction, shapes.open_room):
            grid = make()
            trav = geo.scene_traversable(grid, START)
            dist, _ = geo.geodesic_field(trav, START)
            for r, c in detect_goals(grid):
                assert np.isfinite(dist[int(r), int(c)])
                assert dist[int(r), int(c)] >= GoalParams().min_goal_dist_cells

    def test_without_track_the_way_back_counts(self) -> None:
        grid = shapes.corridor()
        grid[3] = 0
        assert len(detect_goals(grid)) == 2

    def test_max_goals_caps(self) -> None:
        assert len(detect_goals(shapes.open_room(), params=GoalParams(max_goals=2))) == 2

    def test_deterministic(self) -> None:
        a = detect_goals(shapes.open_room())
        b = detect_goals(shapes.open_room().copy())
        np.testing.assert_array_equal(a, b)

    def test_bad_grid_raises(self) -> None:
        with pytest.raises(geo.GridPathError):
            detect_goals(np.zeros((3, 128, 128), np.uint8))
        with pytest.raises(geo.GridPathError):
            detect_goals(np.full((4, 16, 16), 7, np.uint8))

    def test_drone_inside_a_wall_raises_nothing_silently(self) -> None:
        grid = shapes.corridor()
        with pytest.raises(geo.GridPathError):
            detect_goals(grid, start_rc=(200.0, 5.0))


class TestSplitByBearing:
    def test_narrow_cluster_single_sector(self) -> None:
        assert set(_split_by_bearing(np.radians([10.0, 12.0, 20.0]), math.radians(60))) == {0}

    def test_wide_cluster_split_into_sectors(self) -> None:
        b = np.radians(np.linspace(-150, 150, 61))
        sectors = _split_by_bearing(b, math.radians(60))
        assert len(set(sectors.tolist())) == 5
        for s in set(sectors.tolist()):
            span = np.ptp(b[sectors == s])
            assert span <= math.radians(60) + 1e-9

    def test_wraps_around_behind(self) -> None:
        b = np.radians([170.0, 175.0, -175.0, -170.0])  # 20 degrees across +-180
        assert set(_split_by_bearing(b, math.radians(60))) == {0}
