"""Simulated VIO: white noise and random-walk drift statistics, clock and bad inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.frames import PoseNED, quat_to_euler
from sim.vio import VioError, VioNoise, VioSimulator

TRUTH = PoseNED.from_yaw(3.0, -2.0, -1.0, 0.7)


def test_zero_noise_is_truth() -> None:
    vio = VioSimulator(VioNoise(0.0, 0.0, 0.0, 0.0), np.random.default_rng(0))
    for i in range(5):
        est = vio.measure(TRUTH, i * 10_000_000)
        assert np.allclose(est.position, TRUTH.position) and np.allclose(est.q_wxyz, TRUTH.q_wxyz)


def test_white_noise_sigma() -> None:
    vio = VioSimulator(VioNoise(0.01, 0.005, 0.0, 0.0), np.random.default_rng(1))
    est = [vio.measure(TRUTH, i * 10_000_000) for i in range(3000)]
    err = np.array([e.position - TRUTH.position for e in est])
    assert err.std(axis=0) == pytest.approx([0.01] * 3, rel=0.08)
    yaw_err = np.array([quat_to_euler(np.asarray(e.q_wxyz))[2] - TRUTH.yaw_rad for e in est])
    assert yaw_err.std() == pytest.approx(0.005, rel=0.08)


def test_drift_grows_like_a_random_walk() -> None:
    """Position drift variance after T seconds is sigma^2 * T per axis, whatever the rate."""
    sigma, duration_s = 0.02, 4.0
    finals = []
    for seed in range(150):
        vio = VioSimulator(VioNoise(0.0, 0.0, sigma, 0.0), np.random.default_rng(seed))
        stamps = np.arange(0, int(duration_s * 30) + 1) * (1e9 / 30)
        for s in stamps:
            vio.measure(PoseNED(0.0, 0.0, 0.0), int(s))
        finals.append(vio.pos_drift_m)
    var = np.var(np.array(finals), axis=0)
    assert var.mean() == pytest.approx(sigma**2 * duration_s, rel=0.2)


def test_yaw_drift_rotates_the_trajectory() -> None:
    vio = VioSimulator(VioNoise(0.0, 0.0, 0.0, 0.05), np.random.default_rng(4))
    for i in range(200):
        est = vio.measure(TRUTH, i * 50_000_000)
    d = vio.yaw_drift_rad
    assert abs(d) > 1e-3
    assert quat_to_euler(np.asarray(est.q_wxyz))[2] == pytest.approx(TRUTH.yaw_rad + d, abs=1e-9)
    c, s = math.cos(d), math.sin(d)
    assert est.north_m == pytest.approx(c * TRUTH.north_m - s * TRUTH.east_m)
    assert np.linalg.norm(est.position) == pytest.approx(np.linalg.norm(TRUTH.position))


def test_bad_inputs() -> None:
    with pytest.raises(VioError):
        VioSimulator(VioNoise(-1.0), np.random.default_rng(0))
    vio = VioSimulator(VioNoise(), np.random.default_rng(0))
    vio.measure(TRUTH, 1000)
    with pytest.raises(VioError, match="before"):
        vio.measure(TRUTH, 999)
