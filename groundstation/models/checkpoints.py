"""Checkpoints that carry their model config (nanoGPT style): rebuild the network from the file alone.

A checkpoint is a dict saved with torch.save and loaded with weights_only=True:
  format (int), kind ('tpnet' | 'tsnet'), model_config (dict), state_dict, grid {rows, cols,
  resolution_m}, train_config (dict), epoch, step, elapsed_s, metrics (dict), and for resumable
  files optimizer (state dict) and batch_in_epoch.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from groundstation.models.tpnet import TPNet, TPNetConfig
from groundstation.models.tsnet import TSNet, TSNetConfig

FORMAT = 1
KINDS = ("tpnet", "tsnet")


class CheckpointError(ValueError):
    """Missing, unreadable or mismatched checkpoint file."""


def model_config_dict(cfg: TPNetConfig | TSNetConfig) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def model_config_from_dict(kind: str, model_config: dict[str, Any]) -> TPNetConfig | TSNetConfig:
    """The config dataclass of `kind` from a config dict (lists become tuples); unknown keys are an error."""
    cls_cfg: type[TPNetConfig] | type[TSNetConfig]
    if kind == "tpnet":
        cls_cfg = TPNetConfig
    elif kind == "tsnet":
        cls_cfg = TSNetConfig
    else:
        raise CheckpointError(f"unknown model kind {kind!r} (known: {', '.join(KINDS)})")
    names = {f.name for f in dataclasses.fields(cls_cfg)}
    unknown = set(model_config) - names
    if unknown:
        raise CheckpointError(f"{kind} config has unknown keys {sorted(unknown)}")
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in model_config.items()}
    return cls_cfg(**values)


def build_model(kind: str, model_config: dict[str, Any]) -> nn.Module:
    """Network of `kind` from a config dict (see `model_config_from_dict`)."""
    cfg = model_config_from_dict(kind, model_config)
    return TPNet(cfg) if isinstance(cfg, TPNetConfig) else TSNet(cfg)


def save(path: str | Path, ckpt: dict[str, Any]) -> None:
    """Write atomically (temp file + rename) so a killed run never leaves a torn checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def load(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Read and check a checkpoint dict; `kind` (if given) must match."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"checkpoint {path} is not readable: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a forkpath format-{FORMAT} checkpoint")
    for key in ("kind", "model_config", "state_dict", "grid"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks '{key}'")
    if kind is not None and ckpt["kind"] != kind:
        raise CheckpointError(f"checkpoint {path} holds a {ckpt['kind']}, expected a {kind}")
    return ckpt


def load_model(path: str | Path, kind: str | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the network from a checkpoint and load its weights (eval mode)."""
    ckpt = load(path, kind)
    model = build_model(ckpt["kind"], ckpt["model_config"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {path}: weights do not match its model config: {exc}") from exc
    return model.eval(), ckpt
