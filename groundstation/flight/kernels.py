"""Compiled grid kernels (numba) for the hot loops of the geodesic waypoints: exact segment checks, the
line-of-sight shortcut of a cell path, the resampling of a polyline, the smoothing of paths (and the evaluation of
scipy's smoothing splines), the labelling of the proposals' end patches and the proposals' float16 cast.

Each kernel computes exactly what its numpy (or scipy) reference does (the same floating-point operations in
the same order, so the same answers; the tests compare them; the smoothing's least-squares fits to 1e-9 of
scipy's `make_lsq_spline`, whose solver differs), one segment or
vertex at a time instead of in padded batches: a path's checks cost microseconds instead of the
milliseconds of numpy's per-call overhead. Compiled on first use and cached on disk (numba's `cache=True`:
beside this file, or in numba's user cache directory where that is read-only).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def _point_ok(trav: NDArray[np.bool_], r: float, c: float) -> bool:
    h, w = trav.shape
    i, j = math.floor(r), math.floor(c)
    return 0 <= i < h and 0 <= j < w and trav[int(i), int(j)]


@njit(cache=True, nogil=True)
def _axis_crossings(a: float, b: float) -> tuple[float, int]:
    """The first grid line a segment from a to b crosses on one axis (lo) and how many it crosses."""
    lo = math.floor(min(a, b)) + 1.0
    count = max(math.ceil(max(a, b)) - lo, 0.0)
    return lo, int(count)


@njit(cache=True, nogil=True)
def segment_valid(trav: NDArray[np.bool_], a0: float, a1: float, b0: float, b1: float) -> bool:
    """`geodesic.segments_valid` for one segment a -> b: the midpoint of every piece between consecutive
    grid-line crossings (both axes' crossings merged in order of t, which is the sorted list the reference
    builds) and both endpoints lie in traversable cells."""
    if not (_point_ok(trav, a0, a1) and _point_ok(trav, b0, b1)):
        return False
    d0, d1 = b0 - a0, b1 - a1
    lo0, n0 = _axis_crossings(a0, b0)
    lo1, n1 = _axis_crossings(a1, b1)
    i0, i1 = 0, 0
    prev = 0.0
    while i0 < n0 or i1 < n1:
        # the next crossing on each axis in order of t (lines run the other way when d < 0)
        t0, t1 = 2.0, 2.0
        if i0 < n0:
            line = lo0 + (i0 if d0 > 0 else n0 - 1 - i0)
            t0 = min(max((line - a0) / d0, 0.0), 1.0)
        if i1 < n1:
            line = lo1 + (i1 if d1 > 0 else n1 - 1 - i1)
            t1 = min(max((line - a1) / d1, 0.0), 1.0)
        if t0 <= t1:
            t, i0 = t0, i0 + 1
        else:
            t, i1 = t1, i1 + 1
        mid = 0.5 * (prev + t)
        if not _point_ok(trav, a0 + mid * d0, a1 + mid * d1):
            return False
        prev = t
    mid = 0.5 * (prev + 1.0)
    return _point_ok(trav, a0 + mid * d0, a1 + mid * d1)


@njit(cache=True, nogil=True)
def segments_valid(trav: NDArray[np.bool_], a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(M,) validity of the segments a[i] -> b[i] ((M, 2) each)."""
    out = np.empty(a.shape[0], dtype=np.bool_)
    for i in range(a.shape[0]):
        out[i] = segment_valid(trav, a[i, 0], a[i, 1], b[i, 0], b[i, 1])
    return out


@njit(cache=True, nogil=True)
def path_valid(trav: NDArray[np.bool_], path: NDArray[np.float64]) -> bool:
    """Every segment of the polyline (N >= 2, 2) is valid (stops at the first that is not)."""
    for i in range(path.shape[0] - 1):
        if not segment_valid(trav, path[i, 0], path[i, 1], path[i + 1, 0], path[i + 1, 1]):
            return False
    return True


@njit(cache=True, nogil=True)
def shortcut(trav: NDArray[np.bool_], path: NDArray[np.float64]) -> NDArray[np.float64]:
    """`geodesic.shortcut`: from each kept vertex jump to the farthest later vertex it sees (the next one
    when it sees none); the farthest is found by looking back from the path's end."""
    n = path.shape[0]
    keep = np.empty(n, dtype=np.int64)
    keep[0] = 0
    m = 1
    i = 0
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not segment_valid(trav, path[i, 0], path[i, 1], path[j, 0], path[j, 1]):
            j -= 1
        keep[m] = j
        m += 1
        i = j
    out = np.empty((m, 2), dtype=np.float64)
    for q in range(m):
        out[q, 0], out[q, 1] = path[keep[q], 0], path[keep[q], 1]
    return out


@njit(cache=True, nogil=True)
def shortcut_paths(
    trav: NDArray[np.bool_],
    pred: NDArray[np.int32],
    start: NDArray[np.float64],
    goals: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """`geodesic.geodesic_paths(..., exact=False)` for goals (G, 2) on reachable cells: each goal's cell path
    along `pred` (`cell_path`), its ends moved to the exact start and goal, then `shortcut`; the paths
    concatenated (N, 2), path g at offsets[g]:offsets[g + 1]."""
    w = trav.shape[1]
    parts = []
    offsets = np.zeros(goals.shape[0] + 1, dtype=np.int64)
    for g in range(goals.shape[0]):
        cells = cell_path(pred, int(goals[g, 0]) * w + int(goals[g, 1]), w)
        cells[0, 0], cells[0, 1] = start[0], start[1]
        last = cells.shape[0] - 1
        cells[last, 0], cells[last, 1] = goals[g, 0], goals[g, 1]
        parts.append(shortcut(trav, cells))
        offsets[g + 1] = offsets[g] + parts[g].shape[0]
    out = np.empty((offsets[-1], 2), dtype=np.float64)
    for g in range(goals.shape[0]):
        out[offsets[g] : offsets[g + 1]] = parts[g]
    return out, offsets


@njit(cache=True, nogil=True)
def grid_graph(trav: NDArray[np.bool_]) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int32]]:
    """CSR arrays (data, indices, indptr) of `geodesic._grid_graph`: each 8-connected edge between
    traversable cells once, at its first cell in raster order, in ascending column order (right, down-left,
    down, down-right); a diagonal only when both cells beside it are traversable too."""
    h, w = trav.shape
    n = h * w
    sqrt2 = math.sqrt(2.0)
    data = np.empty(4 * n, dtype=np.float64)
    indices = np.empty(4 * n, dtype=np.int32)
    indptr = np.empty(n + 1, dtype=np.int32)
    m = 0
    for r in range(h):
        for c in range(w):
            u = r * w + c
            indptr[u] = m
            if not trav[r, c]:
                continue
            right = c + 1 < w and trav[r, c + 1]
            left = c > 0 and trav[r, c - 1]
            if right:
                data[m], indices[m] = 1.0, u + 1
                m += 1
            if r + 1 < h:
                down = trav[r + 1, c]
                if c > 0 and left and down and trav[r + 1, c - 1]:
                    data[m], indices[m] = sqrt2, u + w - 1
                    m += 1
                if down:
                    data[m], indices[m] = 1.0, u + w
                    m += 1
                if right and down and trav[r + 1, c + 1]:
                    data[m], indices[m] = sqrt2, u + w + 1
                    m += 1
    indptr[n] = m
    return data[:m].copy(), indices[:m].copy(), indptr


@njit(cache=True, nogil=True)
def capped_clearance(trav: NDArray[np.bool_], cells: NDArray[np.bool_], cap: float) -> NDArray[np.float64]:
    """min(`distance_transform_edt(trav)`, cap) at the `cells` (H, W) bool, cap elsewhere: the distance from
    each such cell's centre to the nearest cell centre outside `trav`, looked for within the cap only (a few
    hundred cells of the exit band instead of a transform of the whole grid)."""
    h, w = trav.shape
    n = int(math.floor(cap))
    out = np.full((h, w), cap, dtype=np.float64)
    for r in range(h):
        for c in range(w):
            if not cells[r, c]:
                continue
            best = cap
            for i in range(max(0, r - n), min(h, r + n + 1)):
                for j in range(max(0, c - n), min(w, c + n + 1)):
                    if not trav[i, j]:
                        d = math.sqrt(float((i - r) * (i - r) + (j - c) * (j - c)))
                        if d < best:
                            best = d
            out[r, c] = best
    return out


@njit(cache=True, nogil=True)
def cell_path(pred: NDArray[np.int32], goal: int, w: int) -> NDArray[np.float64]:
    """Cell centres (N, 2), (row + 0.5, col + 0.5), from the root of Dijkstra's predecessor array `pred` (H*W,)
    to the cell `goal` (raster index)."""
    n = 1
    u = goal
    while pred[u] >= 0:
        u = pred[u]
        n += 1
    out = np.empty((n, 2), dtype=np.float64)
    u = goal
    for i in range(n - 1, -1, -1):
        out[i, 0], out[i, 1] = u // w + 0.5, u % w + 0.5
        u = pred[u]
    return out


@njit(cache=True, nogil=True)
def _interp_at(x: float, xp: NDArray[np.float64], fp: NDArray[np.float64], j: int) -> float:
    """numpy.interp's value at x in the interval j (xp[j] <= x < xp[j + 1], or j the last point): the same
    expression, and its fall-backs where it is not finite."""
    if j == xp.shape[0] - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    y = slope * (x - xp[j]) + fp[j]
    if math.isnan(y):
        y = slope * (x - xp[j + 1]) + fp[j + 1]
        if math.isnan(y) and fp[j] == fp[j + 1]:
            y = fp[j]
    return y


@njit(cache=True, nogil=True)
def resample_polyline(path: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """`geodesic.resample_polyline_reference`: `n` points equally spaced by arc length along the polyline
    (N, 2), endpoints exact; the arc lengths summed in order (numpy's cumsum), the targets as numpy's linspace
    (i * (s / (n - 1)), the last one s) and numpy.interp's expression at each."""
    m = path.shape[0]
    s = np.empty(m, dtype=np.float64)
    s[0] = 0.0
    for i in range(m - 1):
        d0, d1 = path[i + 1, 0] - path[i, 0], path[i + 1, 1] - path[i, 1]
        s[i + 1] = s[i] + math.sqrt(d0 * d0 + d1 * d1)
    out = np.empty((n, 2), dtype=np.float64)
    total = s[m - 1]
    if not total > 0.0:
        for q in range(n):
            out[q, 0], out[q, 1] = path[0, 0], path[0, 1]
        return out
    step = total / (n - 1) if n > 1 else 0.0
    xs0, xs1 = np.ascontiguousarray(path[:, 0]), np.ascontiguousarray(path[:, 1])
    j = 0
    for q in range(n):
        x = q * step if q < n - 1 else total
        while j < m - 1 and s[j + 1] <= x:  # the last point with s[j] <= x (targets only grow)
            j += 1
        out[q, 0], out[q, 1] = _interp_at(x, s, xs0, j), _interp_at(x, s, xs1, j)
    out[0, 0], out[0, 1] = path[0, 0], path[0, 1]
    out[n - 1, 0], out[n - 1, 1] = path[m - 1, 0], path[m - 1, 1]
    return out


@njit(cache=True, nogil=True)
def _lsq_fit(dense: NDArray[np.float64], coef_op: NDArray[np.float64], n_coef: int, coef: NDArray[np.float64]) -> None:
    """coef[:n_coef] = coef_op[:n_coef] @ dense: a least-squares fit's B-spline coefficients (n_coef, 2)."""
    for a in range(n_coef):
        c0, c1 = 0.0, 0.0
        for i in range(dense.shape[0]):
            c0 += coef_op[a, i] * dense[i, 0]
            c1 += coef_op[a, i] * dense[i, 1]
        coef[a, 0], coef[a, 1] = c0, c1


@njit(cache=True, nogil=True)
def _spline_at(basis: NDArray[np.float64], coef: NDArray[np.float64], n_coef: int) -> NDArray[np.float64]:
    """basis[:, :n_coef] @ coef[:n_coef]: the fitted curve at the basis' points (M, 2)."""
    out = np.empty((basis.shape[0], 2), dtype=np.float64)
    for q in range(basis.shape[0]):
        v0, v1 = 0.0, 0.0
        for a in range(n_coef):
            v0 += basis[q, a] * coef[a, 0]
            v1 += basis[q, a] * coef[a, 1]
        out[q, 0], out[q, 1] = v0, v1
    return out


@njit(cache=True, nogil=True)
def _checked_waypoints(
    space: NDArray[np.bool_], curve: NDArray[np.float64], path: NDArray[np.float64], n: int
) -> tuple[int, NDArray[np.float64]]:
    """A smoothing try's curve (M, 2), changed in place: its ends moved to the path's, then checked in `space`
    and resampled to `n` waypoints -> (status 0 / 1 / 2 as `spline_waypoints`, the waypoints)."""
    last, end = curve.shape[0] - 1, path.shape[0] - 1
    curve[0, 0], curve[0, 1] = path[0, 0], path[0, 1]
    curve[last, 0], curve[last, 1] = path[end, 0], path[end, 1]
    if not path_valid(space, curve):
        return 0, np.empty((0, 2), dtype=np.float64)
    wps = resample_polyline(curve, n)
    return (2 if path_valid(space, wps) else 1), wps


@njit(cache=True, nogil=True)
def smooth_paths(
    space: NDArray[np.bool_],
    points: NDArray[np.float64],
    offsets: NDArray[np.int64],
    coef_op: NDArray[np.float64],
    basis_fit: NDArray[np.float64],
    basis_eval: NDArray[np.float64],
    weights: NDArray[np.float64],
    n_coef: NDArray[np.int64],
    max_sq: float,
    tries: int,
    n: int,
) -> NDArray[np.float64]:
    """`geodesic.smooth_paths` for the paths points[offsets[p]:offsets[p + 1]] ((N_p, 2) each) -> (P, n, 2).

    Level j's fit: coefficients coef_op[j, :n_coef[j]] @ dense (dense: the path resampled to the basis'
    points), the curve basis_eval[j] @ coefficients; its weighted squared residual
    sum((weights * (dense - basis_fit[j] @ coefficients)) ** 2) must be at most max_sq for the first level
    tried (the last level if none is)."""
    n_levels = basis_eval.shape[0]
    n_pts = basis_fit.shape[1]
    out = np.empty((offsets.shape[0] - 1, n, 2), dtype=np.float64)
    coef = np.empty((coef_op.shape[1], 2), dtype=np.float64)
    for p in range(offsets.shape[0] - 1):
        path = points[offsets[p] : offsets[p + 1]]
        length = 0.0
        for i in range(path.shape[0] - 1):
            d0, d1 = path[i + 1, 0] - path[i, 0], path[i + 1, 1] - path[i, 1]
            length += math.sqrt(d0 * d0 + d1 * d1)
        if length < 1e-6:
            for q in range(n):
                out[p, q, 0], out[p, q, 1] = path[0, 0], path[0, 1]
            continue
        dense = resample_polyline(path, n_pts)
        first = n_levels - 1
        for j in range(n_levels):
            _lsq_fit(dense, coef_op[j], n_coef[j], coef)
            fit = _spline_at(basis_fit[j], coef, n_coef[j])
            sq = 0.0
            for i in range(n_pts):
                r0, r1 = weights[i] * (dense[i, 0] - fit[i, 0]), weights[i] * (dense[i, 1] - fit[i, 1])
                sq += r0 * r0 + r1 * r1
            if sq <= max_sq:
                first = j
                break
        found = False
        for j in range(first, min(first + tries, n_levels)):
            _lsq_fit(dense, coef_op[j], n_coef[j], coef)
            status, wps = _checked_waypoints(space, _spline_at(basis_eval[j], coef, n_coef[j]), path, n)
            if status == 0:
                continue
            if not found:
                out[p] = wps
                found = True
            if status == 2:
                out[p] = wps
                break
        if not found:
            out[p] = resample_polyline(path, n)
    return out


@njit(cache=True, nogil=True)
def spline_curve(
    knots: NDArray[np.float64], c0: NDArray[np.float64], c1: NDArray[np.float64], degree: int, u: NDArray[np.float64]
) -> NDArray[np.float64]:
    """scipy's `BSpline(knots, stack([c0, c1], 1), degree)(u)` (its extrapolation included) -> (M, 2): at each u,
    the knot interval found from the last one, the degree + 1 B-splines not zero there by the Cox-de Boor
    recurrence, summed against the coefficients in their order: scipy's operations in scipy's order (the tests
    hold it to scipy bit for bit)."""
    n_intervals = knots.shape[0] - degree - 1
    basis = np.empty(degree + 1, dtype=np.float64)
    out = np.empty((u.shape[0], 2), dtype=np.float64)
    left = degree
    for q in range(u.shape[0]):
        x = u[q]
        if x != x:  # NaN: no interval
            out[q, 0], out[q, 1] = np.nan, np.nan
            continue
        # the interval: knots[left] <= x < knots[left + 1], clamped to the first and last (extrapolation)
        if not (degree < left < n_intervals):
            left = degree
        while x < knots[left] and left != degree:
            left -= 1
        left += 1
        while x >= knots[left] and left != n_intervals:
            left += 1
        left -= 1
        # the recurrence in place: `carry` is the share the previous B-spline of this order passes on
        basis[0] = 1.0
        for j in range(1, degree + 1):
            carry = 0.0
            for r in range(1, j + 1):
                hi, lo = knots[left + r], knots[left + r - j]
                if hi == lo:
                    basis[r - 1] = carry
                    carry = 0.0
                    continue
                share = basis[r - 1] / (hi - lo)
                basis[r - 1] = carry + share * (hi - x)
                carry = share * (x - lo)
            basis[j] = carry
        v0, v1 = 0.0, 0.0
        for a in range(degree + 1):
            v0 += c0[left + a - degree] * basis[a]
            v1 += c1[left + a - degree] * basis[a]
        out[q, 0], out[q, 1] = v0, v1
    return out


@njit(cache=True, nogil=True)
def spline_waypoints(
    space: NDArray[np.bool_],
    knots: NDArray[np.float64],
    c0: NDArray[np.float64],
    c1: NDArray[np.float64],
    degree: int,
    u: NDArray[np.float64],
    path: NDArray[np.float64],
    n: int,
) -> tuple[int, NDArray[np.float64]]:
    """One try of `geodesic.smooth_waypoints`: the spline at u (`spline_curve`), its ends moved to the path's, and,
    where that curve stays in `space`, `n` waypoints resampled along it -> (0: the curve leaves the space, 1: it
    stays but a chord between the waypoints does not, 2: both stay; the waypoints, (n, 2), empty for 0)."""
    return _checked_waypoints(space, spline_curve(knots, c0, c1, degree, u), path, n)


@njit(cache=True, nogil=True)
def half_bits(x: NDArray[np.float32], tiny: float) -> tuple[NDArray[np.uint16], NDArray[np.bool_]]:
    """The IEEE half-precision bits (round to nearest, ties to even, as numpy's float32 -> float16 cast) of
    every value of x at least `tiny` (float16's smallest normal number) and below 65504 (its largest finite
    one), 0 for the values below `tiny`; `rest` marks the others (not finite, or too large), left to numpy
    (0 in the bits). The loop has no branch (every value's bits computed, the ones below `tiny` dropped by a
    select), so it runs vectorised; a second pass finds the rest only where the first counted some."""
    flat = x.reshape(-1)
    out = np.empty(flat.size, dtype=np.uint16)
    bits = flat.view(np.uint32)
    n_rest = 0
    for i in range(flat.size):
        b = bits[i]
        # float32 bias 127, float16 bias 15: the exponent less 112, the mantissa's top 10 bits, rounded on the
        # 13 dropped ones (a carry out of the mantissa steps the exponent, as it should)
        h = ((((b >> 23) & 0xFF) - np.uint32(112)) << np.uint32(10)) | ((b & 0x7FFFFF) >> np.uint32(13))
        low = b & 0x1FFF
        h = (h + ((low > 0x1000) | ((low == 0x1000) & ((h & 1) == 1)))) & 0xFFFF
        out[i] = h if flat[i] >= tiny else 0
        n_rest += not flat[i] < 65504.0  # also NaN
    rest = np.zeros(flat.size, dtype=np.bool_)
    if n_rest:
        for i in range(flat.size):
            v = flat[i]
            if not v < 65504.0 and not v < tiny:  # too large, +inf or NaN
                rest[i] = True
                out[i] = 0
    return out, rest


@njit(cache=True, nogil=True)
def _root(parent: NDArray[np.int64], a: int) -> int:
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True, nogil=True)
def _join(parent: NDArray[np.int64], best: int, label: int) -> int:
    """Union of the patch `best` (0: none yet) with the one holding `label`; the older root wins."""
    a = _root(parent, label)
    if best == 0 or a == best:
        return a
    lo, hi = min(a, best), max(a, best)
    parent[hi] = lo
    return lo


@njit(cache=True, nogil=True)
def label_cells(cells: NDArray[np.int64], h: int, w: int) -> tuple[NDArray[np.int32], int]:
    """`scipy.ndimage.label` of the (K, H, W) mask whose set cells are `cells` (flat indices, ascending), with
    8-connectivity inside each (H, W) plane and none across planes: each cell's label (the same as scipy's:
    1.. in the raster order of each patch's first cell) and their number. Union-find over the set cells only,
    with the labels of the row above and of this row kept (no array of the whole mask): a patch's root is its
    oldest label, and roots are numbered in the order they were made."""
    out = np.empty(cells.size, dtype=np.int32)
    parent = np.empty(cells.size + 1, dtype=np.int64)
    row_label = np.zeros((2, w), dtype=np.int32)
    row_key = np.full((2, w), -1, dtype=np.int64)  # which row (plane * h + row) each entry is from
    n = 0
    for i in range(cells.size):
        u = cells[i]
        c = u % w
        key = u // w
        cur, above = key % 2, (key + 1) % 2
        best = 0  # the neighbours already visited: left, and the three above (in the same plane)
        if c > 0 and row_key[cur, c - 1] == key:
            best = _join(parent, best, row_label[cur, c - 1])
        if key % h > 0:
            for j in range(max(c - 1, 0), min(c + 2, w)):
                if row_key[above, j] == key - 1:
                    best = _join(parent, best, row_label[above, j])
        if best == 0:
            n += 1
            parent[n] = n
            best = n
        row_label[cur, c], row_key[cur, c] = best, key
        out[i] = best
    final = np.zeros(n + 1, dtype=np.int32)
    count = 0
    for a in range(1, n + 1):
        if parent[a] == a:
            count += 1
            final[a] = count
    for a in range(1, n + 1):
        final[a] = final[_root(parent, a)]
    for i in range(cells.size):
        out[i] = final[out[i]]
    return out, count


@njit(cache=True, nogil=True)
def patch_ends(
    labels: NDArray[np.int32],
    n: int,
    head_of: NDArray[np.int64],
    at: NDArray[np.int64],
    heat: NDArray[np.floating],
    usable: NDArray[np.int64],
    end_prob: NDArray[np.floating],
    end_eps: NDArray[np.floating],
    bearings: NDArray[np.float64],
    clearance: NDArray[np.float64],
    dist: NDArray[np.float64],
    clearance_cap: float,
    good_frac: float,
    tie_rad: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """`waypoints.end_candidates`' per-patch rule for the n patches `labels` (1..n) of the cells (head_of[i],
    usable[at[i]]), head-major: each patch's mass (its cells' heat summed), head and end cell (flat (H, W)
    index). A patch's cells in raster order (a stable counting sort by label, as numpy's stable argsort); of its
    cells with capped clearance at least good_frac of the patch's best, the mean bearing weighted by heat (times
    end_prob[head, cell] + end_eps[0] where end_prob has cells, in end_prob's type), then the farthest (by dist)
    of the cells within tie_rad of the smallest angle off it, the first in raster order on ties. Sums run in
    cell order (numpy's reduceat may group them otherwise: the same to a few ulp)."""
    m = labels.shape[0]
    hw = bearings.shape[0]
    count = np.zeros(n + 1, dtype=np.int64)
    for i in range(m):
        count[labels[i]] += 1
    start = np.zeros(n + 1, dtype=np.int64)
    for q in range(1, n + 1):
        start[q] = start[q - 1] + count[q - 1] if q > 1 else 0
    order = np.empty(m, dtype=np.int64)
    fill = start.copy()
    for i in range(m):
        q = labels[i]
        order[fill[q]] = i
        fill[q] += 1
    mass = np.zeros(n, dtype=np.float64)
    heads = np.zeros(n, dtype=np.int64)
    ends = np.zeros(n, dtype=np.int64)
    has_end = end_prob.shape[0] > 0
    for q in range(1, n + 1):
        lo, hi = start[q], start[q] + count[q]
        best_clear = -np.inf
        for t in range(lo, hi):
            pix = usable[at[order[t]]]
            best_clear = max(best_clear, min(clearance[pix], clearance_cap))
        total, s_sum, c_sum, heat_sum = 0.0, 0.0, 0.0, 0.0
        for t in range(lo, hi):
            i = order[t]
            pix = usable[at[i]]
            w = np.float64(heat[head_of[i], at[i]])
            heat_sum += w
            if min(clearance[pix], clearance_cap) >= good_frac * best_clear:
                if has_end:
                    w = w * (end_prob[head_of[i] * hw + pix] + end_eps[0])
                total += w
                s_sum += w * math.sin(bearings[pix])
                c_sum += w * math.cos(bearings[pix])
        mid = math.atan2(s_sum / total, c_sum / total)
        min_off = np.inf
        for t in range(lo, hi):
            pix = usable[at[order[t]]]
            if min(clearance[pix], clearance_cap) >= good_frac * best_clear:
                min_off = min(min_off, abs((bearings[pix] - mid + math.pi) % (2 * math.pi) - math.pi))
        best_far, best_pix = -np.inf, -1
        for t in range(lo, hi):
            pix = usable[at[order[t]]]
            if min(clearance[pix], clearance_cap) < good_frac * best_clear:
                continue
            if abs((bearings[pix] - mid + math.pi) % (2 * math.pi) - math.pi) <= min_off + tie_rad:
                if best_pix < 0 or dist[pix] > best_far:
                    best_far, best_pix = dist[pix], pix
        mass[q - 1] = heat_sum
        heads[q - 1] = head_of[order[lo]]
        ends[q - 1] = best_pix
    return mass, heads, ends


@njit(cache=True, nogil=True)
def diamond_max_cells(
    a: NDArray[np.floating],
    pix: NDArray[np.int64],
    radius: int,
    below: float = np.inf,
    peak: NDArray[np.floating] | None = None,
) -> NDArray[np.floating]:
    """`waypoints.diamond_max(a, radius)` of a (K, H, W) at the cells `pix` (flat (H, W) indices) where a is below
    `below`, a itself at the others: (K, len(pix)) (a caller that reads it at a few cells, and only where
    a < below, skips the rest): the maximum over the cells within `radius` 4-connected steps, inside the grid.
    peak (K,): read a as a / peak (the same numbers as dividing first: division by a positive number keeps the
    order, so the maximum of the quotients is the quotient of the maximum)."""
    k, h, w = a.shape
    out = np.empty((k, pix.size), dtype=a.dtype)
    for m in range(k):
        scale = a.dtype.type(1.0) if peak is None else peak[m]
        for q in range(pix.size):
            r, c = pix[q] // w, pix[q] % w
            best = a[m, r, c]
            if best / scale < below:
                for i in range(max(0, r - radius), min(h, r + radius + 1)):
                    span = radius - abs(i - r)
                    for j in range(max(0, c - span), min(w, c + span + 1)):
                        if a[m, i, j] > best:
                            best = a[m, i, j]
            out[m, q] = best / scale
    return out


@njit(cache=True, nogil=True)
def push_points(
    rc: NDArray[np.float64],
    clear: NDArray[np.float64],
    grad_r: NDArray[np.float64],
    grad_c: NDArray[np.float64],
    target: float,
    iterations: int,
) -> None:
    """`policy.push_steps_reference` on the points rc (N, 2) in cells, in place: each step moves every point but
    the first up the clearance gradient of its cell by min(deficit, 1) / |gradient|, then averages each inner
    point with its neighbours (0.5 itself, 0.25 each, from the moved positions)."""
    n = rc.shape[0]
    h, w = clear.shape
    prev = np.empty_like(rc)
    for _ in range(iterations):
        for p in range(1, n):
            if not (math.isfinite(rc[p, 0]) and math.isfinite(rc[p, 1])):
                continue  # not a point (the plan check refuses it)
            i = min(max(int(math.floor(rc[p, 0])), 0), h - 1)
            j = min(max(int(math.floor(rc[p, 1])), 0), w - 1)
            deficit = target - clear[i, j]
            g0, g1 = grad_r[i, j], grad_c[i, j]
            norm = math.sqrt(g0 * g0 + g1 * g1)
            if deficit > 0 and norm > 1e-6:
                step = min(deficit, 1.0) / norm
                rc[p, 0] += step * g0
                rc[p, 1] += step * g1
        prev[:] = rc
        for p in range(1, n - 1):
            for a in range(2):
                rc[p, a] = 0.5 * prev[p, a] + 0.25 * (prev[p - 1, a] + prev[p + 1, a])


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel for the argument types the planner passes, now: compiled
    on first use instead, a fresh install's first plans in flight waited seconds for it (the drone hovered 8-20 s
    after its takeoff in the demo), the first plan to reach a way out of the map the longest."""
    trav = np.ones((4, 4), dtype=np.bool_)
    pts = np.array([[0.5, 0.5], [2.5, 2.5], [3.5, 0.5]])
    segments_valid(trav, pts[:2], pts[1:])
    path_valid(trav, pts)
    shortcut(trav, pts)
    grid_graph(trav)
    capped_clearance(trav, trav, 2.0)
    cell_path(np.array([-9999, 0, 1, 2], dtype=np.int32), 3, 4)
    shortcut_paths(trav, np.array([-9999, 0, 1, 2] * 4, dtype=np.int32), pts[0], pts[1:])
    resample_polyline(pts, 5)
    label_cells(np.array([0, 1, 5], dtype=np.int64), 4, 4)
    heat = np.ones((2, 4, 4), dtype=np.float32)
    for maps in (heat, heat.astype(np.float64)):  # the network's proposals, and float64 ones
        diamond_max_cells(maps, np.array([0, 5], dtype=np.int64), 1, 0.6, maps.max(axis=(1, 2)))
    cells, labels, grid = np.array([0, 1], dtype=np.int64), np.array([1, 1], dtype=np.int32), np.ones(16)
    bearings = grid.copy()
    bearings.setflags(write=False)  # read-only, as `waypoints._cell_bearings` hands them out
    for end_maps in (np.ones(32, np.float32), np.zeros(0, np.float32)):  # with the end head's maps and without
        patch_ends(
            labels, 1, cells, cells, heat[0], cells, end_maps, end_maps[:1], bearings, grid, grid, 6.0, 0.7, 0.02
        )
    ops, weights, n_coef = np.ones((1, 2, 2)), np.ones(2), np.array([2], dtype=np.int64)
    for arr in (ops, weights, n_coef):  # read-only, as `geodesic.lsq_operators` hands them out
        arr.setflags(write=False)
    smooth_paths(trav, pts, np.array([0, 3], dtype=np.int64), ops, ops, ops, weights, n_coef, 1.0, 1, 3)
    knots, coefs = np.array([0.0, 0.0, 1.0, 1.0]), np.array([0.5, 2.5])
    u = np.linspace(0.0, 1.0, 4)
    u.setflags(write=False)  # read-only, as `geodesic._unit_steps` hands them out
    spline_waypoints(trav, knots, coefs, coefs, 1, u, pts, 3)
    half_bits(heat[None], 6.1e-5)  # the planner's (N, k, H, W) proposals
    push_points(pts.copy(), grid.reshape(4, 4), grid.reshape(4, 4), grid.reshape(4, 4), 2.0, 2)  # the policy's
