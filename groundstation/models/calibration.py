"""Calibration grids for TPNet's int8 export: validation scenes of the project's datagen, shipped beside the
weights (groundstation/weights/calibration.npz, `grids` (N, 4, 128, 128) uint8).

The grids are the validation split of `forkpath datagen`'s default job plan (its sim validation shards and
the real maps' validation regions): 4 scenes of each distinct validation world, every 3rd
scene of a flight (neighbours 0.5 m apart look alike). No test scene and no training scene is among them,
so the int8 model's held-out figures stay held out. Made by `groundstation.examples.make_calibration`
(rerun it after a change to datagen's worlds or flights):

    .venv/bin/python -m groundstation.examples.make_calibration
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

CALIBRATION_FILE = Path(__file__).resolve().parents[1] / "weights" / "calibration.npz"


def load(path: Path = CALIBRATION_FILE) -> NDArray[np.uint8]:
    """The shipped calibration grids; OSError naming the file and the command that makes it if missing."""
    try:
        with np.load(path) as f:
            return np.asarray(f["grids"], dtype=np.uint8)
    except (OSError, KeyError, ValueError) as exc:
        raise OSError(
            f"calibration grids {path} unreadable ({exc}); make them: python -m groundstation.examples.make_calibration"
        ) from exc


def digest(path: Path = CALIBRATION_FILE) -> str:
    """sha256 of the calibration file (first 16 hex digits; 'missing' when absent): part of what an int8 export
    was made from."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return "missing"
