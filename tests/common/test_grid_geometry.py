"""Grid geometry shared by the pilot, the ground station and the evaluation: sampling, clearance, collisions."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from common.grid_geometry import arc_length, clearance_cells, collides, polyline_points, too_close


def _line(a: tuple[float, float], b: tuple[float, float], t: int = 16) -> np.ndarray:
    return np.linspace(a, b, t).astype(np.float32)


class TestCollides:
    def test_inflation_radius(self) -> None:
        occ = np.zeros((40, 40), np.uint8)
        occ[:, 30] = 1  # wall at column 30
        clearance = ndimage.distance_transform_edt(occ == 0)
        assert not collides(_line((20, 10), (20, 25)), clearance, 4.0)  # ends 5 cells from the wall
        assert collides(_line((20, 10), (20, 27)), clearance, 4.0)  # ends 3 cells from it

    def test_start_footprint_is_not_checked(self) -> None:
        occ = np.zeros((40, 40), np.uint8)
        occ[20, 22] = 1  # obstacle 2 cells beside the drone
        clearance = ndimage.distance_transform_edt(occ == 0)
        assert not collides(_line((20.5, 20.5), (5, 20.5)), clearance, 2.5)
        assert collides(_line((20.5, 20.5), (20.5, 35)), clearance, 2.5)  # flies through it

    def test_polyline_sampling(self) -> None:
        pts = polyline_points(np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 1.0]]), 0.25)
        assert len(pts) == 1 + 4 + 8
        assert np.allclose(pts[-1], [2.0, 1.0])

    def test_spacing_in_metres(self) -> None:
        pts = polyline_points(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.1)
        assert len(pts) == 11 and np.allclose(pts[-1], [1.0, 0.0])

    def test_every_vertex_kept_and_no_gap_over_the_step(self) -> None:
        rng = np.random.default_rng(5)
        for trial in range(300):
            poly = rng.normal(size=(int(rng.integers(1, 12)), 2)) * rng.choice([0.01, 1.0, 20.0])
            if trial % 3 == 0 and len(poly) > 2:
                poly[1] = poly[0]  # a zero-length segment: one point, the vertex again
            step = float(rng.choice([0.05, 0.25, 1.0]))
            pts = polyline_points(poly, step)
            seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
            assert len(pts) == 1 + int(np.maximum(1, np.ceil(seg / step)).sum())
            assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= step * (1 + 1e-9))
            ends = np.cumsum(np.r_[0, np.maximum(1, np.ceil(seg / step)).astype(int)])
            assert np.allclose(pts[ends], poly, rtol=0, atol=1e-12 * (1 + np.abs(poly).max()))  # the vertices


class TestClearance:
    def test_no_obstacle_is_infinitely_clear(self) -> None:
        assert np.all(np.isinf(clearance_cells(np.zeros((5, 5), bool))))

    def test_distance_to_nearest_occupied_cell(self) -> None:
        occ = np.zeros((5, 5), bool)
        occ[0, 0] = True
        c = clearance_cells(occ)
        assert c[0, 0] == 0.0 and math.isclose(c[3, 4], 5.0)
        assert np.array_equal(c, ndimage.distance_transform_edt(~occ))


class TestTooClose:
    def test_outside_points_clip_or_are_not_judged(self) -> None:
        clearance = np.full((4, 4), 10.0)
        clearance[0, 3] = 0.0
        pts = np.array([[-1.0, 5.0], [2.5, 2.5]])
        assert too_close(pts, clearance, 1.0, clip=True).tolist() == [True, False]
        assert too_close(pts, clearance, 1.0, clip=False).tolist() == [False, False]


def test_arc_length() -> None:
    assert np.allclose(arc_length(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])), [0.0, 5.0, 6.0])
