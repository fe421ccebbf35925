"""The fused TPNet's last steps outside the runtime: the same maps torch's upsampling and softmaxes give."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.nn import functional as F

from groundstation.models import postprocess
from groundstation.models.tpnet import end_probability


def _torch_up(x: np.ndarray) -> np.ndarray:
    t = torch.from_numpy(x)
    size = (2 * x.shape[-2], 2 * x.shape[-1])
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False).numpy()


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 2),
    k=st.integers(1, 5),
    h=st.integers(1, 9),
    w=st.integers(1, 9),
    scale=st.sampled_from([0.1, 1.0, 30.0]),
    seed=st.integers(0, 2**16),
)
def test_upsampling_is_torchs_bilinear(n: int, k: int, h: int, w: int, scale: float, seed: int) -> None:
    x = (np.random.default_rng(seed).standard_normal((n, k, h, w)) * scale).astype(np.float32)
    got = postprocess.upsample2(x)
    assert got.shape == (n, k, 2 * h, 2 * w) and got.dtype == np.float32
    np.testing.assert_allclose(got, _torch_up(x), rtol=1e-6, atol=1e-6 * scale)


def test_probabilities_are_torchs() -> None:
    rng = np.random.default_rng(1)
    diff = (rng.standard_normal((2, 4, 64, 64)) * 8).astype(np.float32)
    diff[0, 0, :3, :3] = -200.0  # exp overflows: probability 0, no warning, no NaN
    ends = (rng.standard_normal((2, 4, 64, 64)) * 8).astype(np.float32)
    with np.errstate(all="raise"):
        prob = postprocess.traversable_from_half(diff)
    assert np.isfinite(prob).all() and prob[0, 0, 0, 0] == 0.0
    np.testing.assert_allclose(prob, torch.sigmoid(torch.from_numpy(_torch_up(diff))).numpy(), atol=1e-6)
    end_prob = postprocess.end_probability_from_half(ends)
    np.testing.assert_allclose(
        end_prob, end_probability(torch.from_numpy(_torch_up(ends))).numpy(), rtol=2e-5, atol=1e-9
    )
    np.testing.assert_allclose(end_prob.reshape(2, 4, -1).sum(axis=2), 1.0, rtol=1e-5)


def test_a_map_without_rows_is_refused() -> None:
    with pytest.raises(ValueError, match="upsample2"):
        postprocess.upsample2(np.zeros((2, 0, 4), np.float32))
