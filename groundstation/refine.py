"""TPNet + geodesic: waypoints from a proposal by a shortest path, the paper's TSNet target rule.

The paper trains TSNet on an RRT* + B-spline path from the drone to the farthest high-probability
cell of the proposal. This module computes that path directly (the paper's "TPNet + RRT*"
baseline, with the exact geodesic labeller instead of RRT*): one Dijkstra from the drone per scene
over cells with `clearance_cells` from obstacles (5.5 cells: a 0.2 m drone radius plus margin for
segments that cross cell corners; a narrower 3-cell pass is tried where nothing is reachable),
then per proposal the farthest reachable cell
with probability >= `rel_threshold` x the proposal's peak (0.8: lower thresholds let a proposal's
faint spill into a neighbouring way pull its end there), its shortest path, B-spline smoothed to
T waypoints. Collision-free at that clearance by construction; slower than TSNet (milliseconds per
scene on a CPU). Proposals with no reachable high-probability cell keep the fallback waypoints.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from groundstation import labellers as lab


def geodesic_waypoints(
    grid: NDArray[np.uint8],
    prob: NDArray[np.floating],
    fallback: NDArray[np.float32],
    clearances_cells: tuple[float, ...] = (5.5, 3.0),
    rel_threshold: float = 0.8,  # tuned on the validation split: 0.5 -> 0.8 raised coverage 0.63 -> 0.68
) -> NDArray[np.float32]:
    """grid (4, H, W) uint8, prob (k, H, W) traversable probability, fallback (k, T, 2) -> (k, T, 2) float32."""
    out = fallback.astype(np.float32).copy()
    todo = list(range(prob.shape[0]))
    for clearance in clearances_cells:
        todo = _pass(grid, prob, out, todo, clearance, rel_threshold)
        if not todo:
            break
    return out


def _pass(grid: NDArray[np.uint8], prob: NDArray[np.floating], out: NDArray[np.float32], todo: list[int],
          clearance_cells: float, rel_threshold: float) -> list[int]:
    """Fill out[k] for the proposals in `todo` that reach a high-probability cell; returns the rest."""
    _, h, w = grid.shape
    start = (h / 2.0, w / 2.0)
    trav = lab.scene_traversable(grid, start, clearance_cells)
    dist, _ = lab.geodesic_field(trav, start)
    reachable = np.isfinite(dist)
    space = lab.scene_traversable(grid, start, clearance_cells * 0.75)  # smoothing may use a little of the margin
    goals: list[tuple[int, NDArray[np.float64]]] = []
    for k in todo:
        cand = reachable & (prob[k] >= rel_threshold * float(prob[k].max()))
        if not cand.any():
            continue
        flat = np.where(cand, dist, -np.inf).reshape(-1)
        gi = int(flat.argmax())
        goals.append((k, np.array([gi // w + 0.5, gi % w + 0.5])))
    if not goals:
        return todo
    done = set()
    paths = lab.geodesic_paths(trav, start, np.stack([g for _, g in goals]))
    for (k, _), path in zip(goals, paths, strict=True):
        if path is not None and len(path) >= 2:
            out[k] = lab.smooth_waypoints(space, path, out.shape[1]).astype(np.float32)
            done.add(k)
    return [k for k in todo if k not in done]
