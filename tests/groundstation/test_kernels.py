"""The compiled grid kernels give the numpy rules' answers: segment checks, shortcuts, the grid graph (and so
the geodesic field), on random grids and segments including the awkward ones (on grid lines, through
corners, axis-aligned, zero length)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import interpolate, ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from groundstation.flight import geodesic as geo
from groundstation.flight import kernels


def _segments(rng: np.random.Generator, m: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    a = rng.random((m, 2)) * size
    b = a + rng.normal(0.0, 6.0, (m, 2))
    q = m // 4
    a[:q], b[:q] = np.round(a[:q] * 2) / 2, np.round(b[:q] * 2) / 2  # on grid lines and through corners
    b[q : 2 * q, 0] = a[q : 2 * q, 0]  # along a row
    b[2 * q : 2 * q + 10] = a[2 * q : 2 * q + 10]  # zero length
    return a, b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_segments_valid_is_the_reference_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    trav = rng.random((40, 33)) > 0.08
    a, b = _segments(rng, 20_000, 40)
    want = geo.segments_valid_reference(trav, a, b)
    assert 0.2 < want.mean() < 0.8  # both answers are exercised
    assert np.array_equal(geo.segments_valid(trav, a, b), want)
    path = np.stack([a[:50], b[:50]], axis=1).reshape(-1, 2)
    assert geo.path_valid(trav, path) == bool(
        want[:50].all() and geo.segments_valid_reference(trav, b[:49], a[1:50]).all()
    )


def test_segments_through_a_blocked_cell_and_its_corners() -> None:
    trav = np.ones((4, 4), bool)
    trav[1, 1] = False
    a = np.array([[0.5, 0.5], [0.0, 2.0], [1.0, 0.5], [0.5, 1.0], [0.5, 2.5]])
    b = np.array([[2.5, 2.5], [2.0, 0.0], [1.0, 3.5], [3.5, 1.0], [2.5, 2.5]])
    got = geo.segments_valid(trav, a, b)
    assert not got[0]  # straight through the cell
    assert got[4]  # beside it
    assert np.array_equal(got, geo.segments_valid_reference(trav, a, b))  # corners and edges: the rule's answer


def test_shortcut_is_the_reference() -> None:
    rng = np.random.default_rng(4)
    trav = rng.random((40, 40)) > 0.06
    for _ in range(500):
        p = np.cumsum(rng.normal(0.0, 1.5, (int(rng.integers(2, 30)), 2)), axis=0) + 20.0
        assert np.array_equal(geo.shortcut(trav, p), geo.shortcut_reference(trav, p))


def _graph_reference(trav: np.ndarray) -> coo_matrix:
    """The 8-connected graph written edge kind by edge kind (what the kernel must build)."""
    h, w = trav.shape
    idx = np.arange(h * w).reshape(h, w)
    side = trav[:-1, :-1] & trav[1:, 1:] & trav[:-1, 1:] & trav[1:, :-1]
    parts = [
        (trav[:, :-1] & trav[:, 1:], idx[:, :-1], idx[:, 1:], 1.0),
        (trav[:-1, :] & trav[1:, :], idx[:-1, :], idx[1:, :], 1.0),
        (side, idx[:-1, :-1], idx[1:, 1:], math.sqrt(2.0)),
        (side, idx[:-1, 1:], idx[1:, :-1], math.sqrt(2.0)),
    ]
    rows = np.concatenate([s[m] for m, s, _, _ in parts])
    cols = np.concatenate([d[m] for m, _, d, _ in parts])
    data = np.concatenate([np.full(int(m.sum()), c) for m, _, _, c in parts])
    return coo_matrix((data, (rows, cols)), shape=(h * w, h * w))


@pytest.mark.parametrize("shape", [(50, 37), (2, 9), (9, 2), (1, 5)])
def test_grid_graph_and_its_field_are_the_reference(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(shape[0])
    trav = rng.random(shape) > 0.2
    start = (shape[0] // 2, shape[1] // 2)
    trav[start] = True
    got = geo._grid_graph(trav)
    ref = _graph_reference(trav).tocsr()
    assert got.has_sorted_indices and (got != ref).nnz == 0
    s = start[0] * shape[1] + start[1]
    d_ref, p_ref = dijkstra(ref, directed=False, indices=s, return_predecessors=True)
    dist, pred = geo.geodesic_field(trav, (start[0] + 0.5, start[1] + 0.5))
    assert np.array_equal(dist.reshape(-1), d_ref) and np.array_equal(pred, p_ref)


def test_within_is_the_distance_transform_rule() -> None:
    rng = np.random.default_rng(5)
    for _ in range(100):
        mask = rng.random((int(rng.integers(3, 50)), int(rng.integers(3, 50)))) > rng.uniform(0.5, 0.999)
        if not mask.any():
            continue
        for r in (0.5, 1.0, 1.5, 2.3, 3.0):
            assert np.array_equal(geo.within(mask, r), ndimage.distance_transform_edt(~mask) <= r)


def test_kernels_take_what_numpy_hands_them() -> None:
    trav = np.ones((8, 8), bool)[::1, ::1]
    assert kernels.segments_valid(trav, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)
    assert geo.segments_valid(trav.T, [1.0, 1.0], [6.5, 2.5]).tolist() == [True]  # a view, a list


def test_capped_clearance_is_the_capped_distance_transform() -> None:
    rng = np.random.default_rng(6)
    for trial in range(40):
        trav = rng.random((int(rng.integers(5, 60)), int(rng.integers(5, 60)))) > rng.uniform(0.0, 0.3)
        trav[0, 0] = False  # the transform needs a background cell
        cells = rng.random(trav.shape) > 0.5
        for cap in (6.0, 2.5, 1.0):
            got = kernels.capped_clearance(trav, cells, cap)
            want = np.minimum(ndimage.distance_transform_edt(trav), cap)
            assert np.array_equal(got[cells], want[cells]) and np.all(got[~cells] == cap), (trial, cap)


def test_diamond_max_cells_is_diamond_max_at_those_cells() -> None:
    from groundstation.flight.waypoints import diamond_max

    rng = np.random.default_rng(7)
    for dtype in (np.float32, np.float64):
        a = rng.random((3, 31, 17)).astype(dtype)
        pix = np.flatnonzero(rng.random((31, 17)) > 0.6)
        for radius in (1, 3):
            got = kernels.diamond_max_cells(a, pix, radius)
            want = diamond_max(a, radius).reshape(3, -1)[:, pix]
            assert got.dtype == a.dtype and np.array_equal(got, want)
            part = kernels.diamond_max_cells(a, pix, radius, 0.5)  # only where a < 0.5
            low = a.reshape(3, -1)[:, pix] < 0.5
            assert np.array_equal(part[low], want[low]) and np.array_equal(part[~low], a.reshape(3, -1)[:, pix][~low])
            peak = rng.uniform(0.2, 3.0, 3).astype(dtype)  # a read as a / peak: the quotients' answer, bit for bit
            rel = a / peak[:, None, None]
            scaled = kernels.diamond_max_cells(a, pix, radius, 0.5, peak)
            low = rel.reshape(3, -1)[:, pix] < 0.5
            want = diamond_max(rel, radius).reshape(3, -1)[:, pix]
            assert scaled.dtype == a.dtype and np.array_equal(scaled[low], want[low])
            assert np.array_equal(scaled[~low], rel.reshape(3, -1)[:, pix][~low])


PLANES_8 = np.zeros((3, 3, 3), bool)  # 8-connected inside each (H, W) plane, never across planes
PLANES_8[1] = True


@pytest.mark.parametrize("seed", [0, 1])
def test_label_cells_gives_scipys_labels(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for trial in range(400):
        k, h, w = (int(v) for v in rng.integers(1, 30, 3))
        mask = rng.random((k, h, w)) < rng.uniform(0.0, 1.0)
        if trial % 3 == 0:  # blobs, snakes and rings: patches that merge late in the scan
            mask = ndimage.binary_dilation(mask, iterations=1) & (rng.random((k, h, w)) < 0.8)
        want, n = ndimage.label(mask, structure=PLANES_8)
        got, m = kernels.label_cells(np.flatnonzero(mask).astype(np.int64), h, w)
        assert m == n and np.array_equal(got, want.reshape(-1)[np.flatnonzero(mask)]), trial
    u_shape = np.zeros((1, 5, 5), bool)  # two arms meet only at the bottom: one patch, numbered first
    u_shape[0, :, 0] = u_shape[0, :, 4] = u_shape[0, 4, :] = True
    got, m = kernels.label_cells(np.flatnonzero(u_shape).astype(np.int64), 5, 5)
    assert m == 1 and set(got) == {1}


def test_resample_polyline_is_the_reference() -> None:
    rng = np.random.default_rng(3)
    for trial in range(3000):
        m = int(rng.integers(1, 30))
        path = rng.normal(size=(m, 2)) * rng.uniform(0.01, 50.0)
        if trial % 4 == 0:
            path[int(rng.integers(0, m))] = path[0]  # repeated points: zero-length segments
        if trial % 5 == 0:
            path[:] = path[0]  # no length at all
        n = int(rng.integers(1, 70))
        assert np.array_equal(geo.resample_polyline(path, n), geo.resample_polyline_reference(path, n)), trial


def test_push_points_is_the_policys_reference() -> None:
    from groundstation.flight.policy import PUSH_ITERATIONS, push_field, push_steps_reference

    rng = np.random.default_rng(4)
    occ = rng.random((64, 64)) < 0.03
    occ[20:40, 30] = True  # a wall to push off
    field = push_field(ndimage.distance_transform_edt(~occ) * 0.1, 0.1)
    for trial in range(200):
        n = int(rng.integers(2, 60))
        rc = np.cumsum(rng.normal(0.0, 1.5, (n, 2)), axis=0) + rng.uniform(-5.0, 70.0, 2)  # some off the grid
        target = float(rng.uniform(1.0, 8.0))
        want, got = rc.copy(), rc.copy()
        push_steps_reference(want, field, target)
        kernels.push_points(got, field.clear_cells, field.grad_r, field.grad_c, target, PUSH_ITERATIONS)
        assert np.array_equal(got, want), trial
        assert np.array_equal(got[0], rc[0])  # the drone stays
    wall = np.zeros((64, 64), bool)
    wall[10:50, 30] = True
    field = push_field(ndimage.distance_transform_edt(~wall) * 0.1, 0.1)
    moved = np.column_stack([np.arange(15.5, 46.0), np.full(31, 28.5)])  # along the wall, 1.5 cells off it
    moved[0, 1] = 20.5  # the drone, further out
    kernels.push_points(moved, field.clear_cells, field.grad_r, field.grad_c, 4.0, PUSH_ITERATIONS)
    after = field.clear_cells[np.floor(moved[:, 0]).astype(int), np.floor(moved[:, 1]).astype(int)]
    assert np.all(after >= 3.0) and np.all(moved[:, 1] < 30)  # off it, on its own side


def test_half_bits_is_numpys_float16_cast() -> None:
    from groundstation.flight.planner import _to_float16, _to_float16_reference

    # every 7th float32 from 0 to 2 (all of float16's normal exponents below 2, ties among them), and the edges
    x = np.arange(0, 0x40000000, 7, dtype=np.uint32).view(np.float32)
    assert np.array_equal(_to_float16(x).view(np.uint16), _to_float16_reference(x).view(np.uint16))
    edges = np.array(
        [np.nan, np.inf, -np.inf, 65504, 65519, 65520, 1e9, -1.0, -0.0, 6.1035e-05, 6.1035156e-05], np.float32
    )
    with np.errstate(over="ignore"):
        assert np.array_equal(_to_float16(edges).view(np.uint16), _to_float16_reference(edges).view(np.uint16))
    bits, rest = kernels.half_bits(edges, float(np.finfo(np.float16).tiny))
    with np.errstate(invalid="ignore"):
        assert np.array_equal(rest, ~(edges < 65504) & ~(edges < np.finfo(np.float16).tiny))  # NaN, +inf, too large
    assert not bits[rest].any() and rest.sum() == 6
    p = np.random.default_rng(0).random((2, 4, 8, 8)).astype(np.float32)
    assert _to_float16(p).shape == p.shape and _to_float16(p).dtype == np.float16


def test_segment_lengths_are_norms_of_the_differences() -> None:
    rng = np.random.default_rng(4)
    for _ in range(500):
        path = rng.normal(size=(int(rng.integers(2, 40)), 2)) * rng.uniform(0.001, 100.0)
        want = np.linalg.norm(np.diff(path, axis=0), axis=1)
        assert np.array_equal(geo._segment_lengths(path), want) and geo.path_length(path) == float(np.sum(want))


def _splines(seed: int) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(knots, coefficients (C, 2), degree) of splprep's fits to random paths (degrees 1 to 3, smoothed and
    interpolating) and of splines with repeated interior knots."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(60):
        m = int(rng.integers(2, 30))
        pts = np.cumsum(rng.normal(0.0, 3.0, (m, 2)), axis=0) + 40.0
        (knots, coefs, degree), _u = interpolate.splprep(pts.T, s=float(rng.choice([0.0, m])), k=min(3, m - 1))
        out.append((knots, np.stack(coefs, axis=1), degree))
    for degree in (1, 2, 3):
        knots = np.r_[[0.0] * (degree + 1), 0.25, 0.5, 0.5, 0.5, 0.8, [1.0] * (degree + 1)]
        out.append((knots, rng.normal(size=(len(knots) - degree - 1, 2)) * 20.0, degree))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_spline_curve_is_scipys_bspline_bit_for_bit(seed: int) -> None:
    u = np.r_[np.linspace(0.0, 1.0, 128), -0.1, 1.2, 0.5, np.nan, 0.25, 0.0, 1.0]  # out of range: extrapolated
    for knots, coefs, degree in _splines(seed):
        want = interpolate.BSpline(knots, coefs, degree)(u)
        got = kernels.spline_curve(
            knots, np.ascontiguousarray(coefs[:, 0]), np.ascontiguousarray(coefs[:, 1]), degree, u
        )
        assert np.array_equal(got, want, equal_nan=True)


def test_spline_waypoints_checks_the_curve_then_the_chords() -> None:
    path = np.array([[4.5, 4.5], [4.5, 28.5], [28.5, 28.5]])
    (knots, (c0, c1), degree), _u = interpolate.splprep(path.T, s=0.0, k=2)
    u = np.linspace(0.0, 1.0, 64)
    curve = interpolate.BSpline(knots, np.stack([c0, c1], axis=1), degree)(u)
    curve[0], curve[-1] = path[0], path[-1]
    space = np.ones((32, 32), bool)
    status, wps = kernels.spline_waypoints(space, knots, c0, c1, degree, u, path, 8)
    assert status == 2 and np.array_equal(wps, geo.resample_polyline(curve, 8))
    space[np.floor(curve[:, 0]).astype(int), np.floor(curve[:, 1]).astype(int)] = False
    space[path[:, 0].astype(int), path[:, 1].astype(int)] = True  # the ends are in, the curve is not
    assert kernels.spline_waypoints(space, knots, c0, c1, degree, u, path, 8)[0] == 0
    # a band of cells around the curve: it holds the curve, not the chords between 3 waypoints across the corner
    space = np.zeros((32, 32), bool)
    space[np.floor(curve[:, 0]).astype(int), np.floor(curve[:, 1]).astype(int)] = True
    space = ndimage.binary_dilation(space)
    status, wps = kernels.spline_waypoints(space, knots, c0, c1, degree, u, path, 3)
    assert status == 1 and np.array_equal(wps, geo.resample_polyline(curve, 3)) and not geo.path_valid(space, wps)


def test_warm_up_compiles_what_the_planner_calls() -> None:
    """After `warm_up` the geodesic waypoints and the float16 cast compile nothing more (a flight's first plans
    used to wait for it)."""
    from groundstation.flight import waypoints as wp
    from groundstation.flight.planner import _to_float16

    kernels.warm_up()
    called = ("segments_valid", "path_valid", "shortcut", "grid_graph", "capped_clearance", "cell_path")
    called += ("resample_polyline", "label_cells", "diamond_max_cells", "half_bits", "smooth_paths", "patch_ends")
    called += ("shortcut_paths", "spline_waypoints", "spline_curve")
    dispatchers = {n: getattr(kernels, n) for n in called}
    compiled = {n: len(f.signatures) for n, f in dispatchers.items()}
    assert all(compiled.values()), compiled
    grid = np.load("groundstation/examples/x_junction.npz")["grids"][0]
    free = (grid[1] > 0).astype(np.float32)
    prob = np.stack([free * 0.9, free * np.linspace(0.2, 1.0, free.shape[1], dtype=np.float32)[None]])
    out = wp.geodesic_waypoints(grid, prob, np.full((2, 16, 2), np.nan, np.float32), end_prob=prob / prob.sum())
    assert np.isfinite(out).all()  # ends found, paths smoothed: every kernel ran
    _to_float16(prob[None])
    assert {n: len(f.signatures) for n, f in dispatchers.items()} == compiled


def _smoothing_cases(seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """A random open space and paths through it: geodesic paths (mostly smoothed), random walks (that leave
    the space: the path itself resampled) and the odd ones (two points, repeated points, zero length)."""
    rng = np.random.default_rng(seed)
    wall_dist = ndimage.distance_transform_edt(~ndimage.binary_dilation(rng.random((64, 64)) > 0.985, iterations=2))
    space, trav = wall_dist > 1.0, wall_dist > 1.5  # paths near walls: the smoothing has little room
    start = (32.5, 32.5)
    trav[31:34, 31:34] = space[31:34, 31:34] = True
    goals = np.argwhere(trav)[rng.choice(int(trav.sum()), 40, replace=False)] + 0.5
    paths = [p for p in geo.geodesic_paths(trav, start, goals, exact=False) if p is not None]
    paths += [np.cumsum(rng.normal(0.0, 4.0, (int(rng.integers(2, 12)), 2)), axis=0) + 32.0 for _ in range(10)]
    paths += [np.array([[10.5, 10.5], [50.5, 12.5]]), np.array([[5.0, 5.0], [5.0, 5.0], [9.0, 30.0], [9.0, 30.0]])]
    paths += [np.array([[4.0, 4.0], [4.0, 4.0]]), np.array([[4.0, 4.0], [4.0, 4.0 + 1e-8]])]
    return space, paths


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_paths_is_the_reference_rule(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled smoother of all paths at once gives `smooth_path_reference`'s waypoints (scipy's
    make_lsq_spline per path), whichever branch of the rule a path takes."""
    space, paths = _smoothing_cases(seed)
    got = geo.smooth_paths(space, paths, 16)
    with monkeypatch.context() as m:
        m.setattr(geo, "SMOOTH_TRIES", 1)
        assert not np.allclose(geo.smooth_paths(space, paths, 16), got)  # some paths need a later fit
    assert got.shape == (len(paths), 16, 2) and got.dtype == np.float64
    kinds = set()
    for path, wps in zip(paths, got, strict=True):
        want = geo.smooth_path_reference(space, path, 16)
        np.testing.assert_allclose(wps, want, rtol=0, atol=1e-9)
        if np.array_equal(want, geo.resample_polyline_reference(path, 16)):
            kinds.add("path resampled" if geo.path_length(path) > 1e-6 else "zero length")
        else:
            kinds.add("chords in space" if geo.path_valid(space, want) else "curve in space only")
    assert {"path resampled", "zero length", "chords in space"} <= kinds, kinds
    assert len(geo.smooth_paths(space, [], 16)) == 0


def test_lsq_operators_are_scipys_least_squares_splines() -> None:
    ops = geo.lsq_operators(geo.SMOOTH_POINTS, 50)
    u, ue = np.linspace(0.0, 1.0, geo.SMOOTH_POINTS), np.linspace(0.0, 1.0, 50)
    y = np.random.default_rng(0).normal(size=(geo.SMOOTH_POINTS, 2))
    for j, m in enumerate(geo.SMOOTH_KNOTS):
        knots = np.r_[np.zeros(4), np.linspace(0.0, 1.0, m + 2)[1:-1], np.ones(4)]
        want = interpolate.make_lsq_spline(u, y, knots, k=3, w=ops.weights)
        c = int(ops.n_coef[j])
        coef = ops.coef[j, :c] @ y
        np.testing.assert_allclose(coef, want.c, atol=1e-9)
        np.testing.assert_allclose(ops.basis_fit[j, :, :c] @ coef, want(u), atol=1e-9)
        np.testing.assert_allclose(ops.basis_eval[j, :, :c] @ coef, want(ue), atol=1e-9)
        assert not ops.coef[j, c:].any() and not ops.basis_eval[j, :, c:].any()  # padding reads as nothing


def test_smooth_paths_rounds_corners_inside_the_space() -> None:
    space = np.ones((64, 64), bool)
    corner = np.array([[60.0, 4.0], [10.0, 4.0], [10.0, 60.0]])
    wps = geo.smooth_paths(space, [corner, corner[:2]], 16)
    assert np.min(np.linalg.norm(wps[0] - [10.0, 4.0], axis=1)) > 0.5  # the corner is cut, not followed
    assert geo.path_length(wps[0]) < geo.path_length(corner)
    np.testing.assert_array_equal(wps[:, 0], [corner[0], corner[0]])  # endpoints exact
    np.testing.assert_array_equal(wps[:, -1], [corner[-1], corner[1]])
    np.testing.assert_allclose(wps[1, :, 1], 4.0, atol=1e-9)  # a straight path stays straight
    steps = np.linalg.norm(np.diff(wps[0], axis=0), axis=1)
    assert steps.max() < 1.2 * steps.min()  # evenly spread along the curve
    walled = space.copy()
    walled[11:16, 5:10] = False  # inside the turn, where the free curve cuts it
    assert not geo.path_valid(walled, wps[0])
    inner = geo.smooth_paths(walled, [corner], 16)[0]  # more knots, until the curve keeps out of the wall
    assert geo.points_valid(walled, inner).all()  # on a curve in the space (16 chords cannot follow it here)
    assert np.min(np.linalg.norm(inner - [10.0, 4.0], axis=1)) < np.min(np.linalg.norm(wps[0] - [10.0, 4.0], axis=1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_patch_ends_is_the_reference_rule(seed: int) -> None:
    """Each patch's mass, head and end cell as `waypoints.patch_ends_reference` gives them (numpy's per-patch
    reductions), on random heat in a random exit band, with end maps (float32 and float64) and without."""
    from groundstation.flight import waypoints as wp

    rng = np.random.default_rng(seed)
    k, h, w = 3, 48, 40
    usable = np.flatnonzero(rng.random((h, w)) > 0.5)
    heat = (rng.random((k, usable.size)) * 1.2).astype(np.float32)
    head_of, at = np.nonzero(heat >= 0.6)
    labels, n = kernels.label_cells(head_of * (h * w) + usable[at], h, w)
    assert n > 20  # many patches, of one cell and of many
    dist = rng.random((h, w)) * 60.0
    dist.reshape(-1)[usable[::7]] = 30.0  # ties on the distance: the first in raster order
    clearance = np.round(rng.random((h, w)) * 8.0)  # ties on the clearance, some above the cap
    bearings = wp._cell_bearings(h, w).reshape(-1)
    p = wp.EndParams()
    for end_prob in (None, rng.random((k, h, w)).astype(np.float32), rng.random((k, h, w)) * 1e-3):
        want = wp.patch_ends_reference(labels, head_of, at, heat, usable, end_prob, dist, clearance, p)
        ep = np.zeros(0, np.float32) if end_prob is None else end_prob.reshape(-1)
        eps = np.array([1e-12], np.float32 if end_prob is None else end_prob.dtype)
        got = kernels.patch_ends(
            labels, n, head_of, at, heat, usable, ep, eps, bearings, clearance.reshape(-1), dist.reshape(-1),
            p.clearance_cap_cells, p.good_clearance_frac, wp.END_TIE_RAD,
        )  # fmt: skip
        np.testing.assert_allclose(got[0], want[0], rtol=1e-12)  # masses: sums in another order
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[2], want[2])


def test_taut_paths_are_each_goals_shortcut_cell_path() -> None:
    """geodesic_paths(exact=False), all goals in one compiled call: per goal, the cell path along Dijkstra's
    predecessors with exact ends, shortcut by the numpy rule; None where unreachable; a goal off the grid an error."""
    rng = np.random.default_rng(6)
    trav = rng.random((50, 44)) > 0.2
    trav[:, 30] = False  # a wall: the cells beyond it are unreachable
    start = (25.5, 10.5)
    trav[25, 10] = True
    dist, pred = geo.geodesic_field(trav, start)
    goals = np.argwhere(trav)[rng.choice(int(trav.sum()), 200, replace=False)] + rng.random((200, 2))
    got = geo.geodesic_paths(trav, start, goals, field=(dist, pred), exact=False)
    assert 20 < sum(p is None for p in got) < 180  # both kinds
    w = trav.shape[1]
    for g, path in zip(goals, got, strict=True):
        gi = int(g[0]) * w + int(g[1])
        if not np.isfinite(dist.reshape(-1)[gi]):
            assert path is None
            continue
        cells = geo._cell_path(pred, gi, w)
        cells[0], cells[-1] = start, g
        assert path is not None and np.array_equal(path, geo.shortcut_reference(trav, cells))
    assert geo.geodesic_paths(trav, start, np.zeros((0, 2)), exact=False) == []
    with pytest.raises(geo.GridPathError, match="goal"):
        geo.geodesic_paths(trav, start, np.array([[3.5, 3.5], [60.0, 2.0]]), exact=False)
