"""TSNet: one proposal map -> T waypoints in grid cells (row, col).

As in the paper: a 7x7 conv, then three stride-2 convs, then three stacked LSTM layers that are fed
the previously predicted coordinate at every step. The 7x7 conv has stride 2 too (documented
choice, 4x cheaper on CPU). Beyond the paper: the occupied channel rides along with the proposal
(in_channels = 2) so that the regressed polyline can keep out of walls, and the first waypoint is
the drone itself (the grid centre), fixed rather than learnt.

Shapes: input (N, C, H, W) float, channel 0 = traversable probability of the proposal,
channel 1 = occupied mask; output (N, T, 2) float in grid cells (row, col) from the top-left.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class TSNetConfig:
    in_channels: int = 2
    rows: int = 128
    cols: int = 128
    n_waypoints: int = 16  # T, including the first at the drone
    widths: tuple[int, int, int, int] = (8, 16, 32, 32)
    hidden: int = 64
    lstm_layers: int = 3


class TSNet(nn.Module):
    def __init__(self, cfg: TSNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w0, w1, w2, w3 = cfg.widths
        layers: list[nn.Module] = [nn.Conv2d(cfg.in_channels, w0, 7, stride=2, padding=3), nn.ReLU(inplace=True)]
        for c_in, c_out in ((w0, w1), (w1, w2), (w2, w3)):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
        self.encoder = nn.Sequential(*layers)
        feat = w3 * (cfg.rows // 16) * (cfg.cols // 16)
        self.to_feature = nn.Sequential(nn.Linear(feat, cfg.hidden), nn.ReLU(inplace=True))
        self.to_state = nn.Linear(cfg.hidden, 2 * cfg.lstm_layers * cfg.hidden)
        # step input: previous coordinate (2) + image feature, so every step sees the proposal.
        # LSTMCells stacked by hand: one step at a time is ~2x cheaper than nn.LSTM calls on CPU.
        self.cells = nn.ModuleList(
            nn.LSTMCell(2 + cfg.hidden if i == 0 else cfg.hidden, cfg.hidden) for i in range(cfg.lstm_layers)
        )
        self.to_delta = nn.Linear(cfg.hidden, 2)
        self.scale: torch.Tensor
        self.register_buffer("scale", torch.tensor([cfg.rows / 2.0, cfg.cols / 2.0]), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C, H, W) -> waypoints (N, T, 2) in grid cells; waypoint 0 is the grid centre."""
        n = x.shape[0]
        cfg = self.cfg
        feature = self.to_feature(self.encoder(x).flatten(1))
        init = self.to_state(feature).view(n, cfg.lstm_layers, 2, cfg.hidden)
        state = [(torch.tanh(init[:, i, 0]), init[:, i, 1]) for i in range(cfg.lstm_layers)]
        prev = torch.zeros(n, 2, device=x.device, dtype=x.dtype)  # normalised: centre = 0, edges = +-1
        points = [prev]
        for _ in range(cfg.n_waypoints - 1):
            inp = torch.cat([prev, feature], dim=1)
            for i, cell in enumerate(self.cells):
                state[i] = cell(inp, state[i])
                inp = state[i][0]
            prev = prev + self.to_delta(inp)
            points.append(prev)
        normalised = torch.stack(points, dim=1)
        return (normalised + 1.0) * self.scale
