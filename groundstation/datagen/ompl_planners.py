"""OMPL planners (RRT*, Informed-RRT*, BIT*) on a 2D grid: the only module that imports ompl.

The state space is R^2 in continuous grid coordinates (row, col), bounded by the grid. A state is
valid when its cell (floor row, floor col) is traversable; motions are checked every
`SEGMENT_STEP` cells, the same rule as `groundstation.datagen.labellers`, so OMPL and the geodesic
labeller solve the same problem. The validity checker returns a Python bool (OMPL's bindings
reject numpy bools).

OMPL's solve() holds the GIL for its whole run, so threads give no parallelism: run many plans in
worker processes with `PlannerPool` (or from Dask / process-pool workers, one plan at a time).
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from common.processes import pool_worker_ignores_ctrl_c

PLANNERS = {"rrtstar": og.RRTstar, "informed": og.InformedRRTstar, "bitstar": og.BITstar}
SEGMENT_STEP = 0.25  # cells; keep equal to groundstation.datagen.labellers.SEGMENT_STEP

ou.setLogLevel(ou.LogLevel.LOG_NONE)  # OMPL's INFO lines on every solve drown the progress bar
_seeded = False


class PlannerError(ValueError):
    """Bad planner input: unknown planner, malformed grid, start/goal outside the grid."""


def _check_point(p: Sequence[float], shape: tuple[int, ...], name: str) -> tuple[float, float]:
    if len(p) != 2 or not all(math.isfinite(float(v)) for v in p):
        raise PlannerError(f"{name}: expected a finite (row, col), got {p!r}")
    r, c = float(p[0]), float(p[1])
    if not (0.0 <= r < shape[0] and 0.0 <= c < shape[1]):
        raise PlannerError(f"{name}: ({r}, {c}) is outside the {shape[0]} x {shape[1]} grid")
    return r, c


def plan(
    grid_free: NDArray[np.bool_],
    start_rc: Sequence[float],
    goal_rc: Sequence[float],
    planner: str = "rrtstar",
    time_limit_s: float = 1.0,
    cost_threshold: float | None = None,
    seed: int | None = None,
) -> NDArray[np.float64] | None:
    """Plan one path on a grid; returns the polyline (N, 2) (row, col) from start to goal, or None.

    grid_free: (H, W) bool, True where the vehicle may be. planner: 'rrtstar' | 'informed' | 'bitstar'.
    The planner runs for `time_limit_s`, or stops at the first solution with length (in cells)
    <= `cost_threshold` when given (the paper's "loose cost threshold" mode).
    `seed` seeds OMPL's RNG; OMPL allows that only once per process, before the first plan, so
    later seeds in the same process are ignored (and runs with a time limit are not repeatable anyway).
    """
    global _seeded
    if planner not in PLANNERS:
        raise PlannerError(f"planner: {planner!r} is not one of {', '.join(PLANNERS)}")
    free = np.asarray(grid_free)
    if free.ndim != 2 or free.size == 0:
        raise PlannerError(f"grid_free: expected a non-empty (H, W) array, got shape {free.shape}")
    if not (time_limit_s > 0 and math.isfinite(time_limit_s)):
        raise PlannerError(f"time_limit_s: must be positive, got {time_limit_s}")
    free = free.astype(bool)
    h, w = free.shape
    start = _check_point(start_rc, free.shape, "start_rc")
    goal = _check_point(goal_rc, free.shape, "goal_rc")
    if not free[int(start[0]), int(start[1])] or not free[int(goal[0]), int(goal[1])]:
        return None
    if seed is not None and not _seeded:
        ou.RNG.setSeed(int(seed) & 0x7FFFFFFF or 1)
        _seeded = True

    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, 0.0)
    bounds.setHigh(0, float(h) - 1e-6)
    bounds.setLow(1, 0.0)
    bounds.setHigh(1, float(w) - 1e-6)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    free_list = free.tolist()  # list indexing is several times faster than numpy from a callback

    def is_valid(state: ob.State) -> bool:
        r, c = int(state[0]), int(state[1])
        return bool(0 <= r < h and 0 <= c < w and free_list[r][c])

    si.setStateValidityChecker(is_valid)
    si.setStateValidityCheckingResolution(SEGMENT_STEP / space.getMaximumExtent())
    si.setup()
    s, g = space.allocState(), space.allocState()
    s[0], s[1] = start
    g[0], g[1] = goal
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(s, g)
    objective = ob.PathLengthOptimizationObjective(si)
    if cost_threshold is not None:
        objective.setCostThreshold(ob.Cost(float(cost_threshold)))
    pdef.setOptimizationObjective(objective)
    solver = PLANNERS[planner](si)
    solver.setProblemDefinition(pdef)
    solver.setup()
    status = solver.solve(float(time_limit_s))
    if str(status) != "Exact solution":
        return None
    states = pdef.getSolutionPath().getStates()
    path = np.array([[st[0], st[1]] for st in states], dtype=np.float64)
    path[0], path[-1] = start, goal
    return path


@dataclass(frozen=True)
class PlanRequest:
    """One planning problem for `PlannerPool`."""

    grid_free: NDArray[np.bool_]
    start_rc: tuple[float, float]
    goal_rc: tuple[float, float]
    planner: str = "rrtstar"
    time_limit_s: float = 1.0
    cost_threshold: float | None = None
    seed: int | None = None


def _run(req: PlanRequest) -> NDArray[np.float64] | None:
    return plan(req.grid_free, req.start_rc, req.goal_rc, req.planner, req.time_limit_s, req.cost_threshold, req.seed)


class PlannerPool:
    """Run plans in `workers` processes (solve() holds the GIL). Use as a context manager.

    pool.map(requests) -> list of paths (or None), in request order.
    """

    def __init__(self, workers: int = 2) -> None:
        if workers < 1:
            raise PlannerError(f"workers: must be >= 1, got {workers}")
        self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, initializer=pool_worker_ignores_ctrl_c)

    def map(self, requests: Iterable[PlanRequest]) -> list[NDArray[np.float64] | None]:
        return list(self._pool.map(_run, requests))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
