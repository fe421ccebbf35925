"""Benchmark: per-frame mapping cost at 848 x 480 against a naive reference, as a ratio to the frame period.

Run: `pytest tests/onboard/test_mapper_bench.py -m bench --benchmark-enable` (pin one core with
`taskset -c 0` for the issue's one-core figure). Both benchmarks integrate the same simulated D435
frames; `extra_info` carries the median as a fraction of the 33.3 ms period of a 30 Hz camera.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest

from common.config import CameraConfig, MapConfig
from common.frames import PoseNED, body_from_camera
from common.realsense import Intrinsics
from onboard.mapper import Mapper, band_segments, pixel_rays

FRAME_PERIOD_S = 1.0 / 30.0


@pytest.fixture(scope="module")
def frames() -> tuple[list[np.ndarray], list[PoseNED], Intrinsics]:
    from sim.depth_camera import DepthCamera
    from sim.world_gen import generate_world

    world = generate_world("rooms", 3)
    camera = DepthCamera(world, CameraConfig(), body_from_camera())
    rng = np.random.default_rng(0)
    line = np.asarray(world.centerline_ne)
    poses = []
    for k in range(8):  # along the first leg of the centre-line, turning a little
        p = line[0] + (line[1] - line[0]) * (0.1 + 0.08 * k)
        d = line[1] - line[0]
        poses.append(PoseNED.from_yaw(float(p[0]), float(p[1]), -1.0, math.atan2(d[1], d[0]) + 0.2 * math.sin(k)))
    depths = [camera.render(p, rng) for p in poses]
    assert depths[0].shape == (480, 848)
    return depths, poses, camera.intrinsics


def reference_integrate(mapper: Mapper, depth: np.ndarray, intr: Intrinsics, pose: PoseNED, chunk: int = 40000) -> None:
    """The textbook insertion: every pixel, its own free ray sampled every half cell, no binning."""
    cfg = mapper.cfg
    rays, ray_len = pixel_rays(intr, 1)
    z = depth.ravel().astype(np.float32) * np.float32(intr.depth_scale_m)
    valid = z > 0
    rays, ray_len, z = rays[valid], ray_len[valid], z[valid]
    z_max = np.float32(cfg.max_range_m) / ray_len
    far = z > z_max
    z = np.minimum(z, z_max)
    mapper._recentre(pose.north_m, pose.east_m)
    t = pose.matrix() @ mapper.body_from_camera
    pts = ((rays * z[:, None]) @ t[:3, :3].T.astype(np.float32) + t[:3, 3].astype(np.float32)).astype(np.float32)
    r_in, r_out, inside = band_segments(pts, t[:3, 3], mapper.band_down_m)
    lo, hi = mapper.band_down_m
    ret = inside & ~far & (pts[:, 2] >= lo) & (pts[:, 2] <= hi)
    hit = ret & (z * ray_len <= cfg.hit_max_range_m)
    occ = mapper._cell_index(pts[hit, :2])
    cam = t[:3, 3].astype(np.float32)
    step = np.float32(0.5 * cfg.resolution_m)
    free_parts = []
    idx = np.flatnonzero(inside)
    for s in range(0, idx.size, chunk):
        i = idx[s : s + chunk]
        d_ne = pts[i, :2] - cam[:2]
        h = np.maximum(np.hypot(d_ne[:, 0], d_ne[:, 1]), np.float32(1e-6))
        stop = r_out[i] - np.where(
            ret[i], np.float32(0.5 * cfg.resolution_m) + np.float32(cfg.free_margin_per_m2) * r_out[i] ** 2, 0
        )
        n = np.maximum(np.ceil((stop - r_in[i]) / step).astype(np.intp), 0)
        ray = np.repeat(np.arange(i.size), n)
        k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        r = r_in[i][ray] + k * step
        free_parts.append(mapper._cell_index(cam[:2] + (d_ne[ray] / h[ray, None]) * r[:, None]))
    free = np.concatenate(free_parts) if free_parts else np.zeros(0, np.intp)
    flat_l = mapper.logodds.reshape(-1)
    mark = np.zeros(flat_l.size, bool)
    mark[occ] = True
    free = free[~mark[free]]
    flat_l[free] = np.clip(flat_l[free] + mapper.l_miss, mapper.l_min, mapper.l_max)
    flat_l[occ] = np.clip(flat_l[occ] + mapper.l_hit, mapper.l_min, mapper.l_max)
    mapper.observed.reshape(-1)[free] = True
    mapper.observed.reshape(-1)[occ] = True


def _cycle(frames: tuple[list[np.ndarray], list[PoseNED], Intrinsics]) -> Iterator[tuple[np.ndarray, PoseNED]]:
    depths, poses, _ = frames
    return itertools.cycle(list(zip(depths, poses, strict=True)))


def _report(benchmark: object) -> None:
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # None under --benchmark-disable
        median_s = stats.stats.median
        benchmark.extra_info["median_ms"] = round(median_s * 1e3, 3)  # type: ignore[attr-defined]
        benchmark.extra_info["ratio_to_frame_period"] = round(median_s / FRAME_PERIOD_S, 4)  # type: ignore[attr-defined]


@pytest.mark.bench
def test_bench_mapper_frame(benchmark: object, frames: tuple[list[np.ndarray], list[PoseNED], Intrinsics]) -> None:
    mapper = Mapper(MapConfig(), body_from_camera())
    it = _cycle(frames)
    intr = frames[2]

    def one() -> None:
        depth, pose = next(it)
        mapper.integrate(depth, intr, pose)

    benchmark.pedantic(one, rounds=80, warmup_rounds=8)  # type: ignore[attr-defined]
    _report(benchmark)
    assert mapper.world_layers()[0].any()


@pytest.mark.bench
def test_bench_reference_frame(benchmark: object, frames: tuple[list[np.ndarray], list[PoseNED], Intrinsics]) -> None:
    mapper = Mapper(MapConfig(), body_from_camera())
    it = _cycle(frames)
    intr = frames[2]

    def one() -> None:
        depth, pose = next(it)
        reference_integrate(mapper, depth, intr, pose)

    benchmark.pedantic(one, rounds=5, warmup_rounds=1)  # type: ignore[attr-defined]
    _report(benchmark)
    assert mapper.world_layers()[0].any()


def test_reference_agrees_with_mapper(frames: tuple[list[np.ndarray], list[PoseNED], Intrinsics]) -> None:
    """The fast path must map what the textbook insertion maps (it is a faster route, not a new model)."""
    depths, poses, intr = frames
    fast, ref = Mapper(MapConfig(), body_from_camera()), Mapper(MapConfig(), body_from_camera())
    for depth, pose in zip(depths[:2], poses[:2], strict=True):
        fast.integrate(depth, intr, pose)
        reference_integrate(ref, depth, intr, pose)
    occ_f, free_f, _ = fast.world_layers()
    occ_r, free_r, _ = ref.world_layers()
    from scipy import ndimage

    near_r = ndimage.binary_dilation(occ_r, np.ones((3, 3), bool))
    assert (occ_f & near_r).sum() >= 0.95 * occ_f.sum()
    assert (free_f & free_r).sum() >= 0.9 * free_f.sum()  # every free cell of the fast path, nearly
