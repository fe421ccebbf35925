"""Pose files other tools write, read into one `Trajectory` (stamps, positions, quaternions w x y z) in the
file's own frame; `frames.pose_to_ned` turns each pose into this project's convention.

- TUM (`common.tum`): `stamp_s tx ty tz qx qy qz qw` per line (evo, ORB-SLAM, forkpath itself).
- EuRoC / ASL `data.csv`: `#timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z[, more columns]`
  (state_groundtruth_estimate0, vicon0, leica0 with a unit quaternion; OpenVINS and VINS-Fusion csv).
- KITTI: a 3x4 matrix per line, row-major (`r11 r12 r13 tx r21 ... tz`), the stamps in seconds either as
  a 13th leading column or in `times.txt` next to the file (KITTI odometry's layout).

Readers are bounded: a file over `MAX_POSE_FILE_BYTES` is refused before it is read, every line is
checked (numbers, finite, unit quaternion or rotation matrix, increasing stamps), and an error names
the file and line.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.frames import matrix_to_quat
from common.tum import Trajectory, TumError, parse_stamp_ns, read_tum

POSE_FORMATS = ("tum", "euroc", "kitti")
MAX_POSE_FILE_BYTES = 256 * 1024 * 1024  # ~2 million poses: hours of 200 Hz VIO


class PoseFileError(ValueError):
    """A pose file that cannot be read (the message names the file and line)."""


def _read_text(p: Path) -> str:
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise PoseFileError(f"pose file not found: {p} ({exc.strerror})") from None
    if size > MAX_POSE_FILE_BYTES:
        raise PoseFileError(f"{p}: {size} bytes, more than the {MAX_POSE_FILE_BYTES} a pose file may have")
    try:
        return p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseFileError(f"cannot read pose file {p}: {exc}") from None


def _data_lines(text: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the lines that are neither empty nor comments; commas or blanks separate."""
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith(("#", "%")):
            out.append((n, line.replace(",", " ").split()))
    return out


def detect_format(path: str | Path) -> str:
    """'euroc', 'kitti' or 'tum' from the file's suffix and its first data line."""
    p = Path(path)
    lines = _data_lines(_read_text(p))
    if not lines:
        raise PoseFileError(f"{p}: no poses")
    first = lines[0][1]
    n_fields = len(first)
    if p.suffix == ".csv" or (n_fields >= 8 and first[0].isascii() and first[0].isdigit() and len(first[0]) >= 16):
        return "euroc"  # EuRoC stamps are integer nanoseconds (16+ digits since 1970 + 4 months)
    if n_fields in (12, 13):
        return "kitti"
    if n_fields == 8:
        return "tum"
    raise PoseFileError(
        f"{p}:{lines[0][0]}: {n_fields} fields is neither TUM (8), EuRoC csv (>= 8, ns stamps) nor KITTI (12 or 13); "
        "name the format with --pose-format"
    )


def read_pose_file(path: str | Path, fmt: str = "auto") -> Trajectory:
    """The poses of a TUM, EuRoC or KITTI file (fmt 'auto' detects it), in the file's own frame."""
    p = Path(path)
    if fmt == "auto":
        fmt = detect_format(p)
    if fmt == "tum":
        _read_text(p)  # the size check
        try:
            return read_tum(p)
        except TumError as exc:
            raise PoseFileError(str(exc)) from None
    if fmt == "euroc":
        return _read_euroc(p)
    if fmt == "kitti":
        return _read_kitti(p)
    raise PoseFileError(f"unknown pose format {fmt!r} (known: auto, {', '.join(POSE_FORMATS)})")


def _floats(p: Path, n: int, fields: list[str]) -> list[float]:
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise PoseFileError(f"{p}:{n}: not numbers: {' '.join(fields)[:80]!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise PoseFileError(f"{p}:{n}: NaN or inf")
    return values


def _check_increasing(p: Path, n: int, stamps: list[int], stamp: int) -> None:
    if stamps and stamp <= stamps[-1]:
        raise PoseFileError(f"{p}:{n}: timestamp does not increase")


def _trajectory(p: Path, stamps: list[int], pos: list[list[float]], quats: list[list[float]]) -> Trajectory:
    if not stamps:
        raise PoseFileError(f"{p}: no poses")
    return Trajectory(np.asarray(stamps, dtype=np.int64), np.asarray(pos, np.float64), np.asarray(quats, np.float64))


def _read_euroc(p: Path) -> Trajectory:
    stamps: list[int] = []
    pos: list[list[float]] = []
    quats: list[list[float]] = []
    for n, fields in _data_lines(_read_text(p)):
        if len(fields) < 8:
            raise PoseFileError(
                f"{p}:{n}: expected at least 8 columns (timestamp_ns, p xyz, q wxyz), got {len(fields)}"
            )
        if not (fields[0].isascii() and fields[0].isdigit() and len(fields[0]) <= 19 and int(fields[0]) < 2**63):
            raise PoseFileError(f"{p}:{n}: the timestamp {fields[0][:24]!r} is not integer nanoseconds")
        stamp = int(fields[0])
        values = _floats(p, n, fields[1:8])
        q = values[3:7]
        norm = math.sqrt(sum(v * v for v in q))
        if not 0.99 < norm < 1.01:
            raise PoseFileError(f"{p}:{n}: quaternion norm {norm:.4f} is not 1")
        _check_increasing(p, n, stamps, stamp)
        stamps.append(stamp)
        pos.append(values[:3])
        quats.append([v / norm for v in q])
    return _trajectory(p, stamps, pos, quats)


def _kitti_times(p: Path) -> list[int] | None:
    times = p.parent / "times.txt"
    if not times.is_file():
        return None
    out = []
    for n, fields in _data_lines(_read_text(times)):
        try:
            out.append(parse_stamp_ns(fields[0]))
        except ValueError:
            raise PoseFileError(f"{times}:{n}: not a time in seconds: {fields[0][:24]!r}") from None
    return out


def _read_kitti(p: Path) -> Trajectory:
    lines = _data_lines(_read_text(p))
    times = _kitti_times(p) if lines and len(lines[0][1]) == 12 else None
    if times is not None and len(times) != len(lines):
        raise PoseFileError(f"{p}: {len(lines)} poses but {len(times)} stamps in {p.parent / 'times.txt'}")
    stamps: list[int] = []
    pos: list[list[float]] = []
    quats: list[list[float]] = []
    for k, (n, fields) in enumerate(lines):
        if len(fields) == 13:
            try:
                stamp = parse_stamp_ns(fields[0])
            except ValueError:
                raise PoseFileError(f"{p}:{n}: not a time in seconds: {fields[0][:24]!r}") from None
            fields = fields[1:]
        elif len(fields) == 12:
            if times is None:
                raise PoseFileError(
                    f"{p}:{n}: 12 numbers and no stamps: put times.txt (seconds, one per pose) next to the file "
                    "or write the stamp as a 13th leading column"
                )
            stamp = times[k]
        else:
            raise PoseFileError(f"{p}:{n}: expected 12 numbers (a 3x4 matrix) or 13 (stamp first), got {len(fields)}")
        m = np.asarray(_floats(p, n, fields)).reshape(3, 4)
        r = m[:, :3]
        if not (np.allclose(r @ r.T, np.eye(3), atol=1e-3) and np.linalg.det(r) > 0):
            raise PoseFileError(f"{p}:{n}: the 3x3 part is not a rotation")
        _check_increasing(p, n, stamps, stamp)
        stamps.append(stamp)
        pos.append(m[:, 3].tolist())
        quats.append(matrix_to_quat(r).tolist())
    return _trajectory(p, stamps, pos, quats)
