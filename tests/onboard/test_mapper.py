"""Mapper: band geometry, ego window and track against hand-computed cases, bad input, rolling grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import MapConfig
from common.frames import GridSpec, PoseNED, WindowPose, body_from_camera
from common.messages import Header, decode, encode
from common.realsense import Intrinsics
from onboard.mapper import (
    Mapper,
    MapperError,
    band_segments,
    cut_window,
    rasterise_track,
)

INTR = Intrinsics(848, 480, 425.0, 425.0, 424.0, 240.0, 0.001)
OCC, FREE, UNKNOWN, TRACK = 0, 1, 2, 3


def exact() -> MapConfig:
    """Hand-computable geometry: hits marked to max range, free rays stop only half a cell short."""
    return MapConfig(hit_max_range_m=6.0, free_margin_per_m2=0.0)


def wall_depth(z_m: float) -> np.ndarray:
    """A flat wall facing a level camera: every pixel sees z = z_m."""
    return np.full((INTR.height_px, INTR.width_px), round(z_m / INTR.depth_scale_m), np.uint16)


class TestBandSegments:
    def test_camera_in_band_looking_at_floor(self) -> None:
        # camera 1 m up, point on the floor 2 m ahead: ray leaves the +-0.15 m band after 15% of 2 m
        r_in, r_out, inside = band_segments(
            np.array([[2.0, 0.0, 0.0]], np.float32), np.array([0.0, 0.0, -1.0]), (-1.15, -0.85)
        )
        assert inside[0] and r_in[0] == pytest.approx(0.0) and r_out[0] == pytest.approx(0.3, abs=1e-6)

    def test_camera_above_band(self) -> None:
        # camera 2 m up, floor point 4 m ahead: band crossed between 42.5% and 57.5% of the way
        r_in, r_out, inside = band_segments(
            np.array([[4.0, 0.0, 0.0]], np.float32), np.array([0.0, 0.0, -2.0]), (-1.15, -0.85)
        )
        assert inside[0] and r_in[0] == pytest.approx(1.7, abs=1e-5) and r_out[0] == pytest.approx(2.3, abs=1e-5)

    def test_level_ray_outside_band_misses(self) -> None:
        _, _, inside = band_segments(
            np.array([[4.0, 0.0, -2.0]], np.float32), np.array([0.0, 0.0, -2.0]), (-1.15, -0.85)
        )
        assert not inside[0]


class TestCutWindow:
    def world(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.zeros((10, 10), np.float32)
        seen = np.zeros((10, 10), bool)
        seen[5:9, 3:7] = True
        lo[5:9, 3:7] = -1.0
        lo[7, 5] = 2.0  # occupied cell spanning north [7, 8), east [5, 6)
        return lo, seen

    def test_facing_north(self) -> None:
        lo, seen = self.world()
        spec = GridSpec(4, 4, 1.0)
        # vehicle at (6, 5): cell (0, 2) centre is 1.5 m ahead and 0.5 m right -> north 7.5, east 5.5
        out = cut_window(lo, seen, (0.0, 0.0), 1.0, WindowPose(6.0, 5.0, 0.0), spec, 0.0)
        assert out[OCC].sum() == 1 and out[OCC, 0, 2] == 1
        # free: world cells north 5..8, east 3..6 -> rows 0..3 (north 7.5 .. 4.5); row 3 is north 4.5: unknown
        assert out[FREE, 0:3, 0:4].sum() == 12 - 1 and out[FREE, 3].sum() == 0
        assert np.array_equal(out[:3].sum(axis=0), np.ones((4, 4)))

    def test_facing_east(self) -> None:
        lo, seen = self.world()
        spec = GridSpec(4, 4, 1.0)
        # facing east from (6, 4): the cell at north 7.5 / east 5.5 is 1.5 ahead and 1.5 left -> (0, 0)
        out = cut_window(lo, seen, (0.0, 0.0), 1.0, WindowPose(6.0, 4.0, math.pi / 2), spec, 0.0)
        assert out[OCC].sum() == 1 and out[OCC, 0, 0] == 1

    def test_outside_world_is_unknown(self) -> None:
        lo, seen = self.world()
        out = cut_window(lo, seen, (0.0, 0.0), 1.0, WindowPose(-50.0, -50.0, 0.3), GridSpec(4, 4, 1.0), 0.0)
        assert out[UNKNOWN].all()


class TestTrack:
    SPEC = GridSpec(8, 8, 0.1)

    def test_straight_north_facing_north(self) -> None:
        track = np.array([[-0.25, 0.05], [0.05, 0.05]])
        out = rasterise_track(track, WindowPose(0.0, 0.0, 0.0), self.SPEC)
        want = np.zeros((8, 8), np.uint8)
        want[3:7, 4] = 1  # rows 6.5 -> 3.5 in continuous coords, column 4.5
        assert np.array_equal(out, want)

    def test_same_track_facing_east(self) -> None:
        track = np.array([[-0.25, 0.05], [0.05, 0.05]])
        out = rasterise_track(track, WindowPose(0.0, 0.0, math.pi / 2), self.SPEC)
        want = np.zeros((8, 8), np.uint8)
        want[3, 3:7] = 1  # north is to the left when facing east
        assert np.array_equal(out, want)

    def test_outside_window_clipped_and_empty(self) -> None:
        out = rasterise_track(np.array([[5.0, 5.0], [6.0, 6.0]]), WindowPose(0.0, 0.0, 0.0), self.SPEC)
        assert out.sum() == 0
        assert rasterise_track(np.zeros((0, 2)), WindowPose(0.0, 0.0, 0.0), self.SPEC).sum() == 0

    def test_mapper_records_track_every_cell_of_travel(self) -> None:
        m = Mapper(exact(), body_from_camera())
        for k in range(11):  # 1 m north in 10 cm steps: the polyline fills the cells in between
            m.integrate(wall_depth(3.02), INTR, PoseNED(0.1 * k + 0.01, 0.0, -1.0))
        grid = m.ego_grid(PoseNED(1.01, 0.0, -1.0))
        # the vehicle came from 1 m behind: rows 64 (itself) to 83 in column 64
        assert grid[TRACK, 64:84, 64].all() and grid[TRACK].sum() == 20 + 1
        assert len(m.track) == 11


class TestIntegrate:
    def test_wall_ahead(self) -> None:
        m = Mapper(exact(), body_from_camera())
        pose = PoseNED(0.0, 0.0, -1.0)
        stats = m.integrate(wall_depth(3.02), INTR, pose)
        assert stats.used and stats.hits > 0
        g = m.ego_grid(pose)
        assert np.array_equal(g[:3].sum(axis=0), np.ones((128, 128)))
        # wall 3.02 m ahead: forward [3.0, 3.05) is row 3; it spans +-3.013 m sideways: columns 3..124
        rows, cols = np.nonzero(g[OCC])
        assert set(rows.tolist()) == {3}
        assert cols.min() >= 3 and cols.max() <= 124 and g[OCC, 3, 4:124].all()
        assert g[FREE, 4:64, 64].all()  # straight ahead, up to the wall
        assert g[FREE, :4].sum() == 0 and g[UNKNOWN, :3].all()  # nothing beyond the wall
        assert g[UNKNOWN, 70:].all()  # behind the camera
        # 1 m ahead the 87 deg field of view is +-0.998 m wide: 0.9 m right is seen, 1.2 m is not
        assert g[FREE, 43, 64 + 18] == 1 and g[UNKNOWN, 43, 64 + 24] == 1

    def test_heading_aligned_window_is_rotation_invariant(self) -> None:
        a = Mapper(exact(), body_from_camera())
        b = Mapper(exact(), body_from_camera())
        pa = PoseNED(0.0, 0.0, -1.0)
        pb = PoseNED.from_yaw(2.0, -1.0, -1.0, math.pi / 2)
        a.integrate(wall_depth(3.02), INTR, pa)
        b.integrate(wall_depth(3.02), INTR, pb)
        ga, gb = a.ego_grid(pa), b.ego_grid(pb)
        assert np.array_equal(ga[OCC], gb[OCC])
        inter = np.logical_and(ga[FREE], gb[FREE]).sum()
        union = np.logical_or(ga[FREE], gb[FREE]).sum()
        assert inter / union > 0.98

    def test_band_ignores_floor_and_ceiling(self) -> None:
        # pitched down 30 deg: the floor is seen, but floor hits never become obstacles
        m = Mapper(MapConfig(), body_from_camera(pitch_rad=-math.radians(30)))
        pose = PoseNED(0.0, 0.0, -1.0)
        depth = wall_depth(1.5)
        m.integrate(depth, INTR, pose)
        occ, free, _ = m.world_layers()
        assert free.any()
        # points at z = 1.5 m along a 30 deg down optical axis lie 0.25..1.6 m below the camera:
        # only the few above 1.15 m depth-of-band count, and all of them are ahead
        g = m.ego_grid(pose)
        assert g[OCC, 64:].sum() == 0

    def test_far_returns_only_clear(self) -> None:
        m = Mapper(MapConfig(max_range_m=2.0), body_from_camera())
        pose = PoseNED(0.0, 0.0, -1.0)
        m.integrate(wall_depth(5.0), INTR, pose)
        g = m.ego_grid(pose)
        assert g[OCC].sum() == 0
        assert g[FREE, 64 - 38, 64] == 1 and g[UNKNOWN, 64 - 41, 64] == 1  # cleared to ~2 m ahead

    def test_repeated_hits_saturate_and_misses_clear(self) -> None:
        cfg = exact()
        m = Mapper(cfg, body_from_camera())
        pose = PoseNED(0.0, 0.0, -1.0)
        for _ in range(20):
            m.integrate(wall_depth(3.02), INTR, pose)
        assert m.logodds.max() == pytest.approx(math.log(cfg.p_max / (1 - cfg.p_max)), rel=1e-5)
        # the wall goes away: enough misses turn its cells free (0.97 clamp -> below 0.5 in 9 misses)
        for _ in range(10):
            m.integrate(wall_depth(5.0), INTR, pose)
        g = m.ego_grid(pose)
        assert g[OCC, 3, 30:100].sum() == 0 and g[FREE, 3, 30:100].all()

    def test_defaults_mark_only_near_returns_and_keep_a_margin(self) -> None:
        cfg = MapConfig()
        pose = PoseNED(0.0, 0.0, -1.0)
        far = Mapper(cfg, body_from_camera())
        far.integrate(wall_depth(3.02), INTR, pose)
        g = far.ego_grid(pose)
        assert g[OCC].sum() == 0  # beyond hit_max_range_m: bounds free space, marks nothing
        margin_m = 0.5 * cfg.resolution_m + cfg.free_margin_per_m2 * 3.02**2
        last_free_row = int(np.nonzero(g[FREE, :, 64])[0].min())
        assert (64 - last_free_row) * cfg.resolution_m <= 3.02 - margin_m + cfg.resolution_m
        assert g[UNKNOWN, : 64 - int(3.02 / cfg.resolution_m), 64].all()  # nothing past the wall
        near = Mapper(cfg, body_from_camera())
        near.integrate(wall_depth(2.02), INTR, pose)
        rows = set(np.nonzero(near.ego_grid(pose)[OCC])[0].tolist())
        assert rows == {64 - 41}  # forward [2.0, 2.05)

    def test_local_map_message_round_trips(self) -> None:
        m = Mapper(exact(), body_from_camera())
        pose = PoseNED.from_yaw(1.0, 2.0, -1.0, 0.4)
        m.integrate(wall_depth(3.02), INTR, pose)
        msg = m.local_map(pose, Header("drone1", 7, 123))
        back = decode(encode(msg))
        assert np.array_equal(back.grid, msg.grid) and back.window_yaw_rad == pytest.approx(0.4)
        assert back.flight_down_m == pytest.approx(-1.0)

    def test_empty_map_is_all_unknown(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        g = m.ego_grid(PoseNED(0.0, 0.0, -1.0))
        assert g[UNKNOWN].all() and g[TRACK].sum() == 1


class TestRolling:
    def test_map_stays_put_in_ned_when_grid_rolls(self) -> None:
        cfg = MapConfig(world_size_m=24.0)
        m = Mapper(cfg, body_from_camera())
        m.integrate(wall_depth(3.02), INTR, PoseNED(0.0, 0.0, -1.0))
        occ0, _, origin0 = m.world_layers()
        wall_n0 = origin0[0] + (np.nonzero(occ0.any(axis=1))[0] + 0.5) * cfg.resolution_m
        for k in range(1, 16):  # fly 7.5 m south, facing north, past the re-centring threshold
            m.integrate(wall_depth(3.02 + 0.5 * k), INTR, PoseNED(-0.5 * k, 0.0, -1.0))
        occ1, _, origin1 = m.world_layers()
        assert origin1 != origin0
        wall_n1 = origin1[0] + (np.nonzero(occ1.any(axis=1))[0] + 0.5) * cfg.resolution_m
        assert np.allclose(sorted(set(np.round(wall_n1, 3))), sorted(set(np.round(wall_n0, 3))))


class TestBadInput:
    def test_wrong_size(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        with pytest.raises(MapperError, match="expected uint16"):
            m.integrate(np.zeros((240, 424), np.uint16), INTR, PoseNED(0, 0, -1))

    def test_wrong_dtype(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        with pytest.raises(MapperError):
            m.integrate(np.zeros((480, 848), np.float32), INTR, PoseNED(0, 0, -1))  # type: ignore[arg-type]

    def test_all_zero_depth_skipped(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        stats = m.integrate(np.zeros((480, 848), np.uint16), INTR, PoseNED(0, 0, -1))
        assert not stats.used and "valid" in stats.reason
        assert not m.observed.any()

    def test_nan_pose(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        with pytest.raises(MapperError, match="finite"):
            m.integrate(wall_depth(3.0), INTR, PoseNED(float("nan"), 0, -1))

    def test_bad_intrinsics(self) -> None:
        m = Mapper(MapConfig(), body_from_camera())
        with pytest.raises(MapperError, match="intrinsics"):
            m.integrate(wall_depth(3.0), Intrinsics(848, 480, 0.0, 425.0, 424.0, 240.0), PoseNED(0, 0, -1))


# --------------------------------------------------------------------------- simulated worlds


def centreline_poses(world: object, step_m: float, every: int) -> list[PoseNED]:
    """Poses along a world's centre-line every `step_m`, facing along it with a gentle yaw sway."""
    line = np.asarray(world.centerline_ne)  # type: ignore[attr-defined]
    pts = [line[0]]
    for a, b in zip(line[:-1], line[1:], strict=True):
        n = int(np.ceil(np.linalg.norm(b - a) / step_m))
        pts += [a + (b - a) * k / n for k in range(1, n + 1)]
    arr = np.array(pts)
    poses = []
    for k in range(0, len(arr) - 1, every):
        d = arr[min(k + 5, len(arr) - 1)] - arr[k]
        yaw = math.atan2(d[1], d[0]) + 0.3 * math.sin(k / 7.0)
        poses.append(PoseNED.from_yaw(float(arr[k, 0]), float(arr[k, 1]), -1.0, yaw))
    return poses


def map_against_truth(kind: str, seed: int, cfg: MapConfig) -> dict[str, float]:
    """Fly a simulated D435 (noise on) along the world's centre-line, then score the map.

    Truth is the world's occupancy of every 5 cm slice in the height band (the mapper's obstacles).
    - precision: mapped occupied cells with a true occupied cell within one cell (8-neighbourhood);
    - recall: true wall-surface cells (occupied, 4-adjacent to a seen true-free cell, within
      hit_max_range_m of a camera position) with a mapped occupied cell within one cell;
    - free_in_wall: mapped free cells inside an obstacle at the flight height (the cell and its
      4 neighbours have their centres inside: a cell on an obstacle's edge may be half free);
    - free_on_wall_edge: mapped free cells whose centre alone is inside (reported, not asserted).
    """
    from scipy import ndimage

    from common.config import CameraConfig
    from sim.depth_camera import DepthCamera
    from sim.world_gen import generate_world

    world = generate_world(kind, seed)
    camera = DepthCamera(world, CameraConfig(), body_from_camera())
    mapper = Mapper(cfg, body_from_camera())
    rng = np.random.default_rng(seed)
    poses = centreline_poses(world, 0.1, 3)
    for pose in poses:
        assert mapper.integrate(camera.render(pose, rng), camera.intrinsics, pose).used
    occ, free, (on, oe) = mapper.world_layers()
    res = cfg.resolution_m

    def truth_at(height_m: float) -> np.ndarray:
        grid, (gn, ge) = world.occupancy(height_m, res)
        out = np.zeros_like(occ)
        ii, jj = np.nonzero(grid)
        mi, mj = ii + int(round((gn - on) / res)), jj + int(round((ge - oe) / res))
        ok = (mi >= 0) & (mi < occ.shape[0]) & (mj >= 0) & (mj < occ.shape[1])
        out[mi[ok], mj[ok]] = True
        return out

    at_height = truth_at(cfg.flight_height_m)
    band = np.zeros_like(occ)
    for h in np.arange(-cfg.height_band_m / 2, cfg.height_band_m / 2 + 1e-9, 0.05) + cfg.flight_height_m:
        band |= truth_at(float(h))
    ring = np.ones((3, 3), bool)
    cross = ndimage.generate_binary_structure(2, 1)
    seen_free_truth = (free | occ) & ~band
    i_idx, j_idx = np.indices(occ.shape)
    near_camera = np.zeros_like(occ)
    for p in poses:
        near_camera |= (
            np.hypot(on + (i_idx + 0.5) * res - p.north_m, oe + (j_idx + 0.5) * res - p.east_m) <= cfg.hit_max_range_m
        )
    surface = band & ndimage.binary_dilation(seen_free_truth, cross) & near_camera
    precision = float((occ & ndimage.binary_dilation(band, ring)).sum() / max(occ.sum(), 1))
    recall = float((surface & ndimage.binary_dilation(occ, ring)).sum() / max(surface.sum(), 1))
    inside = ndimage.binary_erosion(at_height, cross, border_value=1)
    return {
        "precision": precision,
        "recall": recall,
        "free_in_wall": float((free & inside).sum()),
        "free_on_wall_edge": float((free & at_height & ~inside).sum()),
        "occupied_cells": float(occ.sum()),
        "surface_cells": float(surface.sum()),
        "frames": float(len(poses)),
    }


@pytest.mark.parametrize(("kind", "seed"), [("corridor_L", 3), ("clutter", 3)])
def test_map_matches_world_truth(kind: str, seed: int) -> None:
    scores = map_against_truth(kind, seed, MapConfig())
    print(f"{kind} seed {seed}: {scores}")  # the figures for the report (pytest -s)
    assert scores["surface_cells"] > 200 and scores["occupied_cells"] > 200  # a real map, not an empty one
    assert scores["precision"] >= 0.95
    assert scores["recall"] >= 0.95
    assert scores["free_in_wall"] == 0
