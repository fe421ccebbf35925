"""Simulated RealSense depth camera: ray casting a `World` with open3d, plus a sensor noise model.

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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import CameraConfig
from common.frames import PoseNED
from common.realsense import Intrinsics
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
        raise CameraError(f"camera range {cfg.min_range_m}..{cfg.max_range_m} m does not fit uint16 at "
                          f"{cfg.depth_scale_m} m/unit")
    # float32 values, as the SDK stores them, so recorded and simulated intrinsics compare equal
    fx = float(np.float32((cfg.width_px / 2.0) / math.tan(math.radians(hfov) / 2.0)))
    return Intrinsics(width_px=cfg.width_px, height_px=cfg.height_px, fx_px=fx, fy_px=fx,
                      cx_px=(cfg.width_px - 1) / 2.0, cy_px=(cfg.height_px - 1) / 2.0, depth_scale_m=cfg.depth_scale_m)


class DepthCamera:
    """Renders uint16 depth images of a world from vehicle poses."""

    def __init__(self, world: World, cfg: CameraConfig, body_from_camera: NDArray[np.float64],
                 nthreads: int = 1, scene: Any = None) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.cfg = cfg
        self.intrinsics = intrinsics_from_config(cfg)
        self.body_from_camera = np.asarray(body_from_camera, dtype=np.float64)
        if self.body_from_camera.shape != (4, 4):
            raise CameraError(f"body_from_camera: expected (4, 4), got {self.body_from_camera.shape}")
        self.nthreads = int(nthreads)
        self.scene = scene if scene is not None else world.raycast_scene()
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width_px, dtype=np.float32), np.arange(k.height_px, dtype=np.float32))
        # optical-frame ray (x, y, 1): z = 1 makes the ray parameter t the z-depth
        self._x_cam = (u - np.float32(k.cx_px)) / np.float32(k.fx_px)
        self._y_cam = (v - np.float32(k.cy_px)) / np.float32(k.fy_px)
        self._dir_norm = np.sqrt(self._x_cam**2 + self._y_cam**2 + 1.0).astype(np.float32)
        self._rays = np.empty((k.height_px, k.width_px, 6), dtype=np.float32)

    def render_metric(self, pose: PoseNED) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Noise-free z-depth in metres (inf where nothing is hit) and |cos| of the incidence angle."""
        world_from_cam = pose.matrix() @ self.body_from_camera
        rot, origin = world_from_cam[:3, :3], world_from_cam[:3, 3]
        rays = self._rays
        rays[..., :3] = origin.astype(np.float32)
        rot32 = rot.astype(np.float32)
        for j in range(3):  # world direction = rot @ (x, y, 1), per component (no BLAS threads)
            np.multiply(self._x_cam, rot32[j, 0], out=rays[..., 3 + j])
            rays[..., 3 + j] += self._y_cam * rot32[j, 1] + rot32[j, 2]
        hits = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        z = hits["t_hit"].numpy()
        n = hits["primitive_normals"].numpy()
        dot = n[..., 0] * rays[..., 3] + n[..., 1] * rays[..., 4] + n[..., 2] * rays[..., 5]
        return z, np.abs(dot) / self._dir_norm

    def render(self, pose: PoseNED, rng: np.random.Generator | None = None) -> NDArray[np.uint16]:
        """Depth image (height, width) uint16 in depth units, 0 = no data. `rng` drives the noise."""
        cfg = self.cfg
        z: NDArray[np.floating[Any]]
        z, cos_inc = self.render_metric(pose)
        valid = np.isfinite(z)
        if cfg.noise:
            if rng is None:
                raise CameraError("render: a numpy Generator is needed when camera.noise is on")
            zf = np.where(valid, z, 0.0).astype(np.float32)
            valid &= cos_inc >= math.cos(math.radians(cfg.grazing_max_deg))
            edge = _edges(zf, valid, cfg.edge_jump_rel)
            drop_p = np.where(edge, np.float32(cfg.edge_dropout), np.float32(cfg.random_dropout))
            valid &= rng.random(z.shape, dtype=np.float32) >= drop_p
            sigma = zf * (np.float32(cfg.noise_rel) + np.float32(cfg.noise_stereo_per_m) * zf)
            z = zf + sigma * rng.standard_normal(z.shape, dtype=np.float32)
        valid &= (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
        units = np.rint(np.where(valid, z, 0.0) / cfg.depth_scale_m)
        return np.clip(units, 0, 65535).astype(np.uint16)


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
