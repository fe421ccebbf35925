"""TSNet: shapes, first waypoint at the drone, gradients, dependence on the input map."""

from __future__ import annotations

import torch
from torch import nn

from groundstation.models.tsnet import TSNet, TSNetConfig


class TestTSNet:
    def test_shapes_and_start_at_centre(self) -> None:
        net = TSNet(TSNetConfig(rows=64, cols=64, n_waypoints=10)).eval()
        wps = net(torch.rand(3, 2, 64, 64))
        assert wps.shape == (3, 10, 2)
        assert torch.allclose(wps[:, 0], torch.full((3, 2), 32.0))

    def test_architecture_as_in_the_paper(self) -> None:
        net = TSNet(TSNetConfig())
        convs = [m for m in net.encoder if isinstance(m, nn.Conv2d)]
        assert convs[0].kernel_size == (7, 7)
        assert [m.stride for m in convs[1:]] == [(2, 2)] * 3
        assert len(net.cells) == 3 and all(isinstance(c, nn.LSTMCell) for c in net.cells)

    def test_gradients_reach_every_parameter(self) -> None:
        net = TSNet(TSNetConfig(rows=64, cols=64))
        net(torch.rand(2, 2, 64, 64)).sum().backward()
        for name, p in net.named_parameters():
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name

    def test_output_depends_on_the_proposal(self) -> None:
        torch.manual_seed(0)
        net = TSNet(TSNetConfig(rows=64, cols=64)).eval()
        a, b = torch.zeros(1, 2, 64, 64), torch.zeros(1, 2, 64, 64)
        a[0, 0, :32, 28:36] = 1.0
        b[0, 0, 28:36, :32] = 1.0
        assert not torch.allclose(net(a)[:, 1:], net(b)[:, 1:])
