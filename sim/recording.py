"""Recorded logs: scripted flight paths and the recorder behind `forkpath sim record`.

Poses are written as TUM trajectories (`common.tum`). A recording folder holds depth.db3 (RealSense),
vio.tum (noisy VIO), truth.tum (true poses), world.yaml (the world, for scoring) and meta.json
(intrinsics, extrinsics, rates, seeds). A recording stopped by Ctrl-C or SIGTERM is a whole, shorter one
(meta.json `"interrupted": true`, the frames written so far), or nothing when no frame was written.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.cli import signals_deferred
from common.config import CameraConfig, SimConfig
from common.frames import PoseNED, body_from_camera
from common.realsense import write_recording
from common.tum import Trajectory, write_tum
from sim.depth_camera import DepthCamera
from sim.vio import VioNoise, VioSimulator
from sim.world import World, save_world

log = logging.getLogger("forkpath.sim.recording")


class RecordError(ValueError):
    """A recording that cannot be made (output folder exists, no path to fly ...)."""


# --------------------------------------------------------------------------- scripted paths


class ScriptedPath:
    """Constant-speed flight along a polyline at a fixed height, yaw along the path.

    Yaw points along the chord from `lookahead_m` behind to `lookahead_m` ahead, so corners are
    turned smoothly instead of in one frame.
    """

    def __init__(
        self, waypoints_ne: NDArray[np.floating], speed_m_s: float, height_m: float, lookahead_m: float = 0.5
    ) -> None:
        pts = np.asarray(waypoints_ne, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 2:
            raise RecordError("a scripted path needs at least two waypoints")
        if not speed_m_s > 0:
            raise RecordError(f"speed must be positive, got {speed_m_s}")
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        self.points = pts[keep]
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum_m = np.concatenate([[0.0], np.cumsum(seg)])
        self.length_m = float(self.cum_m[-1])
        if self.length_m <= 0:
            raise RecordError("the scripted path has zero length")
        self.speed_m_s = speed_m_s
        self.height_m = height_m
        self.lookahead_m = lookahead_m

    @property
    def duration_s(self) -> float:
        return self.length_m / self.speed_m_s

    def _at(self, s_m: float) -> NDArray[np.float64]:
        s_m = min(max(s_m, 0.0), self.length_m)
        return np.array([np.interp(s_m, self.cum_m, self.points[:, 0]), np.interp(s_m, self.cum_m, self.points[:, 1])])

    def pose_at(self, t_s: float) -> PoseNED:
        s = min(max(t_s, 0.0) * self.speed_m_s, self.length_m)
        p = self._at(s)
        behind, ahead = self._at(s - self.lookahead_m), self._at(s + self.lookahead_m)
        d = ahead - behind
        yaw = math.atan2(d[1], d[0])
        return PoseNED.from_yaw(float(p[0]), float(p[1]), -self.height_m, yaw)


# --------------------------------------------------------------------------- recorder


def _stamps(stamp0_ns: int, rate_hz: float, duration_s: float) -> NDArray[np.int64]:
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    return stamp0_ns + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def _trajectory(poses: list[PoseNED], stamps: NDArray[np.int64]) -> Trajectory:
    return Trajectory(
        stamps,
        np.array([p.position for p in poses]).reshape(-1, 3),
        np.array([p.q_wxyz for p in poses], dtype=np.float64).reshape(-1, 4),
    )


def check_output_dir(out_dir: str | Path) -> Path:
    """A recording folder that does not exist yet or is empty (recordings are never overwritten)."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RecordError(f"{out} exists and is not empty; refusing to overwrite a recording")
    return out


def write_poses(out: Path, stamps_ns: list[int], truth: list[PoseNED], estimates: list[PoseNED]) -> None:
    """truth.tum and vio.tum of a recording folder."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    write_tum(out / "truth.tum", stamps, *_arrays(_trajectory(truth, stamps)))
    write_tum(out / "vio.tum", stamps, *_arrays(_trajectory(estimates, stamps)))


def record_log(
    world: World,
    path: ScriptedPath,
    out_dir: str | Path,
    camera: CameraConfig,
    sim: SimConfig,
    duration_s: float | None = None,
    stamp0_ns: int = 1_000_000_000,
    progress: bool = False,
) -> dict[str, object]:
    """Fly `path` through `world` and write a recording folder (see module doc). Returns meta.json's content.

    Refuses an existing non-empty `out_dir`. Deterministic: the same world, path, configs and seeds
    give the same frames, the same TUM files and the same meta.
    """
    out = check_output_dir(out_dir)
    if not 30.0 <= sim.vio_hz <= 1000.0:
        raise RecordError(f"sim.vio_hz {sim.vio_hz} outside 30..1000 Hz")
    if not 1 <= camera.fps <= 120:
        raise RecordError(f"camera.fps {camera.fps} outside 1..120")
    duration = path.duration_s if duration_s is None else min(duration_s, path.duration_s)
    b_from_c = body_from_camera(camera.pitch_rad)
    cam = DepthCamera(world, camera, b_from_c, nthreads=sim.render_threads)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)

    vio_stamps = _stamps(stamp0_ns, sim.vio_hz, duration)
    truth = [path.pose_at((s - stamp0_ns) * 1e-9) for s in vio_stamps]
    vio = VioSimulator(
        VioNoise(sim.vio_noise_m, sim.vio_noise_rad, sim.vio_drift_m_per_sqrt_s, sim.vio_drift_rad_per_sqrt_s),
        np.random.default_rng([sim.seed, 2]),
    )
    estimates = [vio.measure(p, int(s)) for p, s in zip(truth, vio_stamps, strict=True)]
    try:
        with signals_deferred():  # the pose files are written whole
            write_poses(out, vio_stamps.tolist(), truth, estimates)
        meta = _record_depth(world, cam, path, out, camera, sim, duration, stamp0_ns, progress, vio_stamps, b_from_c)
    except KeyboardInterrupt:
        with signals_deferred():
            _finish_interrupted(world, out, camera, sim, stamp0_ns, vio_stamps, b_from_c, cam, created)
        raise
    return meta


def _meta(
    frames: int,
    poses: int,
    duration_s: float,
    stamp0_ns: int,
    cam: DepthCamera,
    b_from_c: NDArray[np.float64],
    camera: CameraConfig,
    sim: SimConfig,
) -> dict[str, object]:
    return {
        "depth": "depth.db3",
        "vio": "vio.tum",
        "truth": "truth.tum",
        "world": "world.yaml",
        "frames": frames,
        "poses": poses,
        "duration_s": duration_s,
        "stamp0_ns": stamp0_ns,
        "intrinsics": asdict(cam.intrinsics),
        "body_from_camera": b_from_c.tolist(),
        "camera": asdict(camera),
        "sim": asdict(sim),
        "tum_convention": "timestamp[s] north east down qx qy qz qw, local NED, body FRD -> NED",
    }


def _finish_interrupted(
    world: World,
    out: Path,
    camera: CameraConfig,
    sim: SimConfig,
    stamp0_ns: int,
    vio_stamps: NDArray[np.int64],
    b_from_c: NDArray[np.float64],
    cam: DepthCamera,
    created: bool,
) -> None:
    """Ctrl-C or SIGTERM while recording: the frames written so far make a whole, shorter recording folder
    (meta.json says `"interrupted": true`); with no frame written, the folder is removed (nothing partial)."""
    from common.realsense import RecordingError, recorded_frames

    try:
        frames = recorded_frames(out / "depth.db3") if (out / "depth.db3").exists() else 0
    except RecordingError:
        frames = 0
    if frames == 0:
        for name in ("depth.db3", "vio.tum", "truth.tum", "world.yaml", "meta.json"):
            (out / name).unlink(missing_ok=True)
        if created and not any(out.iterdir()):
            out.rmdir()
        return
    duration = (frames - 1) / camera.fps
    save_world(world, out / "world.yaml")
    meta = _meta(frames, len(vio_stamps), duration, stamp0_ns, cam, b_from_c, camera, sim)
    meta["interrupted"] = True
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    log.warning("interrupted: %s holds the %d frames recorded so far (meta.json: interrupted)", out, frames)


def _record_depth(
    world: World,
    cam: DepthCamera,
    path: ScriptedPath,
    out: Path,
    camera: CameraConfig,
    sim: SimConfig,
    duration: float,
    stamp0_ns: int,
    progress: bool,
    vio_stamps: NDArray[np.int64],
    b_from_c: NDArray[np.float64],
) -> dict[str, object]:
    depth_stamps = _stamps(stamp0_ns, camera.fps, duration)
    rng = np.random.default_rng([sim.seed, 1])

    def frames() -> Iterator[tuple[int, NDArray[np.uint16]]]:
        stamps = depth_stamps.tolist()
        if progress:
            from tqdm import tqdm

            stamps = tqdm(stamps, desc="depth frames", unit="frame")
        for s in stamps:
            yield int(s), cam.render(path.pose_at((s - stamp0_ns) * 1e-9), rng)

    n_frames = write_recording(out / "depth.db3", frames(), cam.intrinsics, fps=camera.fps)
    with signals_deferred():
        save_world(world, out / "world.yaml")
        meta = _meta(n_frames, len(vio_stamps), duration, stamp0_ns, cam, b_from_c, camera, sim)
        (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def _arrays(t: Trajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return t.positions, t.quats_wxyz
