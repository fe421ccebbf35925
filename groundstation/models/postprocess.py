"""The fused TPNet's last steps, after the runtime: its half-resolution maps upsampled x2 (bilinear, as torch's
`F.interpolate(..., mode="bilinear", align_corners=False)`), then the proposals' sigmoid and the end maps' softmax.

They run here because OpenVINO's upsampling vectorises over channels, of which these maps have only k
(`runtime.ENDS_CUTS`; docs/experiments/plan-speed.md). The upsampling is separable with fixed weights: each output
row or column is 3/4 of its nearest input and 1/4 of the next nearest, edges clamped.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

Array = NDArray[np.float32]


@njit(cache=True, nogil=True)
def _upsample2(x: Array) -> Array:
    """(M, h, w) float32 -> (M, 2h, 2w): rows first, then columns."""
    m, h, w = x.shape
    rows = np.empty((m, 2 * h, w), np.float32)
    out = np.empty((m, 2 * h, 2 * w), np.float32)
    near, far = np.float32(0.75), np.float32(0.25)
    for c in range(m):
        for i in range(h):
            up, down = max(i - 1, 0), min(i + 1, h - 1)
            for j in range(w):
                rows[c, 2 * i, j] = near * x[c, i, j] + far * x[c, up, j]
                rows[c, 2 * i + 1, j] = near * x[c, i, j] + far * x[c, down, j]
        for i in range(2 * h):
            for j in range(w):
                left, right = max(j - 1, 0), min(j + 1, w - 1)
                out[c, i, 2 * j] = near * rows[c, i, j] + far * rows[c, i, left]
                out[c, i, 2 * j + 1] = near * rows[c, i, j] + far * rows[c, i, right]
    return out


def upsample2(x: NDArray[np.floating]) -> Array:
    """(..., h, w) -> (..., 2h, 2w) float32, bilinear with half-pixel centres (torch's align_corners=False)."""
    a = np.ascontiguousarray(x, dtype=np.float32)
    if a.ndim < 2 or a.shape[-2] < 1 or a.shape[-1] < 1:
        raise ValueError(f"upsample2: expected (..., h, w) with h, w >= 1, got shape {a.shape}")
    flat = a.reshape(-1, a.shape[-2], a.shape[-1])
    return _upsample2(flat).reshape(*a.shape[:-2], 2 * a.shape[-2], 2 * a.shape[-1])


def traversable_from_half(diff_half: NDArray[np.floating]) -> Array:
    """(N, k, h, w) half-resolution logit differences (traversable - not) -> (N, k, 2h, 2w) probability: the
    softmax over a proposal's two logits is the sigmoid of their difference, and upsampling is linear, so the
    difference is upsampled."""
    y = upsample2(diff_half)
    with np.errstate(over="ignore"):  # exp(-x) = inf for x < -88: probability 0, as it should be
        np.negative(y, out=y)
        np.exp(y, out=y)
    y += 1.0
    np.reciprocal(y, out=y)
    return y


def end_probability_from_half(end_half: NDArray[np.floating]) -> Array:
    """(N, k, h, w) half-resolution end logits -> (N, k, 2h, 2w): upsampled, then a softmax over each map's cells
    (scipy's `softmax` step for step, its numbers to the bit, in place: scipy's temporaries took 3x the time)."""
    up = upsample2(end_half)
    n, k, h, w = up.shape
    flat = up.reshape(n, k, h * w)
    flat -= flat.max(axis=2, keepdims=True)
    np.exp(flat, out=flat)
    flat /= flat.sum(axis=2, keepdims=True)
    return up
