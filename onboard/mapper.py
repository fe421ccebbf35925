"""Fixed-height occupancy mapper: depth + pose -> log-odds world grid -> heading-aligned ego window.

Pure code, no I/O. One depth frame is integrated in four vectorised steps:

1. Back-project every `pixel_stride`-th row and column (4 at 848 x 480: ~25k of 407k pixels; one step
   is ~0.009 rad, about one 5 cm cell at 6 m, so the slice loses nothing the grid could hold).
2. Transform camera -> body -> NED and intersect each pixel's ray with the height band around the
   flight height: the horizontal range where it enters/leaves the band, and whether it ends in the
   band (an obstacle hit). Returns beyond `max_range_m` are cut there and clear free space only;
   returns beyond `hit_max_range_m` bound free space but mark no cell (stereo error grows with z^2:
   a D435's error passes half a 5 cm cell near 2.5 m; what is farther is marked when the vehicle
   comes closer, and the world grid keeps it when the vehicle turns away).
   For the same reason free space stops `free_margin_per_m2` * range^2 (plus half a cell) short
   of a return, so one far, noisy reading never clears a cell inside a wall.
3. Free space is cast per world bearing bin rather than per pixel: all pixels whose rays fall in a
   bin of one cell at max range share one horizontal ray, cleared up to the *nearest* hit in that
   bin (conservative: a ray never clears past an obstacle any pixel of the bin saw) or, with no hit,
   to the farthest point the rays stayed in the band. ~750 bins of <= 240 samples replace ~25k
   per-pixel rays; this is what keeps a frame well under 10 ms on one core.
4. OctoMap update rule: each cell changes at most once per frame, hits win over misses, log-odds
   clamped. The world grid is world-fixed and rolls (shifts by whole cells) to keep the vehicle
   away from its edges.

The ego window (row 0 = far forward edge, col 0 = far left, vehicle at the centre, see common.frames)
is cut by nearest-cell lookup into occupied / free / unknown one-hot channels plus the track channel:
the cells the vehicle passed through, from a position history kept every `resolution_m` of travel.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import astuple, dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from common.config import MapConfig
from common.frames import FloatArray, GridSpec, PoseNED, WindowPose
from common.messages import MAP_CLASSES, GridChannel, Header, LocalMap
from common.realsense import Intrinsics

_Grid = TypeVar("_Grid", bound=np.ndarray[Any, Any])


class MapperError(ValueError):
    """A depth frame the mapper cannot use (wrong size or dtype, bad intrinsics, non-finite pose)."""


def check_intrinsics(intr: Intrinsics) -> None:
    """Raise MapperError for intrinsics no depth image can have."""
    values = (intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px, intr.depth_scale_m)
    if not all(math.isfinite(v) for v in values) or intr.fx_px <= 0 or intr.fy_px <= 0 or intr.depth_scale_m <= 0:
        raise MapperError(f"bad intrinsics {intr}")
    if intr.width_px < 1 or intr.height_px < 1:
        raise MapperError(f"bad image size {intr.width_px}x{intr.height_px}")


@dataclass
class FrameStats:
    """What one integration did, for counters and tests."""

    used: bool
    reason: str = ""
    hits: int = 0
    free_cells: int = 0
    occupied_cells: int = 0


def logodds(p: float) -> float:
    return math.log(p / (1.0 - p))


# --------------------------------------------------------------------------- pure steps


def pixel_rays(intr: Intrinsics, stride: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Camera-frame rays (h*w, 3) with z = 1 of the pixels depth[stride//2::stride, stride//2::stride],
    and their Euclidean length per unit z (h*w,)."""
    rows = np.arange(stride // 2, intr.height_px, stride)
    cols = np.arange(stride // 2, intr.width_px, stride)
    x = (cols.astype(np.float32) - np.float32(intr.cx_px)) / np.float32(intr.fx_px)
    y = (rows.astype(np.float32) - np.float32(intr.cy_px)) / np.float32(intr.fy_px)
    xx, yy = np.meshgrid(x, y)
    rays = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size, np.float32)], axis=1)
    return rays, np.linalg.norm(rays, axis=1).astype(np.float32)


def band_segments(
    points_ned: NDArray[np.float32], camera_ned: FloatArray, band_down_m: tuple[float, float]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """Where each camera->point segment lies inside the height band.

    points_ned (N, 3), camera_ned (3,), band (down_lo, down_hi). Returns horizontal ranges from the
    camera r_in (N,), r_out (N,) of the part inside the band, and `inside` (N,): the segment crosses it.
    """
    lo, hi = band_down_m
    d0 = np.float32(camera_ned[2])
    dd = points_ned[:, 2] - d0
    flat = np.abs(dd) < 1e-6
    safe = np.where(flat, np.float32(1.0), dd)
    s_a = (np.float32(lo) - d0) / safe
    s_b = (np.float32(hi) - d0) / safe
    s_in = np.clip(np.minimum(s_a, s_b), 0.0, 1.0)
    s_out = np.clip(np.maximum(s_a, s_b), 0.0, 1.0)
    cam_in_band = lo <= float(d0) <= hi
    s_in = np.where(flat, np.float32(0.0 if cam_in_band else 1.0), s_in)
    s_out = np.where(flat, np.float32(1.0 if cam_in_band else 0.0), s_out)
    h = np.hypot(points_ned[:, 0] - np.float32(camera_ned[0]), points_ned[:, 1] - np.float32(camera_ned[1]))
    return (s_in * h).astype(np.float32), (s_out * h).astype(np.float32), s_out > s_in


def bearing_bins(
    bearing_rad: NDArray[np.float32],
    r_in: NDArray[np.float32],
    r_out: NDArray[np.float32],
    ret: NDArray[np.bool_],
    n_bins: int,
) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]]:
    """Reduce per-pixel band segments (N,) to one free ray per bearing bin.

    Each bin's ray follows one of its pixels exactly (aiming at the bin centre instead would let a
    ray grazing a wall cut into it): the nearest return in the band (`ret`) or, with none, the
    pixel that stayed in the band farthest. Returns that pixel's index (B,), the ray's start (the
    bin's nearest band entry) and end (B,) horizontal ranges, for the bins with a ray.
    """
    width = 2.0 * math.pi / n_bins
    b = np.floor((bearing_rad + np.float32(math.pi)) / np.float32(width)).astype(np.intp)
    np.clip(b, 0, n_bins - 1, out=b)
    # one sort picks both cases: returns by range (< 1e6), then the rest by decreasing reach
    key = np.where(ret, r_out, np.float32(1e6) - r_out)
    order = np.lexsort((key, b))
    b_sorted = b[order]
    first = np.ones(order.size, np.bool_)
    first[1:] = b_sorted[1:] != b_sorted[:-1]
    pick = order[first]
    start = np.full(n_bins, np.inf, np.float32)
    np.minimum.at(start, b, r_in)
    start_p, end_p = start[b_sorted[first]], r_out[pick]
    keep = end_p > start_p
    return pick[keep], start_p[keep], end_p[keep]


def ray_cells(
    origin_ne: tuple[float, float],
    direction_ne: NDArray[np.float32],
    start_m: NDArray[np.float32],
    end_m: NDArray[np.float32],
    step_m: float,
    stop_short_m: NDArray[np.floating] | float,
) -> NDArray[np.float32]:
    """Sample points (M, 2) north/east every step_m along rays (unit directions (B, 2)) from start
    to end - stop_short (B,) metres from origin."""
    stop = end_m - np.asarray(stop_short_m, np.float32)
    counts = np.maximum(np.ceil((stop - start_m) / np.float32(step_m)).astype(np.intp), 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros((0, 2), np.float32)
    ray = np.repeat(np.arange(start_m.size), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(total) - np.repeat(first, counts)
    r = (start_m[ray] + k.astype(np.float32) * np.float32(step_m))[:, None]
    return np.asarray(origin_ne, np.float32) + r * direction_ne[ray]


def window_offsets(spec: GridSpec) -> tuple[FloatArray, FloatArray]:
    """Forward and right offsets (rows, cols) in metres of every ego-window cell centre from the vehicle."""
    r = np.arange(spec.rows) + 0.5
    c = np.arange(spec.cols) + 0.5
    forward = (spec.rows / 2.0 - r) * spec.resolution_m
    right = (c - spec.cols / 2.0) * spec.resolution_m
    f, rr = np.meshgrid(forward, right, indexing="ij")
    return f, rr


def cut_window(
    logodds_grid: NDArray[np.float32],
    observed: NDArray[np.bool_],
    origin_ne_m: tuple[float, float],
    resolution_m: float,
    window: WindowPose,
    spec: GridSpec,
    threshold_logodds: float,
) -> NDArray[np.uint8]:
    """Heading-aligned ego window (3, rows, cols) one-hot occupied / free / unknown from a world grid.

    World grid index (i, j): i along north, j along east, cell (i, j) spans
    [origin + i * res, origin + (i + 1) * res). Cells outside the world grid are unknown.
    """
    f, r = window_offsets(spec)
    c, s = math.cos(window.yaw_rad), math.sin(window.yaw_rad)
    north = window.north_m + c * f - s * r
    east = window.east_m + s * f + c * r
    i = np.floor((north - origin_ne_m[0]) / resolution_m).astype(np.intp)
    j = np.floor((east - origin_ne_m[1]) / resolution_m).astype(np.intp)
    inside = (i >= 0) & (i < logodds_grid.shape[0]) & (j >= 0) & (j < logodds_grid.shape[1])
    ii, jj = np.where(inside, i, 0), np.where(inside, j, 0)
    lo = logodds_grid[ii, jj]
    seen = observed[ii, jj] & inside
    out = np.zeros((3, spec.rows, spec.cols), np.uint8)
    out[GridChannel.OCCUPIED] = seen & (lo > threshold_logodds)
    out[GridChannel.FREE] = seen & (lo < threshold_logodds)
    out[GridChannel.UNKNOWN] = 1 - out[GridChannel.OCCUPIED] - out[GridChannel.FREE]
    return out


def rasterise_track(track_ne_m: FloatArray, window: WindowPose, spec: GridSpec) -> NDArray[np.uint8]:
    """Track channel (rows, cols): 1 in every cell the polyline track_ne_m (N, 2) passes through."""
    out = np.zeros((spec.rows, spec.cols), np.uint8)
    pts = np.asarray(track_ne_m, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return out
    if pts.shape[0] > 1:  # densify every segment at a quarter cell so no cell along it is skipped
        seg = np.diff(pts, axis=0)
        n = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / (0.25 * spec.resolution_m)).astype(np.intp), 1)
        idx = np.repeat(np.arange(seg.shape[0]), n)
        t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
        pts = np.concatenate([pts[idx] + seg[idx] * t[:, None], pts[-1:]])
    dn = pts[:, 0] - window.north_m
    de = pts[:, 1] - window.east_m
    c, s = math.cos(window.yaw_rad), math.sin(window.yaw_rad)
    row = np.floor(spec.rows / 2.0 - (c * dn + s * de) / spec.resolution_m).astype(np.intp)
    col = np.floor(spec.cols / 2.0 + (-s * dn + c * de) / spec.resolution_m).astype(np.intp)
    ok = (row >= 0) & (row < spec.rows) & (col >= 0) & (col < spec.cols)
    out[row[ok], col[ok]] = 1
    return out


# --------------------------------------------------------------------------- the mapper


class Mapper:
    """Rolling world-fixed log-odds grid at one flight height, fed with depth frames and poses."""

    def __init__(self, cfg: MapConfig, body_from_camera: FloatArray, flight_down_m: float | None = None) -> None:
        if cfg.pixel_stride < 1 or cfg.resolution_m <= 0 or cfg.max_range_m <= 0:
            raise MapperError("map.pixel_stride, resolution_m and max_range_m must be positive")
        self.cfg = cfg
        self.spec = GridSpec(cfg.rows, cfg.cols, cfg.resolution_m)
        self.body_from_camera = np.asarray(body_from_camera, dtype=np.float64)
        self.flight_down_m = -cfg.flight_height_m if flight_down_m is None else flight_down_m
        self.band_down_m = (self.flight_down_m - cfg.height_band_m / 2.0, self.flight_down_m + cfg.height_band_m / 2.0)
        self.n_cells = max(int(round(cfg.world_size_m / cfg.resolution_m)), 1)
        self.l_hit = np.float32(logodds(cfg.p_hit))
        self.l_miss = np.float32(logodds(cfg.p_miss))
        self.l_min = np.float32(logodds(cfg.p_min))
        self.l_max = np.float32(logodds(cfg.p_max))
        self.threshold = logodds(cfg.p_occupied)
        # one bin spans one cell at max range, so neighbouring bins' rays never skip a cell there
        self.n_bins = int(math.ceil(2.0 * math.pi * cfg.max_range_m / cfg.resolution_m))
        self._rays_key: tuple[object, ...] | None = None
        self._rays: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
        self.track: deque[tuple[float, float]] = deque(maxlen=cfg.track_length)
        self.reset()

    def reset(self) -> None:
        """Forget everything (e.g. after a VIO reset)."""
        self.logodds = np.zeros((self.n_cells, self.n_cells), np.float32)
        self.observed = np.zeros((self.n_cells, self.n_cells), np.bool_)
        self._mark = np.zeros(self.n_cells * self.n_cells, np.bool_)  # scratch, all False between frames
        self.origin_ne_m: tuple[float, float] | None = None
        self.track.clear()

    # ----------------------------------------------------------------- world grid bookkeeping

    def _recentre(self, north_m: float, east_m: float) -> None:
        """Place (or roll) the world grid so that the vehicle stays far enough from its edges."""
        res = self.cfg.resolution_m
        half = self.n_cells * res / 2.0
        if self.origin_ne_m is None:
            self.origin_ne_m = (math.floor(north_m / res) * res - half, math.floor(east_m / res) * res - half)
            return
        margin = self.cfg.max_range_m + math.hypot(self.spec.rows, self.spec.cols) * res / 2.0
        dn = north_m - (self.origin_ne_m[0] + half)
        de = east_m - (self.origin_ne_m[1] + half)
        if max(abs(dn), abs(de)) <= max(half - margin, 0.0):
            return
        si, sj = int(round(dn / res)), int(round(de / res))
        self.logodds = _shift(self.logodds, si, sj, 0.0)
        self.observed = _shift(self.observed, si, sj, False)
        self.origin_ne_m = (self.origin_ne_m[0] + si * res, self.origin_ne_m[1] + sj * res)

    def _cell_index(self, ne: NDArray[np.float32]) -> NDArray[np.intp]:
        """Flat world-grid indices of the in-bounds points of ne (M, 2)."""
        assert self.origin_ne_m is not None
        res = self.cfg.resolution_m
        i = np.floor((ne[:, 0] - np.float32(self.origin_ne_m[0])) / np.float32(res)).astype(np.intp)
        j = np.floor((ne[:, 1] - np.float32(self.origin_ne_m[1])) / np.float32(res)).astype(np.intp)
        ok = (i >= 0) & (i < self.n_cells) & (j >= 0) & (j < self.n_cells)
        return i[ok] * self.n_cells + j[ok]

    # ----------------------------------------------------------------- integration

    def integrate(self, depth: NDArray[np.uint16], intr: Intrinsics, pose: PoseNED) -> FrameStats:
        """Integrate one depth frame (height, width) taken at `pose`. Raises MapperError on unusable input."""
        check_intrinsics(intr)
        if (
            not isinstance(depth, np.ndarray)
            or depth.dtype != np.uint16
            or depth.shape != (intr.height_px, intr.width_px)
        ):
            shape = getattr(depth, "shape", None)
            raise MapperError(
                f"depth: {getattr(depth, 'dtype', type(depth))} {shape}, "
                f"expected uint16 {(intr.height_px, intr.width_px)}"
            )
        position = pose.position
        if not np.all(np.isfinite(position)) or not np.all(np.isfinite(pose.q_wxyz)):
            raise MapperError("pose is not finite")
        cfg = self.cfg
        key = (*astuple(intr), cfg.pixel_stride)
        if self._rays_key != key:
            self._rays = pixel_rays(intr, cfg.pixel_stride)
            self._rays_key = key
        assert self._rays is not None
        rays, ray_len = self._rays
        k = cfg.pixel_stride
        z = depth[k // 2 :: k, k // 2 :: k].ravel().astype(np.float32) * np.float32(intr.depth_scale_m)
        valid = z > 0
        if np.count_nonzero(valid) < cfg.min_valid_fraction * z.size:
            return FrameStats(False, "too few valid depth pixels")
        if cfg.clear_no_return:
            z = np.where(valid, z, np.float32(np.inf))
        else:
            rays, ray_len, z = rays[valid], ray_len[valid], z[valid]
        # cut returns at max range (Euclidean): beyond it a pixel only says "free up to max range"
        z_max = np.float32(cfg.max_range_m) / ray_len
        far = z > z_max
        z = np.minimum(z, z_max)

        self._recentre(float(position[0]), float(position[1]))
        world_from_camera = pose.matrix() @ self.body_from_camera
        rot = world_from_camera[:3, :3].astype(np.float32)
        cam = world_from_camera[:3, 3]
        # camera rays have z = 1, so point = (R @ ray) * z + cam; column-wise is faster than (N,3) @ (3,3)
        rx, ry = rays[:, 0], rays[:, 1]
        pts = np.empty((z.size, 3), np.float32)
        for axis in range(3):
            pts[:, axis] = (rot[axis, 0] * rx + rot[axis, 1] * ry + rot[axis, 2]) * z + np.float32(cam[axis])

        r_in, r_out, inside = band_segments(pts, cam, self.band_down_m)
        sel = np.flatnonzero(inside)
        pts_s, r_in, r_out = pts[sel], r_in[sel], r_out[sel]
        # a return in the band bounds its bin's free ray; it marks a cell only within hit_max_range_m
        ret = ~far[sel] & (pts_s[:, 2] >= self.band_down_m[0]) & (pts_s[:, 2] <= self.band_down_m[1])
        hit = ret & (z[sel] * ray_len[sel] <= np.float32(cfg.hit_max_range_m))
        d_ne = pts_s[:, :2] - cam[:2].astype(np.float32)
        bearing = np.arctan2(d_ne[:, 1], d_ne[:, 0])
        pick, start, end = bearing_bins(bearing, r_in, r_out, ret, self.n_bins)
        direction = d_ne[pick] / np.maximum(np.hypot(d_ne[pick, 0], d_ne[pick, 1]), np.float32(1e-6))[:, None]
        samples = ray_cells(
            (float(cam[0]), float(cam[1])),
            direction,
            start,
            end,
            step_m=0.5 * cfg.resolution_m,
            stop_short_m=0.5 * cfg.resolution_m + np.float32(cfg.free_margin_per_m2) * end * end,
        )

        occ_idx = self._cell_index(pts_s[hit, :2])
        free_idx = self._cell_index(samples)
        flat_l = self.logodds.reshape(-1)
        flat_seen = self.observed.reshape(-1)
        # hits win over misses in the same frame (OctoMap): drop free samples in this frame's hit cells
        self._mark[occ_idx] = True
        free_idx = free_idx[~self._mark[free_idx]]
        self._mark[occ_idx] = False
        # fancy assignment with repeated indices writes each cell once: one update per cell per frame
        flat_l[free_idx] = np.clip(flat_l[free_idx] + self.l_miss, self.l_min, self.l_max)
        flat_l[occ_idx] = np.clip(flat_l[occ_idx] + self.l_hit, self.l_min, self.l_max)
        flat_seen[free_idx] = True
        flat_seen[occ_idx] = True
        self._record_track(float(position[0]), float(position[1]))
        return FrameStats(True, "", int(np.count_nonzero(hit)), int(free_idx.size), int(occ_idx.size))

    def _record_track(self, north_m: float, east_m: float) -> None:
        if (
            not self.track
            or math.hypot(north_m - self.track[-1][0], east_m - self.track[-1][1]) >= self.cfg.resolution_m
        ):
            self.track.append((north_m, east_m))

    # ----------------------------------------------------------------- outputs

    def window_pose(self, pose: PoseNED) -> WindowPose:
        return WindowPose(pose.north_m, pose.east_m, pose.yaw_rad)

    def ego_grid(self, pose: PoseNED) -> NDArray[np.uint8]:
        """Network input (4, rows, cols): occupied / free / unknown one-hot, then the track channel."""
        window = self.window_pose(pose)
        out = np.zeros((4, self.spec.rows, self.spec.cols), np.uint8)
        if self.origin_ne_m is None:
            out[GridChannel.UNKNOWN] = 1
        else:
            out[MAP_CLASSES] = cut_window(
                self.logodds, self.observed, self.origin_ne_m, self.cfg.resolution_m, window, self.spec, self.threshold
            )
        track = np.array(list(self.track) + [(pose.north_m, pose.east_m)], dtype=np.float64)
        out[GridChannel.TRACK] = rasterise_track(track, window, self.spec)
        return out

    def local_map(self, pose: PoseNED, header: Header) -> LocalMap:
        """The LocalMap message for the current state, cut around `pose`."""
        window = self.window_pose(pose)
        return LocalMap(
            header=header,
            grid=self.ego_grid(pose),
            resolution_m=self.cfg.resolution_m,
            window_north_m=window.north_m,
            window_east_m=window.east_m,
            window_yaw_rad=window.yaw_rad,
            flight_down_m=self.flight_down_m,
        )

    def world_layers(self) -> tuple[NDArray[np.bool_], NDArray[np.bool_], tuple[float, float]]:
        """Occupied (n, n) and free (n, n) world cells (i north, j east) and the grid origin (north, east)."""
        origin = self.origin_ne_m if self.origin_ne_m is not None else (0.0, 0.0)
        occ = self.observed & (self.logodds > self.threshold)
        free = self.observed & (self.logodds < self.threshold)
        return occ, free, origin


def _shift(a: _Grid, si: int, sj: int, fill: float | bool) -> _Grid:
    """a moved by (-si, -sj) cells: new[i, j] = old[i + si, j + sj], cells from outside set to fill."""
    out = np.full_like(a, fill)
    n, m = a.shape
    src_i = slice(max(si, 0), min(n + si, n))
    dst_i = slice(max(-si, 0), min(n - si, n))
    src_j = slice(max(sj, 0), min(m + sj, m))
    dst_j = slice(max(-sj, 0), min(m - sj, m))
    if src_i.start < src_i.stop and src_j.start < src_j.stop:
        out[dst_i, dst_j] = a[src_i, src_j]
    return out
