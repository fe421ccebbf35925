"""`forkpath train tpnet|tsnet`: one readable training script for both networks.

CPU by default. Under torchrun (WORLD_SIZE > 1) it runs DDP over gloo, one shard of every epoch
per process; only rank 0 validates, logs and writes checkpoints. Every epoch ends with a
validation pass and one JSON line in OUT/metrics.jsonl; OUT/last.pt (with optimizer state) is
written at least every `train.checkpoint_every_s` and `--resume` continues from it; OUT/best.pt holds
the best validation weights only (the file to ship).

Optimiser: AdamW with warm-up and cosine decay by default: on a 20-minute CPU budget it converges
in far fewer steps than the paper's SGD; `--set train.optimizer='sgd' --set train.lr=0.05
--set train.lr_decay='step'` gives the paper's SGD with step decay. With `train.time_budget_s`
the schedule is driven by whichever of steps or wall time runs out first.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from common.cli import UserError, add_config_arguments, config_from_args, signals_deferred
from common.config import TRAIN_DEVICES, TrainConfig
from common.messages import GridChannel
from groundstation.flight.planner import tsnet_input
from groundstation.models import checkpoints
from groundstation.models.tpnet import TPNetConfig, end_probability, traversable_probability
from groundstation.models.tsnet import TSNetConfig
from groundstation.models.widen import WidenError, widen_tpnet_state
from groundstation.training.losses import (
    TPNetLossWeights,
    dilate_paths,
    end_loss,
    head_win_counts,
    matched_ends,
    obstacle_loss,
    pair_losses,
    sample_goal,
    tpnet_loss,
    waypoint_loss,
    wta_epsilon,
)

log = logging.getLogger("forkpath.train")


@dataclass
class Split:
    """One dataset split held in memory (uint8 grids are ~200 kB a sample).

    grids (N, 4, H, W) uint8; path_masks (N, G, H, W) uint8; waypoints (N, G, T, 2) float32 (row, col);
    n_goals (N,) int64.
    """

    grids: torch.Tensor
    path_masks: torch.Tensor
    waypoints: torch.Tensor
    n_goals: torch.Tensor

    def __len__(self) -> int:
        return int(self.grids.shape[0])

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], limit: int = 0) -> Split:
        """Check shapes and dtypes of the dataset arrays and wrap them (first `limit` samples if > 0)."""
        for key in ("grids", "path_masks", "waypoints", "n_goals"):
            if key not in arrays:
                raise UserError(f"dataset lacks '{key}'")
        sl = slice(0, limit) if limit > 0 else slice(None)
        grids = torch.as_tensor(np.ascontiguousarray(arrays["grids"][sl]))
        masks = torch.as_tensor(np.ascontiguousarray(arrays["path_masks"][sl]))
        wps = torch.as_tensor(np.ascontiguousarray(arrays["waypoints"][sl], dtype=np.float32))
        n_goals = torch.as_tensor(np.asarray(arrays["n_goals"][sl], dtype=np.int64))
        n = grids.shape[0]
        if grids.dtype != torch.uint8 or grids.ndim != 4 or grids.shape[1] != 4:
            raise UserError(f"grids: expected (N, 4, H, W) uint8, got {tuple(grids.shape)} {grids.dtype}")
        if masks.ndim != 4 or masks.shape[0] != n or masks.shape[2:] != grids.shape[2:]:
            raise UserError(f"path_masks: expected (N, G, H, W) matching grids, got {tuple(masks.shape)}")
        if wps.ndim != 4 or wps.shape[:2] != masks.shape[:2] or wps.shape[3] != 2:
            raise UserError(f"waypoints: expected (N, G, T, 2), got {tuple(wps.shape)}")
        if n_goals.shape != (n,) or bool((n_goals < 0).any()) or bool((n_goals > masks.shape[1]).any()):
            raise UserError("n_goals: expected (N,) with values in [0, G]")
        return Split(grids, masks.to(torch.uint8), wps, n_goals)


def load_split(root: str, split: str, limit: int = 0) -> tuple[Split, dict[str, Any]]:
    """Read a split of `forkpath datagen` datasets into memory -> (Split, grid {rows, cols, resolution_m}).

    root: one dataset directory, or several separated by commas (their splits are concatenated in
    that order; they must share the grid)."""
    from groundstation.datagen.dataset import DatasetError, ShardDataset, read_shard  # owned by datagen

    roots = [r.strip() for r in root.split(",") if r.strip()]
    if not roots:
        raise UserError("no dataset given (train.data is empty)")
    parts: list[dict[str, np.ndarray]] = []
    first: tuple[str, dict[str, Any]] | None = None  # the first dataset that gave samples, and its grid
    total = 0
    for one in roots:
        try:
            ds = ShardDataset(one, split)
            n_before = len(parts)
            for shard in ds.shards:  # whole shards at once: far faster than item by item
                if limit > 0 and total >= limit:
                    break
                parts.append(read_shard(shard))
                total += len(parts[-1]["grids"])
        except DatasetError as exc:
            raise UserError(str(exc)) from exc
        if len(parts) > n_before:  # a dataset that gave samples must match the first one's grid
            grid = grid_from_manifest(ds.manifest, parts[-1]["grids"].shape[2:])
            if first is None:
                first = (one, grid)
            elif grid != first[1]:
                raise UserError(f"datasets {first[0]} and {one} have different grids: {first[1]} vs {grid}")
    if total == 0 or first is None:
        raise UserError(f"dataset {root} has no '{split}' samples")
    keys = ("grids", "path_masks", "waypoints", "n_goals")
    try:
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    except ValueError as exc:  # e.g. a different G_max or T
        raise UserError(f"datasets {root} cannot be joined: {exc}") from exc
    return Split.from_arrays(arrays, limit), first[1]


def grid_from_manifest(manifest: dict[str, Any], shape: tuple[int, ...]) -> dict[str, Any]:
    spec = manifest.get("grid") or manifest.get("grid_spec") or {}
    resolution = float(spec.get("resolution_m", 0.05))
    return {"rows": int(shape[0]), "cols": int(shape[1]), "resolution_m": resolution}


# --------------------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str) -> torch.device:
    """train.device -> this process's device: 'cuda' is GPU LOCAL_RANK (torchrun sets it; 0 alone)."""
    if name not in TRAIN_DEVICES:
        raise UserError(f"train.device: {name!r} is not one of {', '.join(TRAIN_DEVICES)}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UserError(f"train.device='cuda': this torch ({torch.__version__}) sees no CUDA GPU; use 'cpu' or 'auto'")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())


def setup_distributed(device: torch.device) -> Dist:
    """torchrun sets WORLD_SIZE/RANK/MASTER_ADDR; gloo between CPU processes (also across machines),
    nccl between GPUs."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), device)


def _any_rank(flag: bool, d: Dist) -> bool:
    if d.world == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=d.device)  # nccl reduces GPU tensors only
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# --------------------------------------------------------------------------- batches


def _flip(batch: dict[str, torch.Tensor], cols: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Mirror a random half of the batch left-right (cols -> W - cols for waypoints)."""
    n = batch["grids"].shape[0]
    f = (torch.rand(n, generator=gen) < 0.5).to(batch["grids"].device)  # drawn on the CPU generator
    out = dict(batch)
    for key in ("grids", "path_masks"):
        out[key] = torch.where(f.view(n, 1, 1, 1), batch[key].flip(-1), batch[key])
    mirrored = batch["waypoints"].clone()
    mirrored[..., 1] = cols - mirrored[..., 1]
    out["waypoints"] = torch.where(f.view(n, 1, 1, 1), mirrored, batch["waypoints"])
    return out


def _batch(split: Split, idx: torch.Tensor, device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """The samples idx of a split (held on the CPU), on `device` (None: where the split is)."""
    b = {
        "grids": split.grids[idx],
        "path_masks": split.path_masks[idx],
        "waypoints": split.waypoints[idx],
        "n_goals": split.n_goals[idx],
    }
    return b if device is None else {k: v.to(device, non_blocking=True) for k, v in b.items()}


def soft_proposal(mask: torch.Tensor, radius_cells: torch.Tensor | int, blur_cells: int = 2) -> torch.Tensor:
    """A proposal-like map from a ground-truth path: widen by radius (per sample), then box blur.

    mask (B, H, W) {0,1}; radius_cells int or (B,) int64 in [0, 4] -> (B, H, W) float in [0, 1].
    """
    m = mask.float().unsqueeze(1)
    radius = torch.as_tensor(radius_cells, device=m.device).expand(m.shape[0])
    widened = torch.stack([F.max_pool2d(m, 2 * r + 1, 1, r) for r in range(5)], dim=0)  # (5, B, 1, H, W)
    m = widened[radius, torch.arange(m.shape[0], device=m.device)]
    k = 2 * blur_cells + 1
    return F.avg_pool2d(m, k, 1, blur_cells, count_include_pad=False).squeeze(1)


def geodesic_targets(
    grids: torch.Tensor, prob: torch.Tensor, end_prob: torch.Tensor | None, heads: torch.Tensor, fallback: torch.Tensor
) -> torch.Tensor:
    """The paper's TSNet target: the planned path to where proposal `heads[i]` of scene i leaves the map.

    grids (B, 4, H, W) uint8, prob (B, k, H, W), end_prob (B, k, H, W) or None, heads (B,) int64,
    fallback (B, T, 2) -> (B, T, 2): what the Planner's geodesic mode gives that proposal
    (`refine.geodesic_waypoints`, ends chosen jointly over the scene's k proposals), `fallback` where
    no such path exists."""
    from groundstation.flight.waypoints import geodesic_waypoints

    k = prob.shape[1]
    out = fallback.detach().cpu().clone()  # the planner works on numpy arrays
    grids_np, prob_np = grids.cpu().numpy(), prob.float().cpu().numpy()
    end_np = None if end_prob is None else end_prob.float().cpu().numpy()
    for i in range(grids_np.shape[0]):
        fb = np.repeat(out[i].numpy()[None], k, axis=0)
        wps = geodesic_waypoints(grids_np[i], prob_np[i], fb, end_prob=None if end_np is None else end_np[i])
        out[i] = torch.from_numpy(wps[int(heads[i])])
    return out.to(fallback.device)


def tsnet_inputs(
    batch: dict[str, torch.Tensor],
    gen: torch.Generator,
    train: bool,
    tpnet: nn.Module | None,
    tpnet_share: float,
    path_radius_cells: int,
    targets: str = "labeller",
) -> tuple[torch.Tensor, torch.Tensor]:
    """One (proposal, occupied) input and its waypoint target per sample that has a goal.

    -> x (B', 2, H, W) float, target (B', T, 2). Proposals come from the ground-truth mask (softened,
    randomly widened while training; target: that path's waypoints) or, for a `tpnet_share` of samples,
    from TPNet (what TSNet sees at inference). targets 'labeller': TPNet's head that best matches the
    ground truth, target the ground-truth waypoints; 'geodesic' (the paper's): a random head, target the
    planned path to where that proposal leaves the map (`geodesic_targets`), so input and target always
    agree, also for heads on a way the labeller did not take.
    """
    keep = batch["n_goals"] > 0
    b = {k: v[keep] for k, v in batch.items()}
    n, dev = b["grids"].shape[0], b["grids"].device  # random draws on the CPU generator, then moved
    goal = sample_goal(b["n_goals"], gen) if train else torch.zeros(n, dtype=torch.long, device=dev)
    rows = torch.arange(n, device=dev)
    mask = b["path_masks"][rows, goal]
    radius = torch.randint(1, 5, (n,), generator=gen) if train else torch.full((n,), 2)
    proposal = soft_proposal(mask, radius.to(dev))
    target = b["waypoints"][rows, goal]
    if tpnet is not None and n > 0:
        use = (torch.rand(n, generator=gen) < tpnet_share).to(dev)
        if bool(use.any()):
            with torch.no_grad():
                out = tpnet(b["grids"][use].float(), ends=targets == "geodesic")
                prob = traversable_probability(out["logits"])
                sel = torch.arange(prob.shape[0], device=dev)
                if targets == "geodesic":
                    head = torch.randint(0, prob.shape[1], (prob.shape[0],), generator=gen).to(dev)
                    end_prob = end_probability(out["end_logits"]) if "end_logits" in out else None
                    target = target.clone()
                    target[use] = geodesic_targets(b["grids"][use], prob, end_prob, head, target[use])
                else:
                    pairs = pair_losses(out["logits"], dilate_paths(mask[use].unsqueeze(1), path_radius_cells), 10.0)
                    head = pairs[:, :, 0].argmin(dim=1)
                proposal[use] = prob[sel, head]
    return tsnet_input(proposal, b["grids"][:, GridChannel.OCCUPIED]), target


# --------------------------------------------------------------------------- schedule


def lr_factor(cfg: TrainConfig, step: int, progress: float) -> float:
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
    if cfg.lr_decay == "cosine":
        return warm * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))
    if cfg.lr_decay == "step":
        return warm * (1.0 if progress < 0.6 else 0.1 if progress < 0.85 else 0.01)
    raise UserError(f"train.lr_decay: unknown {cfg.lr_decay!r} (use 'cosine' or 'step')")


def make_optimizer(cfg: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    raise UserError(f"train.optimizer: unknown {cfg.optimizer!r} (use 'adamw' or 'sgd')")


def model_config_for(kind: str, cfg: TrainConfig, grid: dict[str, Any], n_waypoints: int) -> dict[str, Any]:
    if kind == "tpnet":
        if len(cfg.widths) != 3 or min(cfg.widths) < 1:
            raise UserError(f"train.widths: expected 3 positive channel counts, got {cfg.widths}")
        widths = (cfg.widths[0], cfg.widths[1], cfg.widths[2])
        return checkpoints.model_config_dict(
            TPNetConfig(
                k=cfg.k,
                widths=widths,
                skips=cfg.skips,
                dilation=cfg.dilation,
                deep_supervision=cfg.deep_supervision,
                end_head=cfg.end_head,
            )
        )
    if kind == "tsnet":
        return checkpoints.model_config_dict(TSNetConfig(rows=grid["rows"], cols=grid["cols"], n_waypoints=n_waypoints))
    raise UserError(f"unknown model {kind!r} (use tpnet or tsnet)")


# --------------------------------------------------------------------------- validation


def _chunks(n: int, size: int) -> Iterator[torch.Tensor]:
    for start in range(0, n, size):
        yield torch.arange(start, min(n, start + size))


@torch.no_grad()
def validate_tpnet(model: nn.Module, split: Split, cfg: TrainConfig) -> dict[str, Any]:
    """Deterministic: the hard minimum over k for every valid goal (not one random draw). Leaves the
    model in eval mode (the training loop sets its own mode back)."""
    model.eval()
    device = next(model.parameters()).device
    w = _loss_weights(cfg)
    td_sum, obs_sum, end_sum, end_m_sum, pairs_n, batches = 0.0, 0.0, 0.0, 0.0, 0, 0
    has_end = False
    wins = torch.zeros(cfg.k, dtype=torch.long)
    for idx in _chunks(len(split), cfg.batch_size):
        b = _batch(split, idx, device)
        out = model(b["grids"].float())
        pairs = pair_losses(out["logits"], dilate_paths(b["path_masks"], cfg.path_radius_cells), w.pos_weight)
        valid = torch.arange(pairs.shape[2], device=device).unsqueeze(0) < b["n_goals"].unsqueeze(1)  # (N, G)
        best, winner = pairs.min(dim=1)  # (N, G)
        td_sum += float(best[valid].sum())
        pairs_n += int(valid.sum())
        wins += torch.bincount(winner[valid], minlength=cfg.k)[: cfg.k].cpu()
        obs_sum += float(obstacle_loss(out["logits"], b["grids"][:, GridChannel.OCCUPIED]))
        has_end = "end_logits" in out
        if has_end:  # the best-matching head's end map against its goal
            head_of = torch.where(valid, winner, torch.full_like(winner, -1))
            goals = b["waypoints"][:, :, -1]
            end_sum += float(end_loss(out["end_logits"], goals, head_of, w.end_sigma_cells)) * int(valid.sum())
            end_m_sum += float(_end_error_cells(out["end_logits"], goals, head_of).sum())
        batches += 1
    td = td_sum / max(1, pairs_n)
    obs = obs_sum / max(1, batches)
    loss = td + cfg.obstacle_lambda * obs
    res: dict[str, Any] = {"val_td": td, "val_obs": obs, "val_head_wins": wins.tolist()}
    if has_end:
        end = end_sum / max(1, pairs_n)
        res.update(val_end=end, val_end_error_cells=end_m_sum / max(1, pairs_n))
        loss += cfg.end_weight * end
    return {"val_loss": loss, **res}


def _end_error_cells(end_logits: torch.Tensor, goals_rc: torch.Tensor, head_of: torch.Tensor) -> torch.Tensor:
    """Distance (cells) from each matched head's most likely end cell to its goal -> (M,)."""
    maps, goals = matched_ends(end_logits, goals_rc, head_of)
    w = end_logits.shape[3]
    flat = maps.flatten(1).argmax(dim=1)
    cell = torch.stack([flat // w, flat % w], dim=1).float() + 0.5
    return (cell - goals).norm(dim=1)


@torch.no_grad()
def validate_tsnet(
    model: nn.Module, split: Split, cfg: TrainConfig, grid: dict[str, Any], teacher: nn.Module | None = None
) -> dict[str, Any]:
    """ADE / FDE on the first goal of every sample: on TPNet's proposals when training with a teacher
    (what TSNet sees in use), else on softened ground-truth masks. Leaves the model in eval mode."""
    model.eval()
    gen = torch.Generator().manual_seed(0)
    sq, ade, fde, n = 0.0, 0.0, 0.0, 0
    for idx in _chunks(len(split), cfg.batch_size):
        b = _batch(split, idx, next(model.parameters()).device)
        x, target = tsnet_inputs(b, gen, False, teacher, 1.0, cfg.path_radius_cells, cfg.tsnet_targets)
        if x.shape[0] == 0:
            continue
        pred = model(x)
        sq += float(waypoint_loss(pred, target, grid["rows"], grid["cols"])) * x.shape[0]
        dist_cells = (pred - target).norm(dim=2)
        ade += float(dist_cells.mean(dim=1).sum())
        fde += float(dist_cells[:, -1].sum())
        n += x.shape[0]
    res = grid["resolution_m"]
    n = max(1, n)
    return {"val_loss": sq / n, "val_ade_m": ade / n * res, "val_fde_m": fde / n * res}


def _loss_weights(cfg: TrainConfig) -> TPNetLossWeights:
    return TPNetLossWeights(cfg.pos_weight, cfg.obstacle_lambda, 1.0, cfg.conf_weight, cfg.end_weight)


# --------------------------------------------------------------------------- training


def _init_state(
    kind: str, cfg: TrainConfig, model_config: dict[str, Any], fresh: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """train.init_from's weights for `model_config`; a narrower TPNet is widened (groundstation.models.widen), and
    a TPNet without an end head gets `fresh`'s (the new model's initial) end head."""
    init = checkpoints.load(cfg.init_from, kind)
    state: dict[str, torch.Tensor] = init["state_dict"]
    if init["model_config"] == model_config:
        return state
    old_cfg = checkpoints.model_config_from_dict(kind, init["model_config"])
    new_cfg = checkpoints.model_config_from_dict(kind, model_config)
    if not (isinstance(old_cfg, TPNetConfig) and isinstance(new_cfg, TPNetConfig)):
        raise UserError(f"train.init_from: {cfg.init_from} has model config {init['model_config']}, not {model_config}")
    if new_cfg.end_head and not old_cfg.end_head and dataclasses.replace(old_cfg, end_head=True) == new_cfg:
        log.info("train.init_from: %s plus a new end head", cfg.init_from)
        return {**state, **{k: v for k, v in fresh.items() if k.startswith("end_head.")}}
    try:  # widen_tpnet_state checks that only the widths differ, by whole multiples
        state = widen_tpnet_state(state, old_cfg, new_cfg, generator=torch.Generator().manual_seed(cfg.seed))
    except WidenError as e:
        raise UserError(f"train.init_from: {cfg.init_from}: {e}") from None
    log.info(
        "train.init_from: widened %s from widths %s to %s", cfg.init_from, list(old_cfg.widths), list(new_cfg.widths)
    )
    return state


def _freeze_trunk(kind: str, cfg: TrainConfig, model: nn.Module) -> None:
    """train.freeze_trunk: only the end head learns; everything else keeps init_from's weights."""
    if kind != "tpnet" or not cfg.end_head or not cfg.init_from:
        raise UserError("train.freeze_trunk trains TPNet's end head alone: it needs train.end_head and train.init_from")
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("end_head."))


def _train_mode(model: nn.Module, cfg: TrainConfig) -> None:
    """Training mode; with a frozen trunk only the end head's (BatchNorm statistics of the rest stay put)."""
    if cfg.freeze_trunk:
        model.eval()
        model.end_head.train()  # type: ignore[union-attr]
    else:
        model.train()


@dataclass
class Progress:
    """Where a run is: saved in last.pt and restored by --resume."""

    epoch: int = 0
    step: int = 0
    batch_in_epoch: int = 0
    elapsed_before_s: float = 0.0
    best_val: float = math.inf


@dataclass
class Run:
    """Everything one training run holds, built by `_start_run`."""

    kind: str
    cfg: TrainConfig
    train_set: Split
    val_set: Split
    grid: dict[str, Any]
    device: torch.device
    d: Dist
    model: nn.Module
    net: nn.Module  # the model, or its DDP wrapper
    optimizer: torch.optim.Optimizer
    model_config: dict[str, Any]
    progress: Progress
    teacher: nn.Module | None  # TSNet's TPNet (train.tsnet_tpnet)
    radius_cells: int  # path widening left to do per batch (0 once the targets are widened up front)
    steps_per_epoch: int
    total_steps: int
    t_start: float
    out_dir: Path
    loss_weights: TPNetLossWeights
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    last_save: float = 0.0

    @property
    def last_path(self) -> Path:
        return self.out_dir / "last.pt"

    def progress_of(self, step: int) -> float:
        """Share of the run done: by steps, or by wall time when train.time_budget_s runs out first."""
        p = step / self.total_steps
        if self.cfg.time_budget_s > 0:
            p = max(p, (time.monotonic() - self.t_start) / self.cfg.time_budget_s)
        return p

    def checkpoint(self, with_optimizer: bool) -> dict[str, Any]:
        pr = self.progress
        c: dict[str, Any] = {
            "format": checkpoints.FORMAT,
            "kind": self.kind,
            "model_config": self.model_config,
            "state_dict": self.model.state_dict(),
            "grid": self.grid,
            "n_waypoints": int(self.train_set.waypoints.shape[2]),
            "train_config": dataclasses.asdict(self.cfg),
            "epoch": pr.epoch,
            "step": pr.step,
            "elapsed_s": time.monotonic() - self.t_start,
            "metrics": self.metrics,
            "best_val": pr.best_val,
            "train_samples": len(self.train_set),
            "world_size": self.d.world,
        }
        if with_optimizer:
            c["optimizer"] = self.optimizer.state_dict()
            c["batch_in_epoch"] = pr.batch_in_epoch
        return c

    def save_last(self) -> None:
        checkpoints.save(self.last_path, self.checkpoint(True))
        self.last_save = time.monotonic()


def _restore(
    kind: str,
    cfg: TrainConfig,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    model_config: dict[str, Any],
    last_path: Path,
    resume: bool,
    main: bool,
) -> Progress:
    """--resume's progress and weights from last.pt, else train.init_from's weights (if any) and a fresh start."""
    if not (resume and last_path.is_file()):
        if resume and main:
            log.info("--resume: no %s yet, starting fresh", last_path)
        if cfg.init_from:
            model.load_state_dict(_init_state(kind, cfg, model_config, model.state_dict()))
        return Progress()
    ckpt = checkpoints.load(last_path, kind)
    if ckpt["model_config"] != model_config:
        raise UserError(
            f"--resume: {last_path} was trained with {ckpt['model_config']}, config now gives {model_config}"
        )
    model.load_state_dict(ckpt["state_dict"])
    optimizer.load_state_dict(ckpt["optimizer"])
    if main:
        log.info("resumed %s at epoch %d step %d", last_path, ckpt["epoch"], ckpt["step"])
    return Progress(
        ckpt["epoch"], ckpt["step"], ckpt["batch_in_epoch"], ckpt["elapsed_s"], ckpt.get("best_val", math.inf)
    )


def _tsnet_teacher(kind: str, cfg: TrainConfig, device: torch.device) -> nn.Module | None:
    """The TPNet whose proposals TSNet learns on (train.tsnet_tpnet), or None."""
    if kind == "tsnet" and cfg.tsnet_targets == "geodesic" and not cfg.tsnet_tpnet:
        raise UserError("train.tsnet_targets='geodesic' plans paths in TPNet's proposals: set train.tsnet_tpnet")
    if kind != "tsnet" or not cfg.tsnet_tpnet:
        return None
    teacher, _ = checkpoints.load_model(cfg.tsnet_tpnet, "tpnet")
    return teacher.to(device)


def _widen_targets(kind: str, cfg: TrainConfig, train_set: Split) -> tuple[Split, int]:
    """TPNet's path masks widened once, not every step (max-pooling is slow on CPU); returns the radius left."""
    radius = cfg.path_radius_cells
    if kind != "tpnet" or radius <= 0:
        return train_set, radius
    widened = torch.cat(
        [dilate_paths(train_set.path_masks[i : i + 256], radius).to(torch.uint8) for i in range(0, len(train_set), 256)]
    )
    return dataclasses.replace(train_set, path_masks=widened), 0


def _start_run(
    kind: str, cfg: TrainConfig, train_set: Split, val_set: Split, grid: dict[str, Any], resume: bool
) -> Run:
    """Device, process group, model (initialised, restored or widened), optimizer, teacher and schedule."""
    device = resolve_device(cfg.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    d = setup_distributed(device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    out_dir = Path(cfg.out)
    model_config = model_config_for(kind, cfg, grid, int(train_set.waypoints.shape[2]))
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    model = checkpoints.build_model(kind, model_config)
    if cfg.freeze_trunk:
        _freeze_trunk(kind, cfg, model)
    optimizer = make_optimizer(cfg, model)
    progress = _restore(kind, cfg, model, optimizer, model_config, out_dir / "last.pt", resume, d.main)
    model.to(device)  # in place: the optimizer keeps the same parameters
    teacher = _tsnet_teacher(kind, cfg, device)
    train_set, radius = _widen_targets(kind, cfg, train_set)
    net: nn.Module = model
    if d.world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    _train_mode(model, cfg)
    steps_per_epoch = len(train_set) // d.world // cfg.batch_size
    if steps_per_epoch == 0:
        raise UserError(f"{len(train_set)} training samples are fewer than one batch of {cfg.batch_size} per process")
    total_steps = steps_per_epoch * cfg.epochs
    if cfg.max_steps > 0:
        total_steps = min(total_steps, cfg.max_steps)
    if d.main:
        out_dir.mkdir(parents=True, exist_ok=True)
    return Run(
        kind,
        cfg,
        train_set,
        val_set,
        grid,
        device,
        d,
        model,
        net,
        optimizer,
        model_config,
        progress,
        teacher,
        radius,
        steps_per_epoch,
        total_steps,
        time.monotonic() - progress.elapsed_before_s,
        out_dir,
        _loss_weights(cfg),
        last_save=time.monotonic(),
    )


def _step_loss(
    r: Run, batch: dict[str, torch.Tensor], p: float, aug: torch.Generator, wins: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float]]:
    """One batch's loss (and its parts, for the log); TPNet's head wins are added to `wins`."""
    cfg = r.cfg
    if r.kind == "tpnet":
        eps = wta_epsilon(p, cfg.wta_eps_start, cfg.wta_eps_end)
        out = r.net(batch["grids"].float())
        targets = dilate_paths(batch["path_masks"], r.radius_cells)
        loss, parts = tpnet_loss(
            out,
            batch["grids"][:, GridChannel.OCCUPIED],
            targets,
            batch["n_goals"],
            eps,
            r.loss_weights,
            aug,
            cfg.mcl,
            batch["waypoints"][:, :, -1],
        )
        wins += head_win_counts(parts["winners"], cfg.k).cpu()
        return loss, {k: float(v) for k, v in parts.items() if k != "winners"}
    x, target = tsnet_inputs(
        batch, aug, True, r.teacher, cfg.tsnet_tpnet_share, cfg.path_radius_cells, cfg.tsnet_targets
    )
    return waypoint_loss(r.net(x), target, r.grid["rows"], r.grid["cols"]), {}


def _train_epoch(
    r: Run, show_progress: bool, on_step: Callable[[int, float], None] | None
) -> tuple[dict[str, float], int, torch.Tensor, bool]:
    """The rest of the current epoch (from batch_in_epoch); returns loss sums, batches done, head wins and
    whether the run is over (steps or time budget)."""
    cfg, d, pr = r.cfg, r.d, r.progress
    gen = torch.Generator().manual_seed(cfg.seed * 100_003 + pr.epoch)  # same order on every rank
    order = torch.randperm(len(r.train_set), generator=gen)[: r.steps_per_epoch * d.world * cfg.batch_size]
    local = order[d.rank :: d.world]
    aug = torch.Generator().manual_seed(cfg.seed * 7919 + pr.epoch * 31 + d.rank)
    sums: dict[str, float] = {}
    n_done = 0
    wins = torch.zeros(cfg.k, dtype=torch.long)
    bar = tqdm(
        range(pr.batch_in_epoch, r.steps_per_epoch),
        desc=f"{r.kind} epoch {pr.epoch}",
        disable=not (show_progress and d.main),
        mininterval=5.0,
        leave=False,
    )
    over = False
    for b_i in bar:
        batch = _batch(r.train_set, local[b_i * cfg.batch_size : (b_i + 1) * cfg.batch_size], r.device)
        if cfg.flip:
            batch = _flip(batch, r.grid["cols"], aug)
        p = r.progress_of(pr.step)
        for group in r.optimizer.param_groups:
            group["lr"] = cfg.lr * lr_factor(cfg, pr.step, p)
        loss, part_values = _step_loss(r, batch, p, aug, wins)
        if not torch.isfinite(loss):
            raise RuntimeError(f"{r.kind}: loss is {float(loss)} at step {pr.step}; lower train.lr")
        r.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        with signals_deferred():  # the weights, the optimizer's state and the step count change together
            r.optimizer.step()
            pr.step += 1
            pr.batch_in_epoch = b_i + 1
        n_done += 1
        for k_, v in {"loss": loss.item(), **part_values}.items():
            sums[k_] = sums.get(k_, 0.0) + v
        bar.set_postfix(loss=f"{sums['loss'] / n_done:.4f}", refresh=False)
        if on_step is not None:
            on_step(pr.step, loss.item())
        over_time = (
            cfg.time_budget_s > 0 and time.monotonic() - r.t_start >= cfg.time_budget_s
        ) or pr.step >= r.total_steps
        if _any_rank(over_time, d):
            over = True
            break
        if d.main and time.monotonic() - r.last_save >= cfg.checkpoint_every_s:
            r.save_last()
    bar.close()
    return sums, n_done, wins, over


def _end_epoch(r: Run, sums: dict[str, float], n_done: int, wins: torch.Tensor) -> None:
    """Validate, log one metrics line, keep best.pt (rank 0); move to the next epoch when this one is done;
    save last.pt."""
    cfg, d, pr = r.cfg, r.d, r.progress
    epoch_complete = pr.batch_in_epoch >= r.steps_per_epoch
    if d.main:
        if r.kind == "tpnet":
            val = validate_tpnet(r.model, r.val_set, cfg)
        else:
            val = validate_tsnet(r.model, r.val_set, cfg, r.grid, r.teacher)
        _train_mode(r.model, cfg)
        r.metrics = {
            "epoch": pr.epoch,
            "step": pr.step,
            "elapsed_s": round(time.monotonic() - r.t_start, 1),
            "lr": r.optimizer.param_groups[0]["lr"],
            **{f"train_{k_}": v / max(1, n_done) for k_, v in sums.items()},
            **val,
        }
        if r.kind == "tpnet":
            r.metrics["train_head_wins"] = wins.tolist()
            r.metrics["wta_epsilon"] = wta_epsilon(r.progress_of(pr.step), cfg.wta_eps_start, cfg.wta_eps_end)
        with (r.out_dir / "metrics.jsonl").open("a") as fh:
            fh.write(json.dumps(r.metrics) + "\n")
        log.info("%s", json.dumps(r.metrics))
        if val["val_loss"] < pr.best_val:
            pr.best_val = val["val_loss"]
            checkpoints.save(r.out_dir / "best.pt", r.checkpoint(False))
    if epoch_complete:
        pr.epoch, pr.batch_in_epoch = pr.epoch + 1, 0
    if d.main:
        r.save_last()
    if d.world > 1:
        dist.barrier()


def train(
    kind: str,
    cfg: TrainConfig,
    train_set: Split,
    val_set: Split,
    grid: dict[str, Any],
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Train `kind` ('tpnet' | 'tsnet') into cfg.out; returns the last validation metrics."""
    r = _start_run(kind, cfg, train_set, val_set, grid, resume)
    over = False
    try:
        while r.progress.epoch < cfg.epochs and not over:
            sums, n_done, wins, over = _train_epoch(r, progress, on_step)
            _end_epoch(r, sums, n_done, wins)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: keep every step done so far; --resume goes on from it
        if r.d.main:
            with signals_deferred():
                r.save_last()
            log.warning("interrupted at step %d: %s holds it (--resume continues)", r.progress.step, r.last_path)
        raise
    return r.metrics


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", choices=["tpnet", "tsnet"], help="which network to train")
    parser.add_argument(
        "--data", nargs="+", metavar="DIR", help="dataset root(s); several are concatenated (default: train.data)"
    )
    parser.add_argument("--out", help="run directory (default: train.out)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--device", choices=TRAIN_DEVICES, help="train on this device (default: train.device)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    cfg = config.train
    if args.data:
        cfg.data = ",".join(args.data)
    if args.out:
        cfg.out = args.out
    if args.device:
        cfg.device = args.device
    if cfg.k < 1:
        raise UserError("train.k must be >= 1")
    train_set, grid = load_split(cfg.data, "train", cfg.max_train_samples)
    val_set, _ = load_split(cfg.data, "val", cfg.max_val_samples)
    metrics = train(args.model, cfg, train_set, val_set, grid, resume=args.resume, progress=not args.no_progress)
    if dist.is_initialized():
        dist.destroy_process_group()
    print(json.dumps(metrics))
    return 0
