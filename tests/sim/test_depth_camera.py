"""Simulated depth camera: analytic distances, intrinsics, the noise model, and the render benchmark."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.config import CameraConfig
from common.frames import PoseNED, body_from_camera
from sim.depth_camera import CameraError, DepthCamera, intrinsics_from_config
from sim.world import World
from sim.world_gen import generate_world

WALL_N = 3.0
# a wall across the view at north = 3 m, no floor or ceiling: every pixel sees the wall
WALL = World(boxes=[[WALL_N, WALL_N + 0.2, -50.0, 50.0, -50.0, 50.0]], floor=False, ceiling_height_m=None)
QUIET = dict(noise=True, edge_dropout=0.0, random_dropout=0.0, grazing_max_deg=89.9)


def _cam(world: World = WALL, pitch_rad: float = 0.0, **kw: object) -> DepthCamera:
    cfg = dataclasses.replace(CameraConfig(width_px=160, height_px=120, noise=False), **kw)
    return DepthCamera(world, cfg, body_from_camera(pitch_rad))


class TestAnalytic:
    def test_fronto_parallel_wall(self) -> None:
        cam = _cam()
        depth = cam.render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0))
        assert depth.dtype == np.uint16 and depth.shape == (120, 160)
        assert np.abs(depth * 0.001 - WALL_N).max() < 0.01  # z-depth of a plane facing the camera is constant

    def test_yawed_pose_and_offset(self) -> None:
        world = World(boxes=[[-50, 50, 2.5, 2.7, -50, 50]], floor=False, ceiling_height_m=None)
        cam = _cam(world)
        depth = cam.render(PoseNED.from_yaw(1.0, 0.5, -1.0, math.pi / 2))  # facing east, wall 2.0 m ahead
        assert np.abs(depth * 0.001 - 2.0).max() < 0.01

    def test_floor_rows(self) -> None:
        """Looking level from 1 m up, pixel row v sees the floor at z = 1 / ((v - cy) / fy)."""
        world = World(boxes=np.zeros((0, 6)), floor=True, ceiling_height_m=None)
        cam = _cam(world, max_range_m=20.0)
        k = cam.intrinsics
        depth = cam.render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.3))
        rows = np.arange(k.height_px)
        below = rows > k.cy_px + 5
        expected = 1.0 / ((rows[below] - k.cy_px) / k.fy_px)
        got = depth[below, k.width_px // 2] * 0.001
        assert np.abs(got - expected).max() < 0.01
        assert (depth[rows < k.cy_px] == 0).all()  # sky: no return

    def test_pitch_up_sees_the_wall_farther_up(self) -> None:
        level = _cam().render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0))
        pitched = _cam(pitch_rad=0.3).render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0))
        # a pitched camera sees the vertical wall obliquely: z-depth varies from row to row
        assert np.ptp(pitched[:, 80].astype(float)) > 100 and np.ptp(level[:, 80].astype(float)) <= 1

    def test_range_limits(self) -> None:
        assert (_cam(max_range_m=2.5).render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)) == 0).all()
        assert (_cam(min_range_m=3.5, max_range_m=8.0).render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)) == 0).all()

    def test_depth_scale(self) -> None:
        depth = _cam(depth_scale_m=0.0001, max_range_m=6.0).render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0))
        assert np.abs(depth * 0.0001 - WALL_N).max() < 0.001


class TestIntrinsics:
    @pytest.mark.parametrize("preset, hfov", [("d435", 87.0), ("d415", 65.0)])
    def test_presets(self, preset: str, hfov: float) -> None:
        k = intrinsics_from_config(CameraConfig(preset=preset))
        assert (k.width_px, k.height_px) == (848, 480)
        assert math.degrees(2 * math.atan(k.width_px / 2 / k.fx_px)) == pytest.approx(hfov, abs=0.01)
        assert k.cx_px == 423.5 and k.depth_scale_m == 0.001

    @pytest.mark.parametrize(
        "kw", [{"preset": "d999"}, {"width_px": 0}, {"hfov_deg": 200.0}, {"min_range_m": 9.0}, {"max_range_m": 100.0}]
    )
    def test_bad_config(self, kw: dict) -> None:
        with pytest.raises(CameraError):
            intrinsics_from_config(dataclasses.replace(CameraConfig(), **kw))

    def test_noise_needs_rng(self) -> None:
        with pytest.raises(CameraError, match="Generator"):
            _cam(noise=True).render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0))


class TestNoise:
    @pytest.mark.parametrize("wall_m", [1.5, 4.0])
    def test_sigma_matches_model(self, wall_m: float) -> None:
        world = World(boxes=[[wall_m, wall_m + 0.2, -50, 50, -50, 50]], floor=False, ceiling_height_m=None)
        cfg = dataclasses.replace(CameraConfig(width_px=200, height_px=150), **QUIET)
        cam = DepthCamera(world, cfg, body_from_camera(0.0))
        err = cam.render(PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0), np.random.default_rng(0)) * 0.001 - wall_m
        sigma = cfg.noise_rel * wall_m + cfg.noise_stereo_per_m * wall_m**2
        assert err.std() == pytest.approx(math.sqrt(sigma**2 + 0.001**2 / 12), rel=0.05)
        assert abs(err.mean()) < 5 * sigma / math.sqrt(err.size) + 0.0005

    def test_random_dropout_rate(self) -> None:
        cfg = dataclasses.replace(CameraConfig(width_px=200, height_px=150), **{**QUIET, "random_dropout": 0.1})
        depth = DepthCamera(WALL, cfg, body_from_camera(0.0)).render(
            PoseNED.from_yaw(0, 0, -1, 0), np.random.default_rng(1)
        )
        assert (depth == 0).mean() == pytest.approx(0.1, abs=0.01)

    def test_grazing_surfaces_drop(self) -> None:
        """A wall running along the view: pixels that see it beyond grazing_max_deg return nothing."""
        world = World(boxes=[[-1, 50, 0.5, 0.7, -50, 50]], floor=False, ceiling_height_m=None)
        cfg = dataclasses.replace(
            CameraConfig(width_px=160, height_px=120), **{**QUIET, "grazing_max_deg": 75.0, "max_range_m": 60.0}
        )
        cam = DepthCamera(world, cfg, body_from_camera(0.0))
        pose = PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)
        z, cos_inc = cam.render_metric(pose)
        depth = cam.render(pose, np.random.default_rng(2))
        hit = np.isfinite(z) & (z < 60.0)
        grazing = hit & (cos_inc < math.cos(math.radians(75.0)))
        facing = hit & (cos_inc > math.cos(math.radians(70.0)))
        assert grazing.sum() > 100 and facing.sum() > 100
        assert (depth[grazing] == 0).all() and (depth[facing] > 0).all()

    def test_edges_drop(self) -> None:
        """A pillar in front of the wall: its silhouette pixels lose data at edge_dropout's rate."""
        pillar = [[1.5, 1.7, -0.1, 0.1, -50, 50]]
        world = World(boxes=np.concatenate([WALL.boxes, pillar]), floor=False, ceiling_height_m=None)
        cfg = dataclasses.replace(CameraConfig(width_px=160, height_px=120), **{**QUIET, "edge_dropout": 1.0})
        depth = DepthCamera(world, cfg, body_from_camera(0.0)).render(
            PoseNED.from_yaw(0, 0, -1, 0), np.random.default_rng(3)
        )
        zero_cols = np.nonzero((depth == 0).all(axis=0))[0]
        assert len(zero_cols) >= 2  # both silhouette edges, full height
        assert (depth == 0).mean() < 0.1

    def test_same_seed_same_image(self) -> None:
        cam = _cam(noise=True)
        pose = PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)
        a = cam.render(pose, np.random.default_rng(7))
        b = cam.render(pose, np.random.default_rng(7))
        c = cam.render(pose, np.random.default_rng(8))
        assert np.array_equal(a, b) and not np.array_equal(a, c)


class TestTiling:
    @pytest.mark.parametrize("kind", ["maze", "hall_pillars", "clutter", "rooms"])
    def test_tiles_match_per_pixel_rays(self, kind: str) -> None:
        """Plane-filled tiles give what casting every pixel gives, obstacles and edges included."""
        world = generate_world(kind, 1)
        cfg = CameraConfig(width_px=424, height_px=240)
        tiled = DepthCamera(world, cfg, body_from_camera(0.15))
        exact = DepthCamera(world, cfg, body_from_camera(0.15), scene=tiled.scene, tile_px=1)
        assert tiled.tile_px == 8
        rng = np.random.default_rng(5)
        line = world.centerline_ne
        for i in range(6):
            p = line[i % (len(line) - 1)] + rng.random() * (line[i % (len(line) - 1) + 1] - line[i % (len(line) - 1)])
            pose = PoseNED.from_yaw(float(p[0]), float(p[1]), -1.0, float(rng.uniform(-math.pi, math.pi)))
            za, ca = tiled.render_metric(pose)
            zb, cb = exact.render_metric(pose)
            assert np.array_equal(np.isfinite(za), np.isfinite(zb))
            fin = np.isfinite(zb)
            assert np.abs(za[fin] - zb[fin]).max() < 1e-3
            assert np.abs(ca[fin] - cb[fin]).max() < 1e-3


@pytest.mark.bench
@pytest.mark.parametrize(
    "size, tile",
    [((848, 480), None), ((848, 480), 1), ((424, 240), None), ((424, 240), 1)],
    ids=["848x480", "848x480-every-pixel", "424x240", "424x240-every-pixel"],
)
def test_bench_render(benchmark, size: tuple[int, int], tile: int | None) -> None:  # type: ignore[no-untyped-def]
    """Frames/s of a full noisy render in a maze on one thread; compare with the 30 Hz camera rate."""
    world = generate_world("maze", 0)
    cam = DepthCamera(
        world, CameraConfig(width_px=size[0], height_px=size[1]), body_from_camera(0.0), nthreads=1, tile_px=tile
    )
    rng = np.random.default_rng(0)
    poses = [PoseNED.from_yaw(0.1 * i, 0.02 * i, -1.0, 0.05 * i) for i in range(10)]
    state = {"i": 0}

    def render() -> np.ndarray:
        state["i"] += 1
        return cam.render(poses[state["i"] % len(poses)], rng)

    depth = benchmark(render)
    assert depth.shape == (size[1], size[0]) and (depth > 0).mean() > 0.5
    if benchmark.stats is not None:
        fps = 1.0 / benchmark.stats.stats.mean
        benchmark.extra_info.update(frames_per_s=fps, ratio_to_30hz=fps / 30.0)
