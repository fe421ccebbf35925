"""Geometry on the ego grid shared by what flies and what is evaluated: polyline sampling and collision checks.

Points are (N, 2) in any one unit (grid cells (row, col) or metres (north, east)); a clearance map
(rows, cols) holds each cell centre's distance to the nearest occupied cell centre, in cells. A
point is looked up in the cell that contains it (floor of its grid coordinates).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

FloatArray = NDArray[np.float64]


def polyline_points(points: NDArray[np.floating], step: float) -> FloatArray:
    """(N, 2) polyline -> (M, 2) points along it at most `step` apart, both ends included: each segment a -> b
    in n = ceil(|b - a| / step) equal pieces (at least one), its points a + (i / n) (b - a), i = 1..n."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return pts.copy()
    seg = pts[1:] - pts[:-1]
    n = np.maximum(1, np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step)).astype(np.int64)
    which = np.repeat(np.arange(len(seg)), n)  # the segment of each point after the first
    i = np.arange(1, len(which) + 1) - np.repeat(np.cumsum(n) - n, n)  # 1..n within its segment
    t = (i / n[which])[:, None]
    return np.concatenate([pts[:1], pts[which] + t * seg[which]])


def arc_length(points: NDArray[np.floating]) -> FloatArray:
    """(N,) distance along the polyline (N, 2) from its first point to each point."""
    pts = np.asarray(points, dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def clearance_cells(occupied: NDArray[np.bool_]) -> FloatArray:
    """(rows, cols) distance in cells from each cell centre to the nearest occupied one (inf: none)."""
    occ = np.asarray(occupied, dtype=bool)
    if not occ.any():
        return np.full(occ.shape, np.inf)
    return np.asarray(ndimage.distance_transform_edt(~occ), dtype=np.float64)


def clearance_at(points_rc: FloatArray, clearance: FloatArray, clip: bool) -> FloatArray:
    """(M,) the clearance of the cell holding each grid point. Points outside the grid get the nearest border
    cell's when `clip`, else inf (what the window cannot see is not judged)."""
    h, w = clearance.shape
    idx = np.floor(points_rc).astype(np.int64)
    if clip:
        return np.asarray(clearance[np.clip(idx[:, 0], 0, h - 1), np.clip(idx[:, 1], 0, w - 1)], dtype=np.float64)
    inside = (idx[:, 0] >= 0) & (idx[:, 0] < h) & (idx[:, 1] >= 0) & (idx[:, 1] < w)
    out = np.full(len(idx), np.inf)
    out[inside] = clearance[idx[inside, 0], idx[inside, 1]]
    return out


def too_close(points_rc: FloatArray, clearance: FloatArray, limit_cells: float, clip: bool) -> NDArray[np.bool_]:
    """(M,) whether each grid point lies in a cell closer than `limit_cells` to an obstacle (see clearance_at)."""
    return np.asarray(clearance_at(points_rc, clearance, clip) < limit_cells)


def collides(waypoints_rc: NDArray[np.floating], clearance: FloatArray, radius_cells: float) -> bool:
    """True if the polyline (T, 2) in cells comes within `radius_cells` of an occupied cell, outside
    the footprint of its start (a drone already next to a wall may leave it): the evaluation's rule."""
    pts = polyline_points(waypoints_rc, 0.25)
    pts = pts[np.linalg.norm(pts - pts[0], axis=1) > radius_cells]
    return bool(np.any(too_close(pts, clearance, radius_cells, clip=True)))
