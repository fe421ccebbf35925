"""Goal points that cover every dominant choice of motion in a scene (the paper's labelling rule).

Method (one goal = one way to go):
1. Traversable space: free or past-track cells at least `clearance_cells` from obstacles
   and 1.5 cells from unknown (`labellers.scene_traversable`), plus the drone's own neighbourhood.
2. Reachable space: one Dijkstra from the drone over it (8-connected, `labellers.geodesic_field`).
3. Candidate cells: reachable cells where the drone can leave what the window knows: the window
   border band (`edge_margin_cells` wide) and frontiers (cells two cells from unknown that lies more
   than `frontier_wall_gap_cells` from any wall: gaps in a noisily mapped wall are no exit), at least
   `min_goal_dist_cells` of geodesic distance away (so the unknown wedge beside a limited-FOV
   camera at the drone does not count).
4. Clusters: 8-connected components of the candidates. A component spanning more than
   `max_arc_rad` of bearing around the drone (the border of an open room) is cut into equal
   bearing sectors, so one cluster is one heading of travel.
5. The way back is not a choice: clusters within `track_exclusion_cells` of the past track are
   dropped, and so are clusters smaller than `min_cluster_cells` (mapping noise).
6. One goal per cluster: among its cells with near-maximal clearance (the middle of a doorway or
   corridor), the one closest to the cluster's middle bearing; farthest first on ties.
7. Near-duplicates merged: a goal within `merge_dist_cells` of a bigger cluster's goal, with a
   free straight line between them (two edges of one pillar's shadow), is dropped.
8. At most `max_goals` (the dataset's G_max) goals, the largest clusters kept, sorted by bearing
   (left to right).

So a dead end gives 0 goals, a corridor 1, a T junction 2, an X junction 3, an open room several.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.messages import GridChannel
from groundstation.flight import geodesic as geo

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GoalParams:
    clearance_cells: float = 2.0  # same traversable space as the labellers
    edge_margin_cells: int = 2  # width of the window-border band that counts as an exit
    min_goal_dist_cells: float = 20.0  # 1 m at 0.05 m: nearer frontiers are the camera's blind wedge
    track_exclusion_cells: float = 6.0  # clusters this close to the past track are the way back
    max_arc_rad: float = math.radians(60.0)  # wider clusters are split into sectors of at most this
    min_cluster_cells: int = 3  # smaller clusters are noise
    max_goals: int = 8  # the dataset's G_max
    good_clearance_frac: float = 0.7  # goal cells: clearance within this fraction of the cluster's best
    clearance_cap_cells: float = 6.0  # more clearance than this does not make a better goal
    merge_dist_cells: float = 20.0  # goals closer than this, in sight of each other, are one choice
    frontier_wall_gap_cells: float = 3.0  # unknown this close to walls is a gap in a wall, not a way to go


def _split_by_bearing(bearings: FloatArray, max_arc_rad: float) -> NDArray[np.int64]:
    """Sector index per point so that each sector spans at most `max_arc_rad` of bearing."""
    order = np.sort(bearings)
    gaps = np.diff(np.concatenate([order, order[:1] + 2 * math.pi]))
    cut = order[(int(np.argmax(gaps)) + 1) % len(order)]  # start just after the largest empty gap
    rel = (bearings - cut) % (2 * math.pi)
    span = float(rel.max()) if len(rel) else 0.0
    n = max(1, int(math.ceil(span / max_arc_rad - 1e-9)))
    return np.minimum((rel / max(span, 1e-12) * n).astype(np.int64), n - 1)


def detect_goals(
    grid: NDArray[np.uint8],
    start_rc: tuple[float, float] | None = None,
    params: GoalParams | None = None,
) -> FloatArray:
    """Goals (G, 2) (row, col, continuous cell centres) for a scene grid (4, H, W), 0 <= G <= max_goals.

    start_rc defaults to the window centre (the vehicle). Raises `labellers.GridPathError` on a bad grid.
    """
    p = params or GoalParams()
    g = geo.check_grid(grid)
    _, h, w = g.shape
    start = (h / 2.0, w / 2.0) if start_rc is None else (float(start_rc[0]), float(start_rc[1]))
    trav = geo.scene_traversable(g, start, p.clearance_cells)
    dist, _ = geo.geodesic_field(trav, start)
    reachable = np.isfinite(dist)

    border = np.zeros((h, w), dtype=bool)
    m = p.edge_margin_cells
    border[:m, :] = border[-m:, :] = border[:, :m] = border[:, -m:] = True
    # Unknown that matters: not the gaps a noisy wall leaves (within frontier_wall_gap_cells of it).
    # Traversable cells keep 1.5 cells off unknown, so frontier cells are those 2 cells from it.
    wide_unknown = geo.effective_unknown(g) & (
        ndimage.distance_transform_edt(g[GridChannel.OCCUPIED] == 0) > p.frontier_wall_gap_cells
    )
    frontier = ndimage.binary_dilation(wide_unknown, structure=np.ones((3, 3), bool), iterations=2)
    candidates = reachable & (border | frontier) & (dist >= p.min_goal_dist_cells)
    if not candidates.any():
        return np.zeros((0, 2))

    near_track = ndimage.distance_transform_edt(g[GridChannel.TRACK] == 0) <= p.track_exclusion_cells
    clearance = ndimage.distance_transform_edt(trav)
    components, n_comp = ndimage.label(candidates, structure=np.ones((3, 3), bool))
    clusters: list[tuple[int, FloatArray]] = []  # (size, goal)
    for k in range(1, n_comp + 1):
        rr, cc = np.nonzero(components == k)
        centres = np.stack([rr + 0.5, cc + 0.5], axis=1)
        bearings = geo.bearing_rad(centres, start)
        sectors = _split_by_bearing(bearings, p.max_arc_rad)
        for s in np.unique(sectors):
            sel = sectors == s
            if sel.sum() < p.min_cluster_cells or near_track[rr[sel], cc[sel]].any():
                continue
            clusters.append(
                (int(sel.sum()), _pick_goal(centres[sel], bearings[sel], rr[sel], cc[sel], clearance, dist, p))
            )
    clusters.sort(key=lambda t: -t[0])  # stable: ties keep scan order, so the result is deterministic
    kept: list[FloatArray] = []
    for _, goal in clusters:
        if len(kept) >= p.max_goals:
            break
        near = [q for q in kept if np.linalg.norm(q - goal) < p.merge_dist_cells]
        if near and geo.segments_valid(trav, np.array(near), np.repeat(goal[None], len(near), 0)).any():
            continue
        kept.append(goal)
    goals = np.array(kept).reshape(-1, 2)
    return goals[np.argsort(geo.bearing_rad(goals, start), kind="stable")]


def _pick_goal(
    centres: FloatArray,
    bearings: FloatArray,
    rr: NDArray[np.int64],
    cc: NDArray[np.int64],
    clearance: FloatArray,
    dist: FloatArray,
    p: GoalParams,
) -> FloatArray:
    j = geo.way_end_index(
        bearings, clearance[rr, cc], dist[rr, cc], None, p.good_clearance_frac, p.clearance_cap_cells, 1e-9
    )
    return centres[j]
