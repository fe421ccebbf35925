"""OMPL RRT*, Informed-RRT*, BIT* on grids, in this process and in worker processes."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from groundstation.datagen.ompl_planners import PLANNERS, PlannerError, PlannerPool, PlanRequest, plan
from groundstation.flight import geodesic as geo


def wall_grid() -> np.ndarray:
    free = np.ones((64, 64), bool)
    free[10:54, 30:34] = False  # a wall between start and goal: the straight line is blocked
    return free


START, GOAL = (32.0, 10.0), (32.0, 54.0)


class TestPlan:
    @pytest.mark.parametrize("planner", sorted(PLANNERS))
    def test_collision_free_start_to_goal(self, planner: str) -> None:
        free = wall_grid()
        path = plan(free, START, GOAL, planner=planner, time_limit_s=0.3)
        assert path is not None
        np.testing.assert_array_equal(path[0], START)
        np.testing.assert_array_equal(path[-1], GOAL)
        assert geo.path_valid(free, path, exact=False)
        straight = math.dist(START, GOAL)
        assert geo.path_length(path) > straight  # it had to go around the wall
        around = 2 * math.hypot(22.0, 22.0)  # via a wall end: the shortest way is about this long
        assert geo.path_length(path) < 1.3 * around

    def test_cost_threshold_stops_early(self) -> None:
        free = np.ones((64, 64), bool)
        t0 = time.perf_counter()
        path = plan(free, START, GOAL, "rrtstar", time_limit_s=20.0, cost_threshold=1000.0)
        assert path is not None
        assert time.perf_counter() - t0 < 10.0  # not its 20 s: the first solution satisfies the threshold

    def test_blocked_goal_gives_none(self) -> None:
        free = wall_grid()
        free[:, 30:34] = False  # the wall now spans the grid: no way through
        assert plan(free, START, GOAL, time_limit_s=0.2) is None
        assert plan(free, START, (20.0, 31.0), time_limit_s=0.2) is None  # goal inside the wall

    def test_bad_inputs(self) -> None:
        free = wall_grid()
        with pytest.raises(PlannerError, match="planner"):
            plan(free, START, GOAL, planner="prm")
        with pytest.raises(PlannerError, match="outside"):
            plan(free, START, (64.0, 5.0))
        with pytest.raises(PlannerError, match="finite"):
            plan(free, (float("nan"), 1.0), GOAL)
        with pytest.raises(PlannerError, match="time_limit_s"):
            plan(free, START, GOAL, time_limit_s=0.0)
        with pytest.raises(PlannerError, match="grid_free"):
            plan(np.ones((3, 4, 5), bool), START, GOAL)


class TestPlannerPool:
    def test_runs_in_worker_processes_in_order(self) -> None:
        free = wall_grid()
        goals = [GOAL, (5.0, 50.0), (60.0, 60.0), (32.0, 20.0)]
        reqs = [PlanRequest(free, START, g, "rrtstar", 0.3) for g in goals]
        with PlannerPool(2) as pool:
            paths = pool.map(reqs)
        assert len(paths) == len(goals)
        for g, p in zip(goals, paths, strict=True):
            assert p is not None
            np.testing.assert_array_equal(p[-1], g)
            assert geo.path_valid(free, p, exact=False)

    def test_bad_worker_count(self) -> None:
        with pytest.raises(PlannerError):
            PlannerPool(0)
