"""Simulated RealSense depth camera: ray casting a `World` (open3d, `sim.open3d_scene`), plus a sensor noise model.

Pixel (v, u) (row, column) looks along the optical-frame ray ((u - cx) / fx, (v - cy) / fy, 1), the
librealsense deprojection convention with integer pixel coordinates, and reports its z-depth in
units of `depth_scale_m` as uint16, 0 = no data. Optical frame: x right, y down, z forward;
`body_from_camera` (see common.frames) places it on the vehicle.

Noise model (CameraConfig; all off with `noise = false` except range limits and quantisation):
- Gaussian depth noise with sigma = noise_rel * z + noise_stereo_per_m * z^2 (the stereo term
  grows with z^2 like a real stereo camera's RMS error), then quantisation to depth units;
- no data beyond max_range_m and below min_range_m;
- no data on surfaces seen more obliquely than grazing_max_deg from their normal;
- at depth discontinuities (a 4-neighbour more than edge_jump_rel * z away) no data with
  probability edge_dropout (stereo matching fails at occlusion edges);
- random missing pixels with probability random_dropout.
Random numbers come from pools drawn once per camera, read at a random offset per frame (see
`DepthCamera.__init__`): independent within a frame, and the same seed gives the same image.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from common.config import CameraConfig
from common.frames import PoseNED
from common.realsense import Intrinsics
from sim.open3d_scene import RaycastScene
from sim.world import World

PRESET_HFOV_DEG = {"d435": 87.0, "d415": 65.0}


class CameraError(ValueError):
    """Impossible camera settings (unknown preset, bad size or range)."""


def intrinsics_from_config(cfg: CameraConfig) -> Intrinsics:
    """Pinhole intrinsics of the configured preset/size; square pixels, principal point at the centre."""
    if cfg.preset not in PRESET_HFOV_DEG:
        raise CameraError(f"camera.preset {cfg.preset!r} is not one of {sorted(PRESET_HFOV_DEG)}")
    hfov = cfg.hfov_deg or PRESET_HFOV_DEG[cfg.preset]
    if not 10.0 <= hfov <= 170.0:
        raise CameraError(f"camera.hfov_deg {hfov} outside 10..170")
    if not (8 <= cfg.width_px <= 4096 and 8 <= cfg.height_px <= 4096):
        raise CameraError(f"camera size {cfg.width_px}x{cfg.height_px} outside 8..4096")
    if not 0 < cfg.min_range_m < cfg.max_range_m or cfg.max_range_m / cfg.depth_scale_m > 65535:
        raise CameraError(
            f"camera range {cfg.min_range_m}..{cfg.max_range_m} m does not fit uint16 at {cfg.depth_scale_m} m/unit"
        )
    # float32 values, as the SDK stores them, so recorded and simulated intrinsics compare equal
    fx = float(np.float32((cfg.width_px / 2.0) / math.tan(math.radians(hfov) / 2.0)))
    return Intrinsics(
        width_px=cfg.width_px,
        height_px=cfg.height_px,
        fx_px=fx,
        fy_px=fx,
        cx_px=(cfg.width_px - 1) / 2.0,
        cy_px=(cfg.height_px - 1) / 2.0,
        depth_scale_m=cfg.depth_scale_m,
    )


class DepthCamera:
    """Renders uint16 depth images of a world from vehicle poses.

    Speed-up, exact for the worlds we build: rays are cast only along a grid of lines every
    `tile_px` pixels. A tile whose whole border sees one and the same plane (every surface of a
    box world is an axis-aligned plane) is filled from that plane's equation, which is what per-pixel
    rays would return; every other tile is ray cast pixel by pixel. Anything that could hide inside a
    tile must be smaller than the tile in the image, so `tile_px` is chosen from `min_feature_m`
    (the smallest object height or width in the world) at max range: 16 px at 848x480 for 0.3 m.
    `tile_px=1` casts every pixel. A `scene` passed in must hold this world's `triangle_mesh()`.
    """

    def __init__(
        self,
        world: World,
        cfg: CameraConfig,
        body_from_camera: NDArray[np.float64],
        nthreads: int = 1,
        scene: RaycastScene | None = None,
        min_feature_m: float = 0.3,
        tile_px: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.intrinsics = intrinsics_from_config(cfg)
        self.body_from_camera = np.asarray(body_from_camera, dtype=np.float64)
        if self.body_from_camera.shape != (4, 4):
            raise CameraError(f"body_from_camera: expected (4, 4), got {self.body_from_camera.shape}")
        self.nthreads = int(nthreads)
        self.scene = scene if scene is not None else world.raycast_scene()
        k = self.intrinsics
        h, w = k.height_px, k.width_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        # optical-frame ray (x, y, 1): z = 1 makes the ray parameter t the z-depth
        self._x_cam = (u - np.float32(k.cx_px)) / np.float32(k.fx_px)
        self._y_cam = (v - np.float32(k.cy_px)) / np.float32(k.fy_px)
        self._dir_norm = np.sqrt(self._x_cam**2 + self._y_cam**2 + 1.0).astype(np.float32)
        if tile_px is None:
            tile_px = int(min(k.fx_px, k.fy_px) * min_feature_m / cfg.max_range_m)
        self.tile_px = max(1, min(int(tile_px), 32))
        self._plane_axis, self._plane_offset, self._tri_plane = _plane_table(world)
        # Noise comes from fixed pools of N(0, 1) and U(0, 1) samples read at a random offset per
        # frame: drawing 400k fresh normals costs as much as a quarter of the render. Pixels of
        # one frame get independent samples; frames reuse the pool, shifted.
        pool_rng = np.random.default_rng(0x5EED)
        self._normal_pool = pool_rng.standard_normal(3 * h * w, dtype=np.float32)
        self._uniform_pool = pool_rng.random(3 * h * w, dtype=np.float32)
        self._setup_tiles(h, w, self.tile_px)

    def _setup_tiles(self, h: int, w: int, t: int) -> None:
        rows = np.unique(np.r_[np.arange(0, h, t), h - 1])
        cols = np.unique(np.r_[np.arange(0, w, t), w - 1])
        self._line_rows, self._line_cols = rows, cols
        line = np.zeros((h, w), dtype=bool)
        line[rows, :] = True
        line[:, cols] = True
        self._line_flat = np.flatnonzero(line)
        # tile id of every interior pixel; tiles lie between consecutive grid lines
        ti = np.searchsorted(rows, np.arange(h), side="right") - 1
        tj = np.searchsorted(cols, np.arange(w), side="right") - 1
        tile = (ti[:, None] * (len(cols) - 1) + tj[None, :]).ravel()
        interior = np.flatnonzero(~line.ravel())
        # interior pixels grouped tile by tile, so per-tile values expand with np.repeat
        order = np.argsort(tile[interior], kind="stable")
        self._interior_flat = interior[order]
        self._tile_counts = np.bincount(tile[self._interior_flat], minlength=(len(rows) - 1) * (len(cols) - 1))
        self._x_sorted = self._x_cam.ravel()[self._interior_flat]
        self._y_sorted = self._y_cam.ravel()[self._interior_flat]
        self._norm_sorted = self._dir_norm.ravel()[self._interior_flat]

    def _cast(
        self, origin: NDArray[np.float32], rot: NDArray[np.float32], flat: NDArray[np.intp]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
        """Cast the rays of the pixels `flat`: (z-depth, |cos incidence|, plane id, -1 = no hit)."""
        x, y = self._x_cam.ravel()[flat], self._y_cam.ravel()[flat]
        rays = np.empty((len(flat), 6), dtype=np.float32)
        rays[:, :3] = origin
        for j in range(3):  # world direction = rot @ (x, y, 1), per component (no BLAS threads)
            rays[:, 3 + j] = x * rot[j, 0] + y * rot[j, 1] + rot[j, 2]
        hits = self.scene.cast(rays, self.nthreads)
        z, n, prim = hits.t_hit, hits.normals, hits.triangle_ids
        hit = np.isfinite(z)
        plane = np.where(hit, self._tri_plane[np.where(hit, prim, 0)], -1)
        dot = n[:, 0] * rays[:, 3] + n[:, 1] * rays[:, 4] + n[:, 2] * rays[:, 5]
        return z, np.abs(dot) / self._dir_norm.ravel()[flat], plane

    def render_metric(self, pose: PoseNED) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Noise-free z-depth in metres (inf where nothing is hit) and |cos| of the incidence angle."""
        k = self.intrinsics
        h, w = k.height_px, k.width_px
        world_from_cam = pose.matrix() @ self.body_from_camera
        rot = world_from_cam[:3, :3].astype(np.float32)
        origin = world_from_cam[:3, 3].astype(np.float32)
        z = np.empty(h * w, dtype=np.float32)
        cos = np.empty(h * w, dtype=np.float32)
        if self.tile_px == 1:
            everything = np.arange(h * w)
            z[:], cos[:], _ = self._cast(origin, rot, everything)
            return z.reshape(h, w), cos.reshape(h, w)
        plane = np.full(h * w, -2, dtype=np.int64)
        line = self._line_flat
        z[line], cos[line], plane[line] = self._cast(origin, rot, line)
        tile_plane = self._tile_planes(plane.reshape(h, w))
        # tiles with one plane on their whole border: fill from the plane's equation, per tile
        # z = (offset - origin[axis]) / d_axis with d_axis = rot[axis] . (x, y, 1)
        safe = np.maximum(tile_plane, 0)
        axis = self._plane_axis[safe]
        counts = self._tile_counts
        z_in = np.repeat(self._plane_offset[safe] - origin[axis], counts)
        d_axis = np.repeat(rot[axis, 0], counts)
        d_axis *= self._x_sorted
        tmp = np.repeat(rot[axis, 1], counts)
        tmp *= self._y_sorted
        d_axis += tmp
        d_axis += np.repeat(rot[axis, 2], counts)
        with np.errstate(divide="ignore", invalid="ignore"):
            z_in /= d_axis
        cos_in = np.abs(d_axis, out=d_axis)
        cos_in /= self._norm_sorted
        kind = np.repeat(tile_plane, counts)
        z_in[kind == -1] = np.inf
        rest = kind == -2
        if rest.any():
            z_in[rest], cos_in[rest], _ = self._cast(origin, rot, self._interior_flat[rest])
        z[self._interior_flat] = z_in
        cos[self._interior_flat] = cos_in
        return z.reshape(h, w), cos.reshape(h, w)

    def _tile_planes(self, plane: NDArray[np.int64]) -> NDArray[np.int64]:
        """Per tile: the plane id its whole border sees, -1 if it sees nothing, -2 if mixed."""
        rows, cols = self._line_rows, self._line_cols
        prow = plane[rows, :]  # (n_rows, W)
        pcol = plane[:, cols]  # (H, n_cols)
        hmin = np.minimum.reduceat(prow, cols[:-1], axis=1)
        hmax = np.maximum.reduceat(prow, cols[:-1], axis=1)
        vmin = np.minimum.reduceat(pcol, rows[:-1], axis=0)
        vmax = np.maximum.reduceat(pcol, rows[:-1], axis=0)
        p = hmin[:-1]
        same = (hmax[:-1] == p) & (hmin[1:] == p) & (hmax[1:] == p)
        same &= (vmin[:, :-1] == p) & (vmax[:, :-1] == p) & (vmin[:, 1:] == p) & (vmax[:, 1:] == p)
        same &= plane[rows[1:]][:, cols[1:]] == p  # the bottom-right corner no segment above covers
        return np.where(same, p, -2).ravel()

    def render(self, pose: PoseNED, rng: np.random.Generator | None = None) -> NDArray[np.uint16]:
        """Depth image (height, width) uint16 in depth units, 0 = no data. `rng` drives the noise."""
        cfg = self.cfg
        z, cos_inc = self.render_metric(pose)  # our own buffers: modified in place below
        hit = np.isfinite(z)
        z[~hit] = 0.0
        valid = hit
        if cfg.noise:
            if rng is None:
                raise CameraError("render: a numpy Generator is needed when camera.noise is on")
            edge = _edges(z, hit, cfg.edge_jump_rel)
            valid = hit & (cos_inc >= np.float32(math.cos(math.radians(cfg.grazing_max_deg))))
            drop_p = np.where(edge, np.float32(cfg.edge_dropout), np.float32(cfg.random_dropout))
            n = z.size
            uniform = self._uniform_pool[(o := int(rng.integers(0, 2 * n + 1))) : o + n].reshape(z.shape)
            valid &= uniform >= drop_p
            # z += sigma(z) * N(0, 1) with sigma = (rel + stereo * z) * z
            noise = self._normal_pool[(o := int(rng.integers(0, 2 * n + 1))) : o + n].reshape(z.shape)
            sigma = z * np.float32(cfg.noise_stereo_per_m)
            sigma += np.float32(cfg.noise_rel)
            sigma *= z
            sigma *= noise
            z += sigma
        valid &= (z >= np.float32(cfg.min_range_m)) & (z <= np.float32(cfg.max_range_m))
        z *= np.float32(1.0 / cfg.depth_scale_m)
        np.rint(z, out=z)
        z[~valid] = 0.0
        np.clip(z, 0.0, 65535.0, out=z)
        return z.astype(np.uint16)


def _plane_table(world: World) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.int64]]:
    """Axis-aligned planes of the world's triangles: (axis per plane, offset per plane, plane per triangle)."""
    verts, tris = world.triangle_mesh()
    corners = verts[tris]  # (T, 3 vertices, 3 coords)
    flat = np.ptp(corners, axis=1) == 0.0  # the coordinate all three vertices share
    axis = np.argmax(flat, axis=1)
    offset = corners[np.arange(len(tris)), 0, axis]
    keys, tri_plane = np.unique(np.column_stack([axis, offset]), axis=0, return_inverse=True)
    return keys[:, 0].astype(np.intp), keys[:, 1].astype(np.float32), tri_plane.ravel().astype(np.int64)


def _edges(z: NDArray[np.float32], valid: NDArray[np.bool_], jump_rel: float) -> NDArray[np.bool_]:
    """Pixels with a 4-neighbour whose depth differs by more than jump_rel * z (or has no return)."""
    edge = np.zeros(z.shape, dtype=bool)
    thresh = np.float32(jump_rel) * z
    dv = np.abs(z[1:] - z[:-1]) > np.minimum(thresh[1:], thresh[:-1])
    dv |= valid[1:] != valid[:-1]
    du = np.abs(z[:, 1:] - z[:, :-1]) > np.minimum(thresh[:, 1:], thresh[:, :-1])
    du |= valid[:, 1:] != valid[:, :-1]
    edge[1:] |= dv
    edge[:-1] |= dv
    edge[:, 1:] |= du
    edge[:, :-1] |= du
    return edge & valid
