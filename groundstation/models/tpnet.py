"""TPNet: ego grid (4 x H x W) -> k trajectory proposals (k x 2 channels, softmax per proposal).

Encoder-decoder with additive skip connections; every 3x3 convolution is dilated (1x1 convs have
no spatial extent). The stem is a 2x2 space-to-depth then a dilated conv and the heads predict at H/2 x W/2, upsampled
bilinearly to H x W: a documented choice that makes CPU training and inference ~3x cheaper, and
paths (widened to ~5 cells for the loss) survive it. Deep supervision: an auxiliary head right
after the last decoder layer; the main head follows one more dilated conv. Beyond the paper: a
confidence logit per proposal from the pooled bottleneck and decoder features, and (`end_head`) an end
map per proposal: where its way leaves what the window knows, as a softmax over the grid's cells (the
geodesic waypoint rule weights a proposal's end bearing by it; `groundstation.flight.waypoints`). The
end head reads the decoder features and the proposals' own traversable probability, so it can be
trained alone on a frozen TPNet (`train.freeze_trunk`).

Shapes: input (N, 4, H, W) float in {0, 1}, H and W divisible by 8 (16 with the end head, whose widest
conv is dilated 8 at half resolution); logits (N, k, 2, H, W); end_logits
(N, k, H, W).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class TPNetConfig:
    k: int = 4  # number of proposals
    in_channels: int = 4  # occupied, free, unknown, track
    widths: tuple[int, int, int] = (12, 24, 48)  # channels at 1/2, 1/4, 1/8 resolution
    dilation: int = 2  # base dilation; the deeper encoder convs use 2x this (1 = the no-dilation ablation)
    skips: bool = True
    deep_supervision: bool = True
    end_head: bool = False  # an end map per proposal (end_logits)


class DilatedConv2d(nn.Conv2d):
    """3x3 conv with dilation d and 'same' zero padding, computed as a plain 3x3 conv on the d x d
    interleaved sub-grids (space-to-batch). Identical result; on CPU the backward pass of PyTorch's
    native dilated conv is ~4x slower than this. H and W must be divisible by d. Exported to ONNX it is the
    native dilated conv: OpenVINO runs that in 60% of the time of the space-to-batch graph."""

    def __init__(self, c_in: int, c_out: int, dilation: int) -> None:
        super().__init__(c_in, c_out, 3, padding=dilation, dilation=dilation, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self.dilation[0]
        if d == 1:
            return F.conv2d(x, self.weight, self.bias, 1, 1)
        if torch.onnx.is_in_onnx_export():
            return F.conv2d(x, self.weight, self.bias, 1, d, d)
        n, c, h, w = x.shape
        if h % d or w % d:
            raise ValueError(f"input {h}x{w} is not divisible by the dilation {d}")
        sub = x.view(n, c, h // d, d, w // d, d).permute(0, 3, 5, 1, 2, 4).reshape(n * d * d, c, h // d, w // d)
        y = F.conv2d(sub, self.weight, self.bias, 1, 1)
        return y.view(n, d, d, -1, h // d, w // d).permute(0, 3, 4, 1, 5, 2).reshape(n, -1, h, w)


def _conv(c_in: int, c_out: int, dilation: int) -> nn.Sequential:
    return nn.Sequential(DilatedConv2d(c_in, c_out, dilation), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class TPNet(nn.Module):
    def __init__(self, cfg: TPNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w1, w2, w3 = cfg.widths
        d = cfg.dilation
        d2 = 2 * d if d > 1 else 1
        self.stem = _conv(4 * cfg.in_channels, w1, d)  # after a 2x2 space-to-depth: stride 2 without a strided conv
        self.enc1 = _conv(w1, w1, d)
        self.enc2 = nn.Sequential(_conv(w1, w2, d), _conv(w2, w2, d2))
        self.enc3 = nn.Sequential(_conv(w2, w3, d), _conv(w3, w3, d2), _conv(w3, w3, d))
        # decoder: 1x1 reduce at low resolution, upsample, add the skip, dilated conv
        self.red3 = nn.Conv2d(w3, w2, 1)
        self.dec2 = _conv(w2, w2, d)
        self.red2 = nn.Conv2d(w2, w1, 1)
        self.dec1 = _conv(w1, w1, d)
        # absent without deep supervision so DDP sees no unused parameters
        self.aux_head = nn.Conv2d(w1, 2 * cfg.k, 1) if cfg.deep_supervision else None
        self.main_body = _conv(w1, w1, d)
        self.main_head = nn.Conv2d(w1, 2 * cfg.k, 1)
        self.conf_head = nn.Linear(w3 + w1, cfg.k)
        # ends: a wider view (dilations d, 2d, 4d) over the decoder features and each proposal's heat
        self.end_head = (
            nn.Sequential(
                _conv(w1 + cfg.k, w1, d),
                _conv(w1, w1, 2 * d),
                _conv(w1, w1, 4 * d),
                nn.Conv2d(w1, cfg.k, 1),
            )
            if cfg.end_head
            else None
        )

    def _up(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2.0, mode="nearest")
        return x + skip if self.cfg.skips else x

    def _full(self, logits: torch.Tensor, n: int, h: int, w: int) -> torch.Tensor:
        up = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        return up.view(n, self.cfg.k, 2, h, w)

    def forward(self, x: torch.Tensor, ends: bool = True, features: bool = False) -> dict[str, torch.Tensor]:
        """x (N, 4, H, W) -> logits (N, k, 2, H, W), aux_logits (same; training only), conf_logits (N, k),
        end_logits (N, k, H, W) with end_head unless `ends` is False (TSNet waypoints do not read them).
        features: also return what `end_logits` needs, `decoder` (N, w1, H/2, W/2) and `main_half`
        (N, 2k, H/2, W/2), so a caller can compute the end maps later, only where it needs them."""
        n, _, h, w = x.shape
        s1 = self.enc1(self.stem(F.pixel_unshuffle(x, 2)))
        s2 = self.enc2(F.max_pool2d(s1, 2))
        b = self.enc3(F.max_pool2d(s2, 2))
        y = self.dec2(self._up(self.red3(b), s2))
        y = self.dec1(self._up(self.red2(y), s1))
        main = self.main_head(self.main_body(y))
        out = {"logits": self._full(main, n, h, w)}
        if self.end_head is not None and ends:
            out["end_logits"] = self.end_logits(y, main)
        if features:
            out["decoder"], out["main_half"] = y, main
        if self.aux_head is not None and self.training:
            out["aux_logits"] = self._full(self.aux_head(y), n, h, w)
        pooled = torch.cat([b.mean(dim=(2, 3)), y.mean(dim=(2, 3))], dim=1)
        out["conf_logits"] = self.conf_head(pooled)
        return out

    def end_logits(self, decoder: torch.Tensor, main_half: torch.Tensor) -> torch.Tensor:
        """Decoder features (N, w1, H/2, W/2) and main-head logits (N, 2k, H/2, W/2) -> end logits (N, k, H, W)."""
        if self.end_head is None:
            raise ValueError("this TPNet has no end head (train.end_head)")
        n, _, h2, w2 = main_half.shape
        # the heat enters detached: the end loss must not reshape the proposals
        heat = torch.softmax(main_half.detach().view(n, self.cfg.k, 2, h2, w2), dim=2)[:, :, 1]
        end = self.end_head(torch.cat([decoder, heat], dim=1))
        return F.interpolate(end, size=(2 * h2, 2 * w2), mode="bilinear", align_corners=False)


def traversable_probability(logits: torch.Tensor) -> torch.Tensor:
    """(N, k, 2, H, W) logits -> (N, k, H, W) probability of channel 1 (traversable) per proposal."""
    return torch.softmax(logits, dim=2)[:, :, 1]


def end_probability(end_logits: torch.Tensor) -> torch.Tensor:
    """(N, k, H, W) end logits -> (N, k, H, W) probability that the proposal's way ends at each cell."""
    n, k, h, w = end_logits.shape
    return torch.softmax(end_logits.reshape(n, k, h * w), dim=2).view(n, k, h, w)
