"""Shortest paths on the ego grid: traversable space, one Dijkstra per scene, any-angle paths, smoothing.

Used at run time by the geodesic and checked waypoints (`groundstation.flight.waypoints`) and, for
ground truth, by the labellers (`groundstation.datagen.labellers`) and the goal detector.

`geodesic_paths` gives exact shortest paths: one Dijkstra run from the drone over the 8-connected
traversable cells (no corner cutting) serves every goal of a scene and fixes each path's homotopy;
the 8-connected staircase is then replaced by the any-angle shortest path: a Dijkstra over the
visibility graph of the drone, the goal and the convex obstacle corners in a 3-cell corridor
around the cell path (shortest paths among obstacles bend only at convex corners). Greedy
line-of-sight shortcutting is the safety net (the shorter of the two is kept), and local vertex
pulling the fallback when a corridor holds too many corners. `smooth_waypoints` turns a path into
T B-spline-smoothed waypoints, first at the drone, last at the goal, checked to stay in traversable
space (scipy's smoothing spline: the labellers' targets); `smooth_paths` does the same for many paths in
one compiled call with least-squares splines on a fixed knot ladder (the planner's, at run time).

Validity: a continuous point (r, c) is valid when the cell (floor r, floor c) is traversable;
segments are checked exactly (every crossed cell) or sampled every `SEGMENT_STEP` cells (OMPL's
discrete motion validator). Traversable space is open space eroded by a clearance (2 cells from
occupied, 1.5 from unknown).

The exact segment checks, the shortcut and the grid graph run as compiled kernels
(`groundstation.flight.kernels`); their numpy statements stay here as references the tests compare with.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import interpolate, ndimage
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra

from common.messages import GridChannel
from groundstation.flight import kernels

BoolGrid = NDArray[np.bool_]
FloatArray = NDArray[np.float64]

SEGMENT_STEP = 0.25  # cells between validity samples along a segment


class GridPathError(ValueError):
    """Bad input: wrong grid shape, start or goal outside the grid."""


def check_grid(grid: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Validate a scene grid (4, H, W) of 0/1 values."""
    arr = np.asarray(grid)
    if arr.ndim != 3 or arr.shape[0] != 4:
        raise GridPathError(f"grid: expected shape (4, H, W), got {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() > 1):
        raise GridPathError("grid: values must be 0 or 1 (one-hot channels)")
    return arr.astype(np.uint8, copy=False)


SMALL_HOLE_CELLS = 4  # unknown specks up to this size inside seen space are sensor gaps, not frontiers
UNKNOWN_CLEARANCE_CELLS = 1.5  # keeps paths off unknown cells' corners (below the sampling step's reach)


def effective_unknown(grid: NDArray[np.uint8]) -> BoolGrid:
    """Unknown cells minus the small specks (<= SMALL_HOLE_CELLS, 8-connected) that gaps between rays leave."""
    g = check_grid(grid)
    unknown = g[GridChannel.UNKNOWN] > 0
    labels, n = ndimage.label(unknown, structure=np.ones((3, 3), bool))
    if n == 0:
        return unknown
    sizes = np.bincount(labels.ravel())
    small = sizes <= SMALL_HOLE_CELLS
    small[0] = False
    return unknown & ~small[labels]


def open_space(grid: NDArray[np.uint8], unknown: BoolGrid | None = None) -> BoolGrid:
    """Cells a drone may be in: free, past track (unless occupied), and unknown specks inside seen space.
    unknown: the caller's `effective_unknown(grid)`, if it has it."""
    g = check_grid(grid)
    return (
        ((g[GridChannel.FREE] > 0) | (g[GridChannel.TRACK] > 0) | (g[GridChannel.UNKNOWN] > 0))
        & (g[GridChannel.OCCUPIED] == 0)
        & ~(effective_unknown(g) if unknown is None else unknown)
    )


def traversable(grid: NDArray[np.uint8], clearance_cells: float = 2.0) -> BoolGrid:
    """Cells a path may use: open space at least `clearance_cells` from any occupied cell and
    `UNKNOWN_CLEARANCE_CELLS` from unknown (frontier goals then sit two cells from the unknown).

    grid: (4, H, W) one-hot occupied/free/unknown + track. Returns (H, W) bool.
    """
    return traversable_levels(grid, (clearance_cells,))[0]


def traversable_levels(
    grid: NDArray[np.uint8], clearances_cells: tuple[float, ...], unknown: BoolGrid | None = None
) -> list[BoolGrid]:
    """`traversable` at several clearances from one unknown and one wall distance transform.
    unknown: the caller's `effective_unknown(grid)`, if it has it."""
    g = check_grid(grid)
    unknown = effective_unknown(g) if unknown is None else unknown
    base = open_space(g, unknown)
    if unknown.any():
        base &= ~within(unknown, UNKNOWN_CLEARANCE_CELLS)
    wall_dist = (
        ndimage.distance_transform_edt(g[GridChannel.OCCUPIED] == 0) if any(c > 0 for c in clearances_cells) else None
    )
    return [base & (wall_dist > c) if c > 0 and wall_dist is not None else base.copy() for c in clearances_cells]


def within(mask: BoolGrid, radius_cells: float) -> BoolGrid:
    """Cells whose centre is within `radius_cells` of a `mask` cell's centre: `distance_transform_edt(~mask)
    <= radius_cells` (for a mask with a cell set), as a dilation by the disc of cell offsets that near, which
    for small radii costs a fraction of the distance transform."""
    n = int(math.floor(radius_cells))
    di, dj = np.mgrid[-n : n + 1, -n : n + 1]
    disc = np.sqrt((di * di + dj * dj).astype(np.float64)) <= radius_cells
    if disc.all():  # a square: separable
        return np.asarray(ndimage.maximum_filter(mask, size=2 * n + 1, mode="constant", cval=False))
    return np.asarray(ndimage.binary_dilation(mask, structure=disc))


@functools.lru_cache(maxsize=16)
def _start_dist2(h: int, w: int, start_rc: tuple[float, float]) -> FloatArray:
    """(H, W) squared distance of every cell centre from the drone (read-only, shared by every call)."""
    rr, cc = np.mgrid[0:h, 0:w]
    d2 = (rr + 0.5 - start_rc[0]) ** 2 + (cc + 0.5 - start_rc[1]) ** 2
    d2.setflags(write=False)
    return d2


def with_start_area(trav: BoolGrid, free: BoolGrid, start_rc: tuple[float, float], radius_cells: float) -> BoolGrid:
    """`trav` plus the free cells within `radius_cells` of the drone, so a drone close to a wall can leave."""
    h, w = trav.shape
    near = _start_dist2(h, w, (float(start_rc[0]), float(start_rc[1]))) <= radius_cells**2
    out = trav | (near & free)
    r, c = int(math.floor(start_rc[0])), int(math.floor(start_rc[1]))
    if 0 <= r < h and 0 <= c < w:
        out[r, c] = True  # the drone's own cell: it is there, so it is not an obstacle
    return out


def start_area(grid: NDArray[np.uint8], start_rc: tuple[float, float], radius_cells: float) -> BoolGrid:
    """Non-occupied cells within `radius_cells` of the drone: its body is there, so they are not obstacles
    even where the camera has not seen them (beside it, below its minimum range)."""
    g = check_grid(grid)
    return with_start_area(np.zeros(g.shape[1:], bool), g[GridChannel.OCCUPIED] == 0, start_rc, radius_cells)


def scene_traversable(grid: NDArray[np.uint8], start_rc: tuple[float, float], clearance_cells: float = 2.0) -> BoolGrid:
    """The space labels are planned in: `traversable` plus the drone's start area (radius clearance + 1)."""
    return scene_traversable_levels(grid, start_rc, (clearance_cells,))[0]


def scene_traversable_levels(
    grid: NDArray[np.uint8],
    start_rc: tuple[float, float],
    clearances_cells: tuple[float, ...],
    unknown: BoolGrid | None = None,
) -> list[BoolGrid]:
    """`scene_traversable` at several clearances, computed together (unknown: as in `traversable_levels`)."""
    levels = traversable_levels(grid, clearances_cells, unknown)
    free = check_grid(grid)[GridChannel.OCCUPIED] == 0
    return [with_start_area(t, free, start_rc, c + 1.0) for t, c in zip(levels, clearances_cells, strict=True)]


def scene_open(grid: NDArray[np.uint8], start_rc: tuple[float, float], clearance_cells: float = 2.0) -> BoolGrid:
    """The space labels must stay in (checked): `open_space` plus the drone's start area."""
    return open_space(grid) | start_area(grid, start_rc, clearance_cells + 1.0)


def check_point(p: tuple[float, float] | FloatArray, shape: tuple[int, int], name: str) -> FloatArray:
    arr = np.asarray(p, dtype=np.float64).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise GridPathError(f"{name}: expected a finite (row, col), got {p!r}")
    if not (0.0 <= arr[0] < shape[0] and 0.0 <= arr[1] < shape[1]):
        raise GridPathError(f"{name}: {tuple(arr)} is outside the {shape[0]} x {shape[1]} grid")
    return arr


def points_valid(trav: BoolGrid, pts: FloatArray) -> NDArray[np.bool_]:
    """Validity of continuous points (..., 2): inside the grid and on a traversable cell."""
    h, w = trav.shape
    r = np.floor(pts[..., 0]).astype(np.int64)
    c = np.floor(pts[..., 1]).astype(np.int64)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.zeros(r.shape, dtype=bool)
    out[inside] = trav[r[inside], c[inside]]
    return out


def segments_valid(trav: BoolGrid, a: FloatArray, b: FloatArray) -> NDArray[np.bool_]:
    """Exact validity of segments a[i] -> b[i] (both (M, 2)): every cell a segment crosses is traversable.
    Returns (M,) bool. The rule is `segments_valid_reference`'s; this runs its compiled twin
    (`groundstation.flight.kernels`, same answers)."""
    a = np.ascontiguousarray(np.atleast_2d(np.asarray(a, dtype=np.float64)))
    b = np.ascontiguousarray(np.atleast_2d(np.asarray(b, dtype=np.float64)))
    return np.asarray(kernels.segments_valid(_bool_grid(trav), a, b))


def _bool_grid(trav: BoolGrid) -> BoolGrid:
    return np.ascontiguousarray(trav, dtype=bool)


def segments_valid_reference(trav: BoolGrid, a: FloatArray, b: FloatArray) -> NDArray[np.bool_]:
    """`segments_valid` in numpy, the statement of the rule (the compiled kernel must agree: the tests).

    The segment is cut where it crosses grid lines; the midpoint of every piece lies inside one
    crossed cell, and those cells plus both endpoints are checked (touching a cell corner only,
    a single point, does not count as entering it). Returns (M,) bool.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    d = b - a
    ts = [np.zeros((len(a), 1)), np.ones((len(a), 1))]
    for axis in (0, 1):
        lo = np.floor(np.minimum(a[:, axis], b[:, axis])) + 1.0
        count = np.maximum(np.ceil(np.maximum(a[:, axis], b[:, axis])) - lo, 0).astype(np.int64)
        k_max = int(count.max(initial=0))
        if k_max == 0:
            continue
        lines = lo[:, None] + np.arange(k_max)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (lines - a[:, axis, None]) / d[:, axis, None]
        ts.append(np.where(np.arange(k_max)[None, :] < count[:, None], t, 1.0))
    t_all = np.sort(np.clip(np.concatenate(ts, axis=1), 0.0, 1.0), axis=1)
    mids = 0.5 * (t_all[:, :-1] + t_all[:, 1:])
    pts = a[:, None, :] + mids[:, :, None] * d[:, None, :]
    return np.all(points_valid(trav, pts), axis=1) & points_valid(trav, a) & points_valid(trav, b)


def segments_valid_sampled(
    trav: BoolGrid, a: FloatArray, b: FloatArray, step: float = SEGMENT_STEP
) -> NDArray[np.bool_]:
    """Validity of segments sampled every `step` cells: the rule OMPL's motion validator applies."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    out = np.empty(len(a), dtype=bool)
    for i, (p, q) in enumerate(zip(a, b, strict=True)):  # per segment: sample positions must not depend on the batch
        n = max(2, int(math.ceil(float(np.linalg.norm(q - p)) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        out[i] = bool(points_valid(trav, p + t * (q - p)).all())
    return out


def path_valid(trav: BoolGrid, path: FloatArray, exact: bool = True) -> bool:
    """True when every segment of the polyline (N, 2) is valid (exactly, or sampled as OMPL does)."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) == 1:
        return bool(points_valid(trav, path).all())
    if exact:
        return bool(kernels.path_valid(_bool_grid(trav), np.ascontiguousarray(path)))
    return bool(segments_valid_sampled(trav, path[:-1], path[1:]).all())


def path_length(path: FloatArray) -> float:
    """Euclidean length of a polyline (N, 2), in cells."""
    return float(np.sum(_segment_lengths(np.asarray(path))))


def _segment_lengths(path: FloatArray) -> FloatArray:
    """(N - 1,) lengths of a polyline's segments: np.linalg.norm(np.diff(path, axis=0), axis=1), the same
    numbers (sqrt of dr * dr + dc * dc) without norm's overhead."""
    d = path[1:] - path[:-1]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


# --------------------------------------------------------------------------- geodesic


def _grid_graph(trav: BoolGrid) -> csr_matrix:
    """Undirected 8-connected graph over traversable cells; diagonals only when both sides are open.

    Each edge is stored once, at its first cell in raster order, as canonical CSR (sorted columns), built
    in one compiled pass (`kernels.grid_graph`)."""
    data, indices, indptr = kernels.grid_graph(_bool_grid(trav))
    n = trav.size
    return csr_matrix((data, indices, indptr), shape=(n, n))


def geodesic_field(trav: BoolGrid, start_rc: tuple[float, float]) -> tuple[FloatArray, NDArray[np.int32]]:
    """Dijkstra from the drone's cell: distances (H, W) in cells (inf = unreachable) and predecessors (H*W,)."""
    start = check_point(start_rc, trav.shape, "start_rc")
    h, w = trav.shape
    s = int(start[0]) * w + int(start[1])
    if not trav.reshape(-1)[s]:
        raise GridPathError(f"start_rc {tuple(start)} is not on a traversable cell")
    dist, pred = dijkstra(_grid_graph(trav), directed=False, indices=s, return_predecessors=True)
    return dist.reshape(h, w), pred


def _cell_path(pred: NDArray[np.int32], goal_idx: int, w: int) -> FloatArray:
    """Cell centres (N, 2) from the drone's cell to goal_idx along Dijkstra's predecessors."""
    return np.asarray(kernels.cell_path(pred, goal_idx, w))


def shortcut(trav: BoolGrid, path: FloatArray) -> FloatArray:
    """Greedy line of sight: from each kept vertex jump to the farthest later vertex it can see (compiled:
    `kernels.shortcut`, the same as `shortcut_reference`)."""
    return np.asarray(kernels.shortcut(_bool_grid(trav), np.ascontiguousarray(path, dtype=np.float64)))


def shortcut_reference(trav: BoolGrid, path: FloatArray) -> FloatArray:
    """`shortcut` in numpy (the tests hold the kernel to it)."""
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        later = path[i + 1 :]
        ok = segments_valid_reference(trav, np.repeat(path[i][None], len(later), axis=0), later)
        j = i + 1 + int(np.nonzero(ok)[0].max()) if ok.any() else i + 1
        out.append(path[j])
        i = j
    return np.array(out)


def pull_taut(trav: BoolGrid, path: FloatArray, sweeps: int = 2, min_step: float = 1.0 / 16) -> FloatArray:
    """Local length minimisation of the interior vertices, keeping every segment valid.

    Cell-centre corners sit up to half a cell off the true tangent points. Each interior vertex is
    moved by a pattern search (8 directions, step halving from half a cell to `min_step`) to shorten
    |a - v| + |v - b| with its neighbours a, b; vertices that become redundant are dropped.
    """
    dirs = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    p = path.copy()
    for _ in range(sweeps):
        for i in range(1, len(p) - 1):
            a, b = p[i - 1], p[i + 1]
            v = p[i]
            best = float(np.linalg.norm(v - a) + np.linalg.norm(b - v))
            step = 0.5
            while step >= min_step:
                cand = v + step * dirs
                cost = np.linalg.norm(cand - a, axis=1) + np.linalg.norm(b - cand, axis=1)
                better = cost < best - 1e-9
                if better.any():
                    idx = np.nonzero(better)[0]
                    n = len(idx)
                    ok = segments_valid(
                        trav,
                        np.concatenate([np.repeat(a[None], n, 0), cand[idx]]),
                        np.concatenate([cand[idx], np.repeat(b[None], n, 0)]),
                    )
                    ok = ok[:n] & ok[n:]
                    if ok.any():
                        j = idx[ok][np.argmin(cost[idx][ok])]
                        v, best = cand[j], float(cost[j])
                        continue
                step *= 0.5
            p[i] = v
        p = shortcut(trav, p)
    return p


CORNER_EPS = 1e-6  # corner nodes sit this far off the blocked cell's corner, on the open side
CORRIDOR_CELLS = 3.0  # corners this close to the cell path are candidate bend points
MAX_CORNER_NODES = 160  # beyond this the visibility graph costs more than it gains; pull_taut alone then


def convex_corners(trav: BoolGrid) -> FloatArray:
    """Bend points of any-angle shortest paths: grid points where exactly one of the 4 cells is blocked.

    Returns (K, 2) points nudged by CORNER_EPS diagonally away from the blocked cell.
    """
    h, w = trav.shape
    pad = np.zeros((h + 2, w + 2), bool)  # outside the grid counts as blocked
    pad[1:-1, 1:-1] = trav
    # grid point (i, j), 0 <= i <= h, 0 <= j <= w, touches cells (i-1, j-1), (i-1, j), (i, j-1), (i, j)
    nw, ne, sw, se = pad[:-1, :-1], pad[:-1, 1:], pad[1:, :-1], pad[1:, 1:]
    blocked = (~nw).astype(int) + (~ne) + (~sw) + (~se)
    ii, jj = np.nonzero(blocked == 1)
    dr = np.where(~nw[ii, jj] | ~ne[ii, jj], 1.0, -1.0)  # blocked cell above the point: nudge down
    dc = np.where(~nw[ii, jj] | ~sw[ii, jj], 1.0, -1.0)  # blocked cell on the left: nudge right
    pts = np.stack([ii + dr * CORNER_EPS, jj + dc * CORNER_EPS], axis=1)
    inside = (pts[:, 0] > 0) & (pts[:, 0] < h) & (pts[:, 1] > 0) & (pts[:, 1] < w)
    return pts[inside]


def _point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from each point p (K, 2) to the nearest of the segments a[m] -> b[m] (M, 2). Returns (K,)."""
    ab = b - a
    t = np.einsum("kmd,md->km", p[:, None, :] - a[None], ab) / np.maximum(np.einsum("md,md->m", ab, ab), 1e-12)
    q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(p[:, None, :] - q, axis=2), axis=1)


def visibility_refine(trav: BoolGrid, path: FloatArray, corners: FloatArray) -> FloatArray | None:
    """Shortest path through the visibility graph of path[0], path[-1] and the corners near `path`.

    Any-angle shortest paths among polygonal obstacles bend only at convex corners, so with the
    corners of the corridor around a path of the right homotopy this is the exact shortest path
    (up to CORNER_EPS). None when the corridor holds too many corners or no connection.
    """
    if len(corners) == 0 or len(path) < 2:
        return None
    near = corners[_point_segment_distance(corners, path[:-1], path[1:]) <= CORRIDOR_CELLS]
    if len(near) > MAX_CORNER_NODES:
        return None
    nodes = np.concatenate([path[:1], near, path[-1:]])
    n = len(nodes)
    iu, ju = np.triu_indices(n, k=1)
    ok = segments_valid(trav, nodes[iu], nodes[ju])
    lengths = np.linalg.norm(nodes[iu] - nodes[ju], axis=1)
    graph = coo_matrix((lengths[ok], (iu[ok], ju[ok])), shape=(n, n))
    dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
    if not np.isfinite(dist[n - 1]):
        return None
    chain = [n - 1]
    while pred[chain[-1]] >= 0:
        chain.append(int(pred[chain[-1]]))
    return nodes[chain[::-1]]


def geodesic_paths(
    trav: BoolGrid,
    start_rc: tuple[float, float],
    goals_rc: FloatArray,
    field: tuple[FloatArray, NDArray[np.int32]] | None = None,
    exact: bool = True,
) -> list[FloatArray | None]:
    """Shortest collision-free polyline from the drone to every goal (None where unreachable).

    trav: (H, W) bool traversable cells; start_rc: drone (row, col); goals_rc: (G, 2); field: the
    caller's `geodesic_field(trav, start_rc)` if it has one (saves the Dijkstra); exact=False stops
    at the line-of-sight shortcut of the cell path (within a few % of the length, ~3x cheaper).
    Each path (N, 2) starts exactly at start_rc and ends exactly at its goal.
    """
    start = check_point(start_rc, trav.shape, "start_rc")
    goals = np.asarray(goals_rc, dtype=np.float64).reshape(-1, 2)
    dist, pred = field if field is not None else geodesic_field(trav, (float(start[0]), float(start[1])))
    w = trav.shape[1]
    if not exact:
        return _taut_paths(trav, start, goals, dist, pred)
    corners = convex_corners(trav)
    out: list[FloatArray | None] = []
    for g in goals:
        g = check_point(g, trav.shape, "goal")
        gi = int(g[0]) * w + int(g[1])
        if not np.isfinite(dist.reshape(-1)[gi]):
            out.append(None)
            continue
        cells = _cell_path(pred, gi, w)
        cells[0], cells[-1] = start, g  # exact endpoints; they lie in the first / last cell
        taut = shortcut(trav, cells)
        refined = visibility_refine(trav, cells, corners)
        if refined is not None and path_length(refined) <= path_length(taut):
            out.append(refined)
        else:  # too many corners around the path: local pulling gets within a fraction of a cell
            out.append(pull_taut(trav, taut))
    return out


def _taut_paths(
    trav: BoolGrid, start: FloatArray, goals: FloatArray, dist: FloatArray, pred: NDArray[np.int32]
) -> list[FloatArray | None]:
    """`geodesic_paths(..., exact=False)`: every reachable goal's cell path, its ends exact, shortcut, in one
    compiled call (`kernels.shortcut_paths`: `_cell_path` then `shortcut`, goal by goal)."""
    h, w = trav.shape
    inside = np.isfinite(goals).all(axis=1)
    inside &= (goals[:, 0] >= 0.0) & (goals[:, 0] < h) & (goals[:, 1] >= 0.0) & (goals[:, 1] < w)
    if not inside.all():
        check_point(goals[int(np.argmin(inside))], trav.shape, "goal")  # its error
    cell = goals[:, 0].astype(np.int64) * w + goals[:, 1].astype(np.int64)
    reach = np.isfinite(dist.reshape(-1)[cell])
    pts, offsets = kernels.shortcut_paths(
        _bool_grid(trav), np.ascontiguousarray(pred, dtype=np.int32), start, np.ascontiguousarray(goals[reach])
    )
    paths = iter([pts[offsets[i] : offsets[i + 1]].copy() for i in range(len(offsets) - 1)])
    return [next(paths) if r else None for r in reach]


# --------------------------------------------------------------------------- targets


def resample_polyline(path: FloatArray, n: int) -> FloatArray:
    """`n` points equally spaced by arc length along a polyline (N, 2); endpoints kept exactly (compiled:
    `kernels.resample_polyline`, the same numbers as `resample_polyline_reference`)."""
    pts = np.ascontiguousarray(path, dtype=np.float64)
    if n < 1 or pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 1:
        return resample_polyline_reference(pts, n)  # the reference's own answer (or error) for odd input
    return np.asarray(kernels.resample_polyline(pts, int(n)))


def resample_polyline_reference(path: FloatArray, n: int) -> FloatArray:
    """`resample_polyline` in numpy (the tests hold the kernel to it)."""
    path = np.asarray(path, dtype=np.float64)
    d = np.diff(path, axis=0)
    seg = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])  # np.linalg.norm(d, axis=1), without its overhead
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(path[:1], n, axis=0)
    target = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(target, s, path[:, 0]), np.interp(target, s, path[:, 1])], axis=1)
    out[0], out[-1] = path[0], path[-1]
    return out


@functools.lru_cache(maxsize=8)
def _unit_steps(n: int) -> FloatArray:
    """np.linspace(0, 1, n), read-only and shared (the spline is evaluated there every call)."""
    out = np.linspace(0.0, 1.0, n)
    out.setflags(write=False)
    return out


def smooth_waypoints(
    space: BoolGrid, path: FloatArray, n_waypoints: int = 16, smoothing_cells: float = 1.0
) -> FloatArray:
    """TSNet target: `n_waypoints` (T, 2) equally spaced along a cubic smoothing B-spline of the path.

    The spline (scipy splprep) is fitted to the path densified every ~2 cells with a residual of
    about `smoothing_cells` per point; its endpoints are pinned to the drone and the goal. The curve
    must stay in `space` (H, W) bool (the open space: paths run at a clearance inside it, so the
    smoothing has room to cut corners); the smoothing is halved down to an interpolating spline
    until it does. Preferred: also the straight chords between consecutive waypoints stay in
    `space`; where T is too coarse for that (long paths with sharp turns), the waypoints of the
    first valid curve are returned, and with no valid curve the path itself is resampled. The
    waypoints always lie on a collision-free curve, hence in `space`.
    """
    path = np.ascontiguousarray(path, dtype=np.float64)
    length = path_length(path)
    if length < 1e-6:
        return np.repeat(path[:1], n_waypoints, axis=0)
    if len(path) == 2:  # a straight path: its spline is the chord itself (to ~1e-13 cells), so no fit is needed
        return resample_polyline(path, n_waypoints)
    dense = resample_polyline(path, max(8, int(math.ceil(length / 2.0)) + 1))
    keep = np.concatenate([[True], _segment_lengths(dense) > 1e-9])  # splprep needs distinct points
    dense = dense[keep]
    weights = np.ones(len(dense))
    weights[[0, -1]] = 100.0  # pin the endpoints
    s = len(dense) * smoothing_cells**2
    space = _bool_grid(space)
    fallback: FloatArray | None = None
    for _ in range(6):
        try:
            tck, _u = interpolate.splprep(dense.T, w=weights, s=s, k=min(3, len(dense) - 1))
        except (ValueError, TypeError):
            break
        knots, (c0, c1), degree = tck
        # the curve at 8 points a waypoint, checked, and resampled, in one compiled call (scipy's BSpline's numbers)
        status, wps = kernels.spline_waypoints(
            space, knots, c0, c1, degree, _unit_steps(8 * n_waypoints), path, n_waypoints
        )
        if status == 2:
            return wps
        if status == 1 and fallback is None:
            fallback = wps
        s = s * 0.5 if s > 0.05 else 0.0
    return fallback if fallback is not None else resample_polyline(path, n_waypoints)


SMOOTH_POINTS = 64  # `smooth_paths` fits each path through this many points, equally spaced along it
SMOOTH_KNOTS = (0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 14, 16, 20, 24, 28, 32, 40, 48)  # interior knots of its fits
SMOOTH_TRIES = len(SMOOTH_KNOTS)  # fits tried from a path's first smooth enough one: all (fewer leave more
# waypoints cutting corners where the first fits leave the space)
SMOOTH_EVAL_PER_WAYPOINT = 8  # curve points per waypoint where a fit is checked and resampled


@dataclass(frozen=True)
class LsqOperators:
    """The least-squares cubic B-spline fits of `smooth_paths`, one level per entry of SMOOTH_KNOTS (interior
    knots equally spaced in the parameter u in [0, 1]), as matrices padded to the most coefficients:
    coef (L, C, N): a fit's coefficients from N points at u = linspace(0, 1, N) (weights 100 at both ends, 1
    elsewhere, as `smooth_waypoints`); basis_fit (L, N, C) and basis_eval (L, M, C): scipy's B-spline basis
    (`BSpline.design_matrix`) at those points and at linspace(0, 1, M); n_coef (L,): each level's C."""

    coef: FloatArray
    basis_fit: FloatArray
    basis_eval: FloatArray
    weights: FloatArray
    n_coef: NDArray[np.int64]


@functools.lru_cache(maxsize=4)
def lsq_operators(n_points: int, n_eval: int) -> LsqOperators:
    """`LsqOperators` for n_points fitted points and n_eval curve points (read-only, shared). A fit's
    coefficients pinv(w B) w y are those `scipy.interpolate.make_lsq_spline` gives (the tests)."""
    u, ue = np.linspace(0.0, 1.0, n_points), np.linspace(0.0, 1.0, n_eval)
    w = np.ones(n_points)
    w[[0, -1]] = 100.0
    n_coef = np.array([m + 4 for m in SMOOTH_KNOTS], dtype=np.int64)
    c = int(n_coef.max())
    coef = np.zeros((len(SMOOTH_KNOTS), c, n_points))
    basis_fit = np.zeros((len(SMOOTH_KNOTS), n_points, c))
    basis_eval = np.zeros((len(SMOOTH_KNOTS), n_eval, c))
    for j, m in enumerate(SMOOTH_KNOTS):
        t = np.r_[np.zeros(4), np.linspace(0.0, 1.0, m + 2)[1:-1], np.ones(4)]
        basis = interpolate.BSpline.design_matrix(u, t, 3).toarray()
        coef[j, : m + 4] = np.linalg.pinv(w[:, None] * basis) * w[None, :]
        basis_fit[j, :, : m + 4] = basis
        basis_eval[j, :, : m + 4] = interpolate.BSpline.design_matrix(ue, t, 3).toarray()
    ops = LsqOperators(coef, basis_fit, basis_eval, w, n_coef)
    for a in (coef, basis_fit, basis_eval, w, n_coef):
        a.setflags(write=False)
    return ops


def smooth_paths(
    space: BoolGrid, paths: list[FloatArray], n_waypoints: int = 16, smoothing_cells: float = 1.0
) -> FloatArray:
    """`n_waypoints` (P, T, 2) smoothed waypoints for each of P paths (N_p, 2) in one compiled call: the run-time
    twin of `smooth_waypoints` (the same contract; a simpler smoother, its fits fixed linear maps).

    Each path is resampled to SMOOTH_POINTS points equally spaced along it and fitted by least-squares cubic
    B-splines with SMOOTH_KNOTS interior knots (`lsq_operators`); a path's first fit is the one with the fewest
    knots whose weighted squared residuals sum to at most SMOOTH_POINTS * smoothing_cells**2 (splprep's
    smoothing condition, as `smooth_waypoints` asks of it; the most knots if none does), and up to
    SMOOTH_TRIES fits from there, knots growing, are tried in order: the first whose curve (at
    SMOOTH_EVAL_PER_WAYPOINT * T points, endpoints pinned to the path's) stays in `space` and whose T
    waypoints equally spaced along it have chords in `space` gives them; else the first curve that stays in
    `space`; else the path itself resampled. A path shorter than 1e-6 cells: its first point T times.
    The rule one path at a time in scipy: `smooth_path_reference` (the tests hold the kernel to it)."""
    t = int(n_waypoints)
    if not paths:
        return np.empty((0, t, 2), dtype=np.float64)
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in paths]
    offsets = np.cumsum([0] + [len(p) for p in pts], dtype=np.int64)
    ops = lsq_operators(SMOOTH_POINTS, SMOOTH_EVAL_PER_WAYPOINT * t)
    return np.asarray(
        kernels.smooth_paths(
            _bool_grid(space),
            np.ascontiguousarray(np.concatenate(pts)),
            offsets,
            ops.coef,
            ops.basis_fit,
            ops.basis_eval,
            ops.weights,
            ops.n_coef,
            float(SMOOTH_POINTS * smoothing_cells**2),
            SMOOTH_TRIES,
            t,
        )
    )


def smooth_path_reference(
    space: BoolGrid, path: FloatArray, n_waypoints: int = 16, smoothing_cells: float = 1.0
) -> FloatArray:
    """`smooth_paths` for one path, in scipy and numpy (the tests hold the batched version to it)."""
    path = np.asarray(path, dtype=np.float64)
    if path_length(path) < 1e-6:
        return np.repeat(path[:1], n_waypoints, axis=0)
    dense = resample_polyline_reference(path, SMOOTH_POINTS)
    u = np.linspace(0.0, 1.0, SMOOTH_POINTS)
    w = np.ones(SMOOTH_POINTS)
    w[[0, -1]] = 100.0
    fits = []
    for m in SMOOTH_KNOTS:
        knots = np.r_[np.zeros(4), np.linspace(0.0, 1.0, m + 2)[1:-1], np.ones(4)]
        fits.append(interpolate.make_lsq_spline(u, dense, knots, k=3, w=w))
    sq = [float(np.sum((w[:, None] * (dense - f(u))) ** 2)) for f in fits]
    first = next((j for j, v in enumerate(sq) if v <= SMOOTH_POINTS * smoothing_cells**2), len(fits) - 1)
    fallback: FloatArray | None = None
    for f in fits[first : first + SMOOTH_TRIES]:
        curve = f(np.linspace(0.0, 1.0, SMOOTH_EVAL_PER_WAYPOINT * n_waypoints))
        curve[0], curve[-1] = path[0], path[-1]
        if path_valid(space, curve):
            wps = resample_polyline_reference(curve, n_waypoints)
            if path_valid(space, wps):
                return wps
            if fallback is None:
                fallback = wps
    return fallback if fallback is not None else resample_polyline_reference(path, n_waypoints)


# --------------------------------------------------------------------------- where a way ends


def bearing_rad(cells_rc: FloatArray, start_rc: tuple[float, float]) -> FloatArray:
    """Bearing of points (N, 2) seen from the drone: 0 = forward (row decreasing), + to the right."""
    d = np.asarray(cells_rc, dtype=np.float64) - np.asarray(start_rc, dtype=np.float64)
    return np.arctan2(d[:, 1], -d[:, 0])


def way_end_index(
    bearings: FloatArray,
    clearance: FloatArray,
    dist: FloatArray,
    weights: FloatArray | None,
    good_clearance_frac: float,
    clearance_cap_cells: float,
    tie_rad: float,
) -> int:
    """Index of the cell a way ends at, among candidate cells given by their bearing from the drone,
    clearance and geodesic distance (N,): of the cells with near-best (capped) clearance, the one
    nearest their mean bearing (weighted by `weights` if given), the farthest within `tie_rad` of it.
    Shared by the goal detector and `waypoints.end_candidates`, so a proposal ends where a goal would."""
    clear = np.minimum(clearance, clearance_cap_cells)
    good = clear >= good_clearance_frac * clear.max()
    w = None if weights is None else weights[good]
    mid = math.atan2(
        float(np.average(np.sin(bearings[good]), weights=w)), float(np.average(np.cos(bearings[good]), weights=w))
    )
    off = np.where(good, np.abs((bearings - mid + math.pi) % (2 * math.pi) - math.pi), np.inf)
    ties = np.flatnonzero(off <= off.min() + tie_rad)
    return int(ties[np.argmax(dist[ties])])
