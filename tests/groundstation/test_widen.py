"""Net2WiderNet for TPNet: the widened network computes what the narrow one did, and can still learn apart."""

from __future__ import annotations

import pytest
import torch

from groundstation.models.tpnet import TPNet, TPNetConfig
from groundstation.models.widen import WidenError, widen_tpnet_state


def _trained_narrow(widths: tuple[int, int, int], k: int = 3) -> TPNet:
    torch.manual_seed(0)
    net = TPNet(TPNetConfig(k=k, widths=widths))
    with torch.no_grad():  # non-trivial BatchNorm statistics and affine parameters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
        for _ in range(3):
            net.train()(torch.rand(4, 4, 32, 32))
    return net


def _widened(narrow: TPNet, widths: tuple[int, int, int], jitter: float = 0.2) -> TPNet:
    cfg = TPNetConfig(**{**vars(narrow.cfg), "widths": widths})
    wide = TPNet(cfg)
    wide.load_state_dict(
        widen_tpnet_state(narrow.state_dict(), narrow.cfg, cfg, jitter, torch.Generator().manual_seed(1))
    )
    return wide


@pytest.mark.parametrize("widths", [(8, 16, 24), (8, 24, 24), (4, 8, 12)])
@pytest.mark.parametrize("mode", ["eval", "train"])
@torch.no_grad()
def test_wider_network_computes_the_same(widths: tuple[int, int, int], mode: str) -> None:
    narrow = _trained_narrow((4, 8, 12))
    wide = _widened(narrow, widths)
    x = (torch.rand(2, 4, 32, 32) < 0.3).float()
    a = getattr(narrow, mode)()(x)
    b = getattr(wide, mode)()(x)
    assert set(a) == set(b)
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-4, rtol=1e-4), key
    if widths != (4, 8, 12):
        assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in narrow.parameters())


def test_copies_get_different_gradients() -> None:
    # an even split would give a channel and its copy equal gradients forever: the jitter breaks that
    wide = _widened(_trained_narrow((4, 8, 12)), (8, 16, 24))
    out = wide.train()(torch.rand(2, 4, 32, 32))
    out["logits"].square().mean().backward()
    g = wide.enc1[0].weight.grad
    assert g is not None
    assert not torch.allclose(g[:4], g[4:], atol=1e-7)
    even = _widened(_trained_narrow((4, 8, 12)), (8, 16, 24), jitter=0.0)
    out = even.train()(torch.rand(2, 4, 32, 32))
    out["logits"].square().mean().backward()
    g = even.enc1[0].weight.grad
    assert g is not None and torch.allclose(g[:4], g[4:], atol=1e-6)


def test_bad_widenings_are_clear_errors() -> None:
    narrow = _trained_narrow((4, 8, 12))
    state = narrow.state_dict()
    with pytest.raises(WidenError, match="multiples"):
        widen_tpnet_state(state, narrow.cfg, TPNetConfig(k=3, widths=(6, 16, 24)))
    with pytest.raises(WidenError, match="multiples"):  # narrower is not wider
        widen_tpnet_state(state, narrow.cfg, TPNetConfig(k=3, widths=(4, 8, 6)))
    with pytest.raises(WidenError, match="only widths"):
        widen_tpnet_state(state, narrow.cfg, TPNetConfig(k=4, widths=(8, 16, 24)))
    with pytest.raises(WidenError, match="split_jitter"):
        widen_tpnet_state(state, narrow.cfg, TPNetConfig(k=3, widths=(8, 16, 24)), split_jitter=0.5)
    with pytest.raises(WidenError, match="end head"):  # its layers have no widening rule
        widen_tpnet_state(state, narrow.cfg, TPNetConfig(k=3, widths=(8, 16, 24), end_head=True))
