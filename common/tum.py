"""TUM trajectory files (the format of `evo` and most VIO tools): one pose per line,
    timestamp tx ty tz qx qy qz qw
with the timestamp in seconds. forkpath reads and writes tx ty tz = north east down in local NED
metres and the quaternion body FRD -> NED (TUM's x, y, z, w order; in memory w, x, y, z). Stamps are
written with 9 decimals, so nanosecond stamps round-trip exactly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common.frames import PoseNED

MAX_STAMP_S = 9.2e9  # stamps are int64 nanoseconds
_STAMP = re.compile(r"^(\d+)(?:\.(\d{1,9})\d*)?$")


class TumError(ValueError):
    """A malformed TUM trajectory file (the message names the line)."""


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


def write_tum(
    path: str | Path,
    stamps_ns: NDArray[np.integer] | list[int],
    positions: NDArray[np.floating],
    quats_wxyz: NDArray[np.floating],
) -> None:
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
        lines.append(
            f"{s // 1_000_000_000}.{s % 1_000_000_000:09d} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
            f"{qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f} {qq[0]:.9f}"
        )
    Path(path).write_text("\n".join(lines) + "\n")


def parse_stamp_ns(text: str) -> int:
    """Seconds as text -> integer nanoseconds, exact up to 9 decimals. Raises ValueError."""
    m = _STAMP.match(text)
    if not m:
        # scientific notation and the like: accept through float (loses sub-microsecond digits)
        value = float(text)
        if not math.isfinite(value) or not 0 <= value < MAX_STAMP_S:
            raise ValueError(text)
        return int(round(value * 1e9))
    if len(m.group(1)) > 10 or int(m.group(1)) >= MAX_STAMP_S:  # the length test keeps int() cheap
        raise ValueError(text)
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
            stamp = parse_stamp_ns(fields[0])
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
