"""TPNet: output shapes, softmax per proposal, gradients reach every layer, ablation switches, end head."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from groundstation.models.tpnet import TPNet, TPNetConfig, end_probability, traversable_probability


class TestTPNet:
    def test_shapes_train_mode(self) -> None:
        net = TPNet(TPNetConfig(k=3))
        out = net(torch.rand(2, 4, 64, 64))
        assert out["logits"].shape == (2, 3, 2, 64, 64)
        assert out["aux_logits"].shape == (2, 3, 2, 64, 64)
        assert out["conf_logits"].shape == (2, 3)

    def test_eval_mode_has_no_aux_head_output(self) -> None:
        out = TPNet(TPNetConfig()).eval()(torch.rand(1, 4, 32, 32))
        assert "aux_logits" not in out
        assert out["logits"].shape == (1, 4, 2, 32, 32)

    @torch.no_grad()
    def test_softmax_per_proposal(self) -> None:
        out = TPNet(TPNetConfig()).eval()(torch.rand(1, 4, 32, 32))
        both = torch.softmax(out["logits"], dim=2)
        assert torch.allclose(both.sum(dim=2), torch.ones(1, 4, 32, 32))
        p = traversable_probability(out["logits"])
        assert p.shape == (1, 4, 32, 32) and float(p.min()) >= 0.0 and float(p.max()) <= 1.0

    def test_gradients_reach_every_parameter(self) -> None:
        net = TPNet(TPNetConfig())
        out = net(torch.rand(2, 4, 32, 32))
        (out["logits"].sum() + out["aux_logits"].sum() + out["conf_logits"].sum()).backward()
        for name, p in net.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
            assert float(p.grad.abs().sum()) > 0, name

    def test_every_spatial_conv_is_dilated(self) -> None:
        convs = [m for m in TPNet(TPNetConfig()).modules() if isinstance(m, nn.Conv2d) and m.kernel_size != (1, 1)]
        assert convs and all(m.dilation[0] >= 2 for m in convs)

    def test_no_dilation_ablation(self) -> None:
        convs = [m for m in TPNet(TPNetConfig(dilation=1)).modules() if isinstance(m, nn.Conv2d)]
        assert all(m.dilation == (1, 1) for m in convs)

    def test_no_skip_ablation_changes_output_but_not_shape(self) -> None:
        torch.manual_seed(0)
        a = TPNet(TPNetConfig(skips=True)).eval()
        b = TPNet(TPNetConfig(skips=False)).eval()
        b.load_state_dict(a.state_dict())
        x = torch.rand(1, 4, 32, 32)
        ya, yb = a(x)["logits"], b(x)["logits"]
        assert ya.shape == yb.shape
        assert not torch.allclose(ya, yb)

    def test_no_deep_supervision_has_no_aux_parameters(self) -> None:
        net = TPNet(TPNetConfig(deep_supervision=False))
        assert net.aux_head is None
        assert "aux_logits" not in net(torch.rand(1, 4, 32, 32))

    @pytest.mark.parametrize("k", [1, 4, 6])
    def test_k_is_configurable(self, k: int) -> None:
        assert TPNet(TPNetConfig(k=k)).eval()(torch.rand(1, 4, 32, 32))["logits"].shape[1] == k


class TestEndHead:
    def test_end_maps_are_one_distribution_per_proposal(self) -> None:
        net = TPNet(TPNetConfig(k=3, end_head=True)).eval()
        with torch.no_grad():
            out = net(torch.rand(2, 4, 64, 64))
        assert out["end_logits"].shape == (2, 3, 64, 64)
        p = end_probability(out["end_logits"])
        assert torch.allclose(p.sum(dim=(2, 3)), torch.ones(2, 3))

    def test_ends_false_skips_the_head_and_keeps_the_proposals(self) -> None:
        net = TPNet(TPNetConfig(end_head=True)).eval()
        x = torch.rand(1, 4, 32, 32)
        with torch.no_grad():
            full, light = net(x), net(x, ends=False)
        assert "end_logits" not in light and "end_logits" not in TPNet(TPNetConfig()).eval()(x)
        assert torch.equal(full["logits"], light["logits"])

    def test_end_maps_later_from_the_kept_features_are_the_same(self) -> None:
        net = TPNet(TPNetConfig(end_head=True)).eval()
        x = torch.rand(3, 4, 32, 32)
        with torch.no_grad():
            full, kept = net(x), net(x, ends=False, features=True)
            later = net.end_logits(kept["decoder"][1:], kept["main_half"][1:])  # a subset of the batch
        assert "end_logits" not in kept and torch.equal(kept["logits"], full["logits"])
        assert torch.allclose(later, full["end_logits"][1:], atol=1e-6)
        with pytest.raises(ValueError, match="no end head"):
            TPNet(TPNetConfig()).eval().end_logits(kept["decoder"], kept["main_half"])

    def test_end_loss_cannot_reshape_the_proposals(self) -> None:
        # the head reads the proposals' heat detached: its gradient reaches the shared decoder, not the heads
        net = TPNet(TPNetConfig(end_head=True))
        net(torch.rand(2, 4, 32, 32))["end_logits"].sum().backward()
        assert net.main_head.weight.grad is None and net.main_body[0].weight.grad is None
        assert net.dec1[0].weight.grad is not None and float(net.dec1[0].weight.grad.abs().sum()) > 0
        assert all(p.grad is not None for p in net.end_head.parameters())  # type: ignore[union-attr]
