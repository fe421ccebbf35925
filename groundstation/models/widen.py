"""Start a wider TPNet from a trained narrower one without losing what it learned (Net2WiderNet).

Chen, Goodfellow and Shlens, "Net2Net: accelerating learning via knowledge transfer" (ICLR 2016):
a layer's channels are copied (new channel j is old channel j mod c), and the next layer's weights
on the copies are split so that they add up to the original weight. The wider network then computes
exactly what the narrow one did (every copy of a channel carries the same activation, BatchNorm
included), so training goes on from the narrow network's loss instead of from scratch.

The split is random per weight (shares 1 +- 2 * split_jitter, normalised to sum to 1; for two copies
between 0.5 - split_jitter and 0.5 + split_jitter) rather than even: with even shares the copies would
get equal gradients and stay copies forever. Each width must be a whole multiple of the old one.
"""

from __future__ import annotations

import torch

from groundstation.models.tpnet import TPNetConfig

# Which width group each TPNet tensor's output (dim 0) and input (dim 1) channels belong to:
# 0, 1, 2 = widths[0..2], None = fixed (the 16 space-to-depth inputs, the 2k head outputs, k scores).
# conf_head's input is the concatenation of the pooled widths[2] and widths[0] features.
_LAYERS: dict[str, tuple[int | None, tuple[int | None, ...]]] = {
    "stem": (0, (None,)),
    "enc1": (0, (0,)),
    "enc2.0": (1, (0,)),
    "enc2.1": (1, (1,)),
    "enc3.0": (2, (1,)),
    "enc3.1": (2, (2,)),
    "enc3.2": (2, (2,)),
    "red3": (1, (2,)),
    "dec2": (1, (1,)),
    "red2": (0, (1,)),
    "dec1": (0, (0,)),
    "aux_head": (None, (0,)),
    "main_body": (0, (0,)),
    "main_head": (None, (0,)),
    "conf_head": (None, (2, 0)),
}


class WidenError(ValueError):
    """The two configs differ in more than widths, or a new width is not a multiple of the old."""


def _factors(old: TPNetConfig, new: TPNetConfig) -> tuple[int, int, int]:
    if old.end_head or new.end_head:
        raise WidenError("a TPNet with an end head cannot be widened: widen first, then add the head (train.end_head)")
    same = {**vars(old), "widths": None} == {**vars(new), "widths": None}
    if not same:
        raise WidenError(f"only widths may differ: {vars(old)} vs {vars(new)}")
    out = []
    for o, n in zip(old.widths, new.widths, strict=True):
        if n < o or n % o:
            raise WidenError(f"widths {list(new.widths)} are not whole multiples of {list(old.widths)}")
        out.append(n // o)
    return out[0], out[1], out[2]


def _layer_of(name: str) -> str:
    """'enc2.0.1.weight' -> 'enc2.0': the conv-BN-ReLU block or plain layer a tensor belongs to."""
    for prefix in sorted(_LAYERS, key=len, reverse=True):
        if name.startswith(prefix + "."):
            return prefix
    raise WidenError(f"no widening rule for parameter {name}")


def widen_tpnet_state(
    state: dict[str, torch.Tensor],
    old: TPNetConfig,
    new: TPNetConfig,
    split_jitter: float = 0.2,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """A state dict for TPNet(new) that computes what TPNet(old) with `state` computes."""
    factors = _factors(old, new)
    if not 0.0 <= split_jitter < 0.5:
        raise WidenError(f"split_jitter: expected [0, 0.5), got {split_jitter}")

    def copies(group: int) -> torch.Tensor:  # new channel -> old channel
        return torch.arange(new.widths[group]) % old.widths[group]

    def in_index_and_share(groups: tuple[int | None, ...], n_fixed: int) -> tuple[torch.Tensor, torch.Tensor]:
        if groups == (None,):
            return torch.arange(n_fixed), torch.ones(n_fixed)
        idx, share, base = [], [], 0
        for g in groups:
            assert g is not None, "a fixed input group stands alone"
            idx.append(base + copies(g))
            share.append(torch.full((new.widths[g],), 1.0 / factors[g]))
            base += old.widths[g]
        return torch.cat(idx), torch.cat(share)

    out: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        out_group, in_groups = _LAYERS[_layer_of(name)]
        w = t
        if w.ndim >= 1 and out_group is not None:
            w = w[copies(out_group)]
        if w.ndim >= 2:  # conv or linear weight: spread each input over its copies
            idx, share = in_index_and_share(in_groups, w.shape[1])
            w = w[:, idx]
            shape = (1, -1) + (1,) * (w.ndim - 2)
            w = w * share.view(shape)
            w = _jitter_split(w, in_groups, new, factors, split_jitter, generator)
        out[name] = w.clone()
    return out


def _jitter_split(
    w: torch.Tensor,
    in_groups: tuple[int | None, ...],
    new: TPNetConfig,
    factors: tuple[int, int, int],
    jitter: float,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """Replace the even split over a channel's f copies by random shares that still sum to 1."""
    if jitter == 0.0 or in_groups == (None,):
        return w
    w = w.clone()
    base = 0
    for g in in_groups:
        assert g is not None
        f, c_new = factors[g], new.widths[g]
        if f > 1:
            block = w[:, base : base + c_new]
            blocks = block.reshape(block.shape[0], f, c_new // f, *block.shape[2:])  # copy j of channel i at j*c+i
            r = 1.0 + (torch.rand(blocks.shape, generator=generator) * 2.0 - 1.0) * (2.0 * jitter)
            shares = r / r.sum(dim=1, keepdim=True)
            w[:, base : base + c_new] = (blocks.sum(dim=1, keepdim=True) * shares).reshape(block.shape)
        base += c_new
    return w
