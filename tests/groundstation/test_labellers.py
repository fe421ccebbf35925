"""Geodesic and RRT* labellers, 4-connected masks and smoothed waypoints."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from groundstation.datagen import labellers as lab
from groundstation.datagen.goals import detect_goals
from groundstation.datagen.ompl_planners import PlannerPool, PlanRequest
from groundstation.flight import geodesic as geo

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import datagen_shapes as shapes  # noqa: E402

START = (64.0, 64.0)


@pytest.fixture(scope="module")
def scenes() -> list[np.ndarray]:
    return [shapes.t_junction(), shapes.x_junction(), shapes.walls(), *shapes.sim_scenes(3, seed=1)]


def labelled(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray | None]]:
    trav = geo.scene_traversable(grid, START)
    goals = detect_goals(grid, START)
    return trav, geo.scene_open(grid, START), goals, geo.geodesic_paths(trav, START, goals)


class TestGeodesic:
    def test_paths_collision_free_from_drone_to_goal(self, scenes: list[np.ndarray]) -> None:
        n = 0
        for grid in scenes:
            trav, open_cells, goals, paths = labelled(grid)
            for goal, path in zip(goals, paths, strict=True):
                assert path is not None
                np.testing.assert_array_equal(path[0], START)
                np.testing.assert_array_equal(path[-1], goal)
                assert geo.path_valid(trav, path)
                assert geo.path_valid(open_cells, path)
                # no point on the path is ever in an occupied cell, checked densely
                dense = geo.resample_polyline(path, int(geo.path_length(path) * 20) + 2)
                assert not grid[0][np.floor(dense[:, 0]).astype(int), np.floor(dense[:, 1]).astype(int)].any()
                n += 1
        assert n >= 10

    def test_straight_line_when_in_sight(self) -> None:
        trav = geo.traversable(shapes.open_room())
        (path,) = geo.geodesic_paths(trav, START, np.array([[10.5, 20.5]]))
        assert path is not None and len(path) == 2
        assert geo.path_length(path) == pytest.approx(math.hypot(64 - 10.5, 64 - 20.5))

    def test_shorter_than_the_8_connected_staircase(self) -> None:
        grid = shapes.walls()
        trav = geo.scene_traversable(grid, START)
        goals = np.array([[5.5, 120.5], [120.5, 110.5]])
        dist, _ = geo.geodesic_field(trav, START)
        for goal, path in zip(goals, geo.geodesic_paths(trav, START, goals), strict=True):
            assert path is not None
            assert geo.path_length(path) < dist[int(goal[0]), int(goal[1])]

    def test_unreachable_goal_is_none(self) -> None:
        grid = shapes.corridor()
        trav = geo.scene_traversable(grid, START)
        assert geo.geodesic_paths(trav, START, np.array([[64.5, 5.5]])) == [None]

    def test_bad_inputs(self) -> None:
        trav = geo.traversable(shapes.corridor())
        with pytest.raises(geo.GridPathError):
            geo.geodesic_paths(trav, (500.0, 1.0), np.zeros((0, 2)))
        with pytest.raises(geo.GridPathError):
            geo.geodesic_paths(trav, START, np.array([[float("nan"), 3.0]]))
        with pytest.raises(geo.GridPathError):
            geo.geodesic_paths(trav, (64.0, 5.0), np.zeros((0, 2)))  # the drone inside a wall


class TestAgainstRrtStar:
    def test_geodesic_never_longer_than_rrtstar_by_1pct(self, scenes: list[np.ndarray]) -> None:
        requests, geodesic = [], []
        for grid in scenes[:4]:
            trav, open_cells, goals, paths = labelled(grid)
            for goal, path in list(zip(goals, paths, strict=True))[:3]:
                requests.append(PlanRequest(trav, START, (float(goal[0]), float(goal[1])), "rrtstar", 1.0))
                geodesic.append(path)
        with PlannerPool(2) as pool:
            rrt = pool.map(requests)
        compared = 0
        for req, g, r in zip(requests, geodesic, rrt, strict=True):
            assert g is not None
            if r is None:
                continue  # RRT* may miss a goal in its time; the geodesic labeller never does
            assert geo.path_valid(req.grid_free, r, exact=False)
            np.testing.assert_array_equal(r[0], START)
            np.testing.assert_array_equal(r[-1], req.goal_rc)
            assert geo.path_length(g) <= 1.01 * geo.path_length(r)
            compared += 1
        assert compared >= 6

    def test_rrtstar_labeller_paths_valid(self) -> None:
        grid = shapes.t_junction()
        trav, open_cells, goals, _ = labelled(grid)
        paths = lab.rrtstar_paths(trav, START, goals, time_limit_s=0.3, seed=1)
        assert sum(p is not None for p in paths) >= 1
        for goal, path in zip(goals, paths, strict=True):
            if path is not None:
                np.testing.assert_array_equal(path[0], START)
                np.testing.assert_array_equal(path[-1], goal)
                assert geo.path_valid(trav, path, exact=False)
                mask = lab.rasterise_4conn(path, trav.shape)
                assert not (mask.astype(bool) & ~open_cells).any()


class TestSegments:
    def test_exact_check_catches_a_clipped_corner(self) -> None:
        trav = np.ones((10, 10), bool)
        trav[5, 5] = False
        # passes 0.05 cells inside the blocked cell's corner: a 0.25-cell sampler can miss it
        a, b = np.array([[4.1, 5.93]]), np.array([[6.1, 3.93]])  # crosses row 5 at col 5.03
        assert geo.segments_valid_sampled(trav, a, b)[0]
        assert not geo.segments_valid(trav, a, b)[0]
        assert geo.segments_valid(trav, np.array([[4.0, 4.5]]), np.array([[6.0, 4.5]]))[0]

    @settings(max_examples=25, deadline=None)
    @given(st.lists(st.tuples(st.floats(0.0, 31.99), st.floats(0.0, 31.99)), min_size=2, max_size=5))
    @example([(0.0, 15.0), (15.0, 0.0)])  # through lattice corners: hypothesis found it
    def test_mask_is_4_connected_and_matches_crossed_cells(self, pts: list[tuple[float, float]]) -> None:
        path = np.array(pts)
        mask = lab.rasterise_4conn(path, (32, 32))
        assert ndimage.label(mask, structure=[[0, 1, 0], [1, 1, 1], [0, 1, 0]])[1] == 1
        crossed = np.zeros((32, 32), bool)
        for a, b in zip(path[:-1], path[1:], strict=True):  # cells the exact check says a segment enters
            only = np.zeros((32, 32), bool)
            for r, c in zip(*np.nonzero(mask), strict=True):
                only[:] = True
                only[r, c] = False
                if not geo.segments_valid(only, a[None], b[None])[0]:
                    crossed[r, c] = True
        dense = geo.resample_polyline(path, 4000)
        # a point exactly on a corner where four cells meet touches them all and enters none (a diagonal through
        # lattice points, e.g. (0, 15) -> (15, 0)): it says nothing about which of them the mask must hold
        dense = dense[~(np.abs(dense - np.round(dense)) < 1e-9).all(axis=1)]
        on_path = np.zeros((32, 32), bool)
        on_path[np.floor(dense[:, 0]).astype(int), np.floor(dense[:, 1]).astype(int)] = True
        assert (mask.astype(bool) >= on_path).all()  # every cell the path visits is in the mask
        assert (crossed <= mask.astype(bool)).all()
        for r, c in zip(*np.nonzero(mask.astype(bool) & ~crossed), strict=True):
            # an extra cell only where the path passes exactly through a cell corner (kept 4-connected)
            corners = np.array([[r, c], [r + 1, c], [r, c + 1], [r + 1, c + 1]], dtype=np.float64)
            d = geo._point_segment_distance(corners, path[:-1], path[1:])
            assert d.min() < 1e-9


class TestWaypoints:
    def test_shape_endpoints_and_inside_free_space(self, scenes: list[np.ndarray]) -> None:
        for grid in scenes:
            trav, open_cells, goals, paths = labelled(grid)
            for goal, path in zip(goals, paths, strict=True):
                assert path is not None
                wps = geo.smooth_waypoints(open_cells, path, 16)
                assert wps.shape == (16, 2)
                np.testing.assert_array_equal(wps[0], START)
                np.testing.assert_array_equal(wps[-1], goal)
                assert geo.points_valid(open_cells, wps).all()
                steps = np.linalg.norm(np.diff(wps, axis=0), axis=1)
                assert steps.max() < 2.0 * steps.mean() + 1e-6  # evenly spread along the curve

    def test_smooth_rounds_a_corner(self) -> None:
        space = np.ones((64, 64), bool)
        path = np.array([[60.0, 4.0], [10.0, 4.0], [10.0, 60.0]])
        wps = geo.smooth_waypoints(space, path, 16)
        corner = np.min(np.linalg.norm(wps - [10.0, 4.0], axis=1))
        assert corner > 0.5  # the corner is cut, not followed
        assert geo.path_length(wps) < geo.path_length(path)

    def test_a_straight_path_is_its_spline_resampled(self) -> None:
        """A two-point path skips the fit: its waypoints are those the spline of the same line gives (the line
        with a point in its middle, which takes the fit), to rounding."""
        space = np.ones((64, 64), bool)
        for a, b in (([32.5, 32.5], [3.2, 60.1]), ([32.5, 32.5], [32.5, 40.0]), ([10.0, 5.0], [50.25, 5.0])):
            line = np.array([a, b])
            wps = geo.smooth_waypoints(space, line, 16)
            fitted = geo.smooth_waypoints(space, np.array([a, np.add(a, b) / 2.0, b]), 16)
            np.testing.assert_allclose(wps, fitted, atol=1e-9)
            np.testing.assert_array_equal(wps[[0, -1]], line)

    def test_zero_length_path(self) -> None:
        wps = geo.smooth_waypoints(np.ones((8, 8), bool), np.array([[4.0, 4.0], [4.0, 4.0]]), 5)
        assert wps.shape == (5, 2) and np.all(wps == 4.0)


@pytest.mark.bench
def test_bench_labels_per_second(benchmark, scenes: list[np.ndarray]) -> None:  # type: ignore[no-untyped-def]
    """Labels per second, geodesic vs OMPL RRT* (1 s per goal, as the paper's labeller), same scenes."""
    problems = []
    for grid in scenes[2:6]:  # the walls scene and three flown scenes; two goals each keeps the smoke run short
        trav = geo.scene_traversable(grid, START)
        problems.append((trav, detect_goals(grid, START)[:2]))
    n_labels = sum(len(g) for _, g in problems)

    def geodesic() -> list[list[np.ndarray | None]]:
        return [geo.geodesic_paths(trav, START, goals) for trav, goals in problems]

    geo_paths = benchmark.pedantic(geodesic, rounds=3, iterations=1)
    t0 = time.perf_counter()
    geodesic()
    geo_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rrt = [lab.rrtstar_paths(trav, START, goals, time_limit_s=1.0) for trav, goals in problems]
    rrt_s = time.perf_counter() - t0
    ratios = [
        geo.path_length(g) / geo.path_length(r)
        for gs, rs in zip(geo_paths, rrt, strict=True)
        for g, r in zip(gs, rs, strict=True)
        if g is not None and r is not None
    ]
    benchmark.extra_info.update(
        {
            "labels": n_labels,
            "geodesic_labels_per_s": n_labels / geo_s,
            "rrtstar_labels_per_s": n_labels / rrt_s,
            "speedup": rrt_s / geo_s,
            "length_ratio_geodesic_over_rrtstar_mean": float(np.mean(ratios)),
            "length_ratio_max": float(np.max(ratios)),
        }
    )
    print(
        f"\nlabels {n_labels}: geodesic {n_labels / geo_s:.1f}/s, rrtstar {n_labels / rrt_s:.2f}/s, "
        f"speedup {rrt_s / geo_s:.0f}x, length geodesic/rrtstar mean {np.mean(ratios):.4f} max {np.max(ratios):.4f}"
    )
    assert max(ratios) <= 1.01
