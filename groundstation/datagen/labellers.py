"""Ground-truth paths from the drone to each goal, and the TPNet target.

Two labellers, both returning collision-free polylines (N, 2) in continuous grid coordinates
(row, col) that start exactly at the drone and end exactly at the goal:

- `geodesic`: exact shortest paths (`groundstation.flight.geodesic.geodesic_paths`, the same planner the
  geodesic waypoints fly).
- `rrtstar_paths`: the paper's labeller, OMPL RRT* (or Informed-RRT*, BIT*) via
  `groundstation.datagen.ompl_planners`, with the same validity rule (segments sampled every
  `SEGMENT_STEP` cells, OMPL's discrete motion validator).

Targets: `rasterise_4conn` gives the TPNet mask (every cell the polyline passes through, made
4-connected); the TSNet target is `geodesic.smooth_waypoints` of the path.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from groundstation.flight.geodesic import BoolGrid, FloatArray, check_point, path_valid


def rrtstar_paths(
    trav: BoolGrid,
    start_rc: tuple[float, float],
    goals_rc: FloatArray,
    planner: str = "rrtstar",
    time_limit_s: float = 1.0,
    seed: int | None = None,
) -> list[FloatArray | None]:
    """The paper's labeller: one OMPL solve per goal, in this process (call it from worker processes)."""
    from groundstation.datagen import ompl_planners  # the one module importing ompl

    start = check_point(start_rc, trav.shape, "start_rc")
    out: list[FloatArray | None] = []
    for k, g in enumerate(np.asarray(goals_rc, dtype=np.float64).reshape(-1, 2)):
        g = check_point(g, trav.shape, "goal")
        path = ompl_planners.plan(
            trav,
            (float(start[0]), float(start[1])),
            (float(g[0]), float(g[1])),
            planner=planner,
            time_limit_s=time_limit_s,
            seed=None if seed is None else seed + k,
        )
        out.append(path if path is not None and path_valid(trav, path, exact=False) else None)
    return out


# --------------------------------------------------------------------------- targets


def rasterise_4conn(path: FloatArray, shape: tuple[int, int]) -> NDArray[np.uint8]:
    """Cells a polyline (N, 2) passes through, as a 4-connected (H, W) uint8 mask.

    Exact grid traversal (Amanatides-Woo): every crossed cell is marked; where a segment passes
    exactly through a cell corner, the cell before the row step is added to keep 4-connectivity.
    """
    h, w = shape
    mask = np.zeros((h, w), dtype=np.uint8)
    pts = np.asarray(path, dtype=np.float64)

    def mark(r: int, c: int) -> None:
        if 0 <= r < h and 0 <= c < w:
            mask[r, c] = 1

    for a, b in zip(pts[:-1], pts[1:], strict=True):
        r, c = int(math.floor(a[0])), int(math.floor(a[1]))
        r_end, c_end = int(math.floor(b[0])), int(math.floor(b[1]))
        d = b - a
        step_r = 1 if d[0] > 0 else -1
        step_c = 1 if d[1] > 0 else -1
        moves_r, moves_c = abs(d[0]) > 1e-12, abs(d[1]) > 1e-12
        t_max_r = ((r + (step_r > 0)) - a[0]) / d[0] if moves_r else math.inf
        t_max_c = ((c + (step_c > 0)) - a[1]) / d[1] if moves_c else math.inf
        t_dr = abs(1.0 / d[0]) if moves_r else math.inf
        t_dc = abs(1.0 / d[1]) if moves_c else math.inf
        mark(r, c)
        for _ in range(abs(r_end - r) + abs(c_end - c)):  # each step cuts this distance by >= 1
            if (r, c) == (r_end, c_end):
                break
            if t_max_r < t_max_c:
                r += step_r
                t_max_r += t_dr
            elif t_max_c < t_max_r:
                c += step_c
                t_max_c += t_dc
            else:  # exact corner: step both, through the column neighbour first
                c += step_c
                mark(r, c)
                r += step_r
                t_max_r += t_dr
                t_max_c += t_dc
            mark(r, c)
        mark(r_end, c_end)
    return mask
