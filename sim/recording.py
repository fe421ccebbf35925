"""Recorded logs: TUM trajectories, scripted flight paths, and the recorder behind `forkpath sim record`.

TUM files (the format of `evo` and most VIO tools) hold one pose per line,
    timestamp tx ty tz qx qy qz qw
with the timestamp in seconds. forkpath writes tx ty tz = north east down in local NED metres and
the quaternion body FRD -> NED (note TUM's x, y, z, w order; in memory we use w, x, y, z). Stamps
are written with 9 decimals, so nanosecond stamps round-trip exactly.

A recording folder holds depth.db3 (RealSense), vio.tum (noisy VIO), truth.tum (true poses),
world.yaml (the world, for scoring) and meta.json (intrinsics, extrinsics, rates, seeds).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.config import CameraConfig, SimConfig
from common.frames import PoseNED, body_from_camera
from common.realsense import write_recording
from sim.depth_camera import DepthCamera
from sim.vio import VioNoise, VioSimulator
from sim.world import World, save_world

_STAMP = re.compile(r"^(\d+)(?:\.(\d{1,9})\d*)?$")


class TumError(ValueError):
    """A malformed TUM trajectory file (the message names the line)."""


class RecordError(ValueError):
    """A recording that cannot be made (output folder exists, no path to fly ...)."""


@dataclass
class Trajectory:
    stamps_ns: NDArray[np.int64]  # (N,)
    positions: NDArray[np.float64]  # (N, 3) north, east, down
    quats_wxyz: NDArray[np.float64]  # (N, 4) body FRD -> NED

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def __iter__(self) -> Iterator[tuple[int, PoseNED]]:
        """(stamp_ns, pose) per line."""
        for i in range(len(self)):
            yield int(self.stamps_ns[i]), self.pose(i)

    def pose(self, i: int) -> PoseNED:
        p, q = self.positions[i], self.quats_wxyz[i]
        return PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


# --------------------------------------------------------------------------- TUM


def write_tum(path: str | Path, stamps_ns: NDArray[np.integer] | list[int], positions: NDArray[np.floating],
              quats_wxyz: NDArray[np.floating]) -> None:
    """Write poses as TUM lines (seconds, NED metres, qx qy qz qw)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    if not len(stamps) == len(pos) == len(q):
        raise TumError(f"write_tum: {len(stamps)} stamps, {len(pos)} positions, {len(q)} quaternions")
    if np.any(stamps < 0) or np.any(np.diff(stamps) <= 0):
        raise TumError("write_tum: stamps must be non-negative and increasing")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(q))):
        raise TumError("write_tum: NaN or inf in poses")
    lines = ["# timestamp[s] north[m] east[m] down[m] qx qy qz qw  (forkpath: local NED, body FRD -> NED)"]
    for s, p, qq in zip(stamps.tolist(), pos, q, strict=True):
        lines.append(f"{s // 1_000_000_000}.{s % 1_000_000_000:09d} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f} {qq[0]:.9f}")
    Path(path).write_text("\n".join(lines) + "\n")


def _parse_stamp_ns(text: str) -> int:
    m = _STAMP.match(text)
    if not m:
        # scientific notation and the like: accept through float (loses sub-microsecond digits)
        value = float(text)
        if not math.isfinite(value) or value < 0:
            raise ValueError(text)
        return int(round(value * 1e9))
    return int(m.group(1)) * 1_000_000_000 + int((m.group(2) or "").ljust(9, "0"))


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory. Raises TumError naming the line for anything malformed."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as exc:
        raise TumError(f"TUM file not found: {p}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise TumError(f"cannot read TUM file {p}: {exc}") from None
    stamps: list[int] = []
    rows: list[list[float]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise TumError(f"{p}:{n}: expected 8 fields (timestamp tx ty tz qx qy qz qw), got {len(fields)}")
        try:
            stamp = _parse_stamp_ns(fields[0])
            values = [float(f) for f in fields[1:]]
        except ValueError:
            raise TumError(f"{p}:{n}: not numbers: {line!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise TumError(f"{p}:{n}: NaN or inf")
        norm = math.sqrt(sum(v * v for v in values[3:]))
        if not 0.99 < norm < 1.01:
            raise TumError(f"{p}:{n}: quaternion norm {norm:.4f} is not 1")
        if stamps and stamp <= stamps[-1]:
            raise TumError(f"{p}:{n}: timestamp {fields[0]} does not increase")
        stamps.append(stamp)
        rows.append(values)
    if not rows:
        raise TumError(f"{p}: no poses")
    arr = np.asarray(rows)
    q_xyzw = arr[:, 3:] / np.linalg.norm(arr[:, 3:], axis=1, keepdims=True)
    return Trajectory(np.asarray(stamps, dtype=np.int64), arr[:, :3].copy(), q_xyzw[:, [3, 0, 1, 2]].copy())


# --------------------------------------------------------------------------- scripted paths


class ScriptedPath:
    """Constant-speed flight along a polyline at a fixed height, yaw along the path.

    Yaw points along the chord from `lookahead_m` behind to `lookahead_m` ahead, so corners are
    turned smoothly instead of in one frame.
    """

    def __init__(self, waypoints_ne: NDArray[np.floating], speed_m_s: float, height_m: float,
                 lookahead_m: float = 0.5) -> None:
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
    return Trajectory(stamps, np.array([p.position for p in poses]).reshape(-1, 3),
                      np.array([p.q_wxyz for p in poses], dtype=np.float64).reshape(-1, 4))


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


def record_log(world: World, path: ScriptedPath, out_dir: str | Path, camera: CameraConfig, sim: SimConfig,
               duration_s: float | None = None, stamp0_ns: int = 1_000_000_000, progress: bool = False) -> dict[str, object]:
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
    out.mkdir(parents=True, exist_ok=True)

    vio_stamps = _stamps(stamp0_ns, sim.vio_hz, duration)
    truth = [path.pose_at((s - stamp0_ns) * 1e-9) for s in vio_stamps]
    vio = VioSimulator(VioNoise(sim.vio_noise_m, sim.vio_noise_rad, sim.vio_drift_m_per_sqrt_s,
                                sim.vio_drift_rad_per_sqrt_s), np.random.default_rng([sim.seed, 2]))
    estimates = [vio.measure(p, int(s)) for p, s in zip(truth, vio_stamps, strict=True)]
    write_poses(out, vio_stamps.tolist(), truth, estimates)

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
    save_world(world, out / "world.yaml")
    meta: dict[str, object] = {
        "depth": "depth.db3", "vio": "vio.tum", "truth": "truth.tum", "world": "world.yaml",
        "frames": n_frames, "poses": len(vio_stamps), "duration_s": duration, "stamp0_ns": stamp0_ns,
        "intrinsics": asdict(cam.intrinsics), "body_from_camera": b_from_c.tolist(),
        "camera": asdict(camera), "sim": asdict(sim),
        "tum_convention": "timestamp[s] north east down qx qy qz qw, local NED, body FRD -> NED",
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def _arrays(t: Trajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    return t.positions, t.quats_wxyz
