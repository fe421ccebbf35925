"""Simulated visual-inertial odometry: true poses in, noisy drifting poses out.

Model: the estimate is the truth seen through a slowly drifting frame plus white noise,
    p_est = Rz(yaw_drift) @ p_true + pos_drift + n_p,   q_est = q_z(yaw_drift) * q_true * dq(n_r)
with pos_drift and yaw_drift random walks (sigma * sqrt(dt) per step; VIO drifts in position and
yaw, roll and pitch are observable from gravity) and n_p, n_r white noise per sample. Stamps are
passed through unchanged, so VIO poses share the depth frames' clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.frames import PoseNED, quat_from_euler, quat_multiply


@dataclass(frozen=True)
class VioNoise:
    noise_m: float = 0.005
    noise_rad: float = 0.002
    drift_m_per_sqrt_s: float = 0.01
    drift_rad_per_sqrt_s: float = 0.002


class VioError(ValueError):
    """Bad VIO settings or samples going back in time."""


class VioSimulator:
    """Turns true poses into VIO estimates. Call `measure` with increasing stamps."""

    def __init__(self, noise: VioNoise, rng: np.random.Generator) -> None:
        if min(noise.noise_m, noise.noise_rad, noise.drift_m_per_sqrt_s, noise.drift_rad_per_sqrt_s) < 0:
            raise VioError(f"VIO noise values must be >= 0: {noise}")
        self.noise = noise
        self.rng = rng
        self.pos_drift_m = np.zeros(3)
        self.yaw_drift_rad = 0.0
        self._last_ns: int | None = None

    def measure(self, truth: PoseNED, stamp_ns: int) -> PoseNED:
        """The VIO estimate of `truth` at `stamp_ns` (drift advances by the time since the last call)."""
        if self._last_ns is not None and stamp_ns < self._last_ns:
            raise VioError(f"stamp {stamp_ns} ns is before the previous {self._last_ns} ns")
        dt_s = 0.0 if self._last_ns is None else (stamp_ns - self._last_ns) * 1e-9
        self._last_ns = stamp_ns
        nz = self.noise
        self.pos_drift_m = self.pos_drift_m + self.rng.normal(0.0, nz.drift_m_per_sqrt_s * math.sqrt(dt_s), 3)
        self.yaw_drift_rad += float(self.rng.normal(0.0, nz.drift_rad_per_sqrt_s * math.sqrt(dt_s)))
        c, s = math.cos(self.yaw_drift_rad), math.sin(self.yaw_drift_rad)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = rz @ truth.position + self.pos_drift_m + self.rng.normal(0.0, nz.noise_m, 3)
        roll_n, pitch_n, yaw_n = self.rng.normal(0.0, nz.noise_rad, 3)
        q = quat_multiply(
            quat_from_euler(0.0, 0.0, self.yaw_drift_rad),
            quat_multiply(np.asarray(truth.q_wxyz), quat_from_euler(roll_n, pitch_n, yaw_n)),
        )
        q = q / np.linalg.norm(q)
        return PoseNED(
            float(pos[0]), float(pos[1]), float(pos[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        )
