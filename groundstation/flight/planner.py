"""The planner the ground station runs: TPNet for k proposals, then waypoints for each.

Waypoints (`planner.waypoints`): 'tsnet' by default (the paper's TSNet on all k in one batch),
'geodesic' (groundstation.flight.waypoints: a shortest path to where each proposal leaves the map; TSNet only
for proposals with no such path) or 'checked' (TSNet, colliding ones repaired geodesically).

`Planner(weights=None)` loads the shipped checkpoints in groundstation/weights/ (tpnet.pt and
tsnet.pt). `weights` may name another directory holding both files, or one combined file written
by `save_combined`. A missing file, a file of the wrong kind, or a TPNet and TSNet trained for
different grids is a `CheckpointError` naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn.utils.fusion import fuse_conv_bn_eval

from common.config import WAYPOINT_MODES
from groundstation.models import checkpoints
from groundstation.models.checkpoints import CheckpointError
from groundstation.models.tpnet import TPNet, end_probability, traversable_probability

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"


class PlannerInputError(ValueError):
    """Grids of the wrong shape, dtype or values for the loaded model."""


def _resolve(weights: str | Path | None) -> tuple[dict[str, Any], dict[str, Any], str]:
    path = Path(weights) if weights else WEIGHTS_DIR
    if path.is_dir():
        tp, ts = path / "tpnet.pt", path / "tsnet.pt"
        for p in (tp, ts):
            if not p.is_file():
                hint = (
                    " (the shipped weights are missing: reinstall, or train with `forkpath train`)"
                    if not weights
                    else ""
                )
                raise CheckpointError(f"weights file not found: {p}{hint}")
        return checkpoints.load(tp, "tpnet"), checkpoints.load(ts, "tsnet"), str(path)
    if not path.is_file():
        raise CheckpointError(f"weights not found: {path}")
    try:
        combined = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"weights file {path} is not readable: {exc}") from exc
    if not isinstance(combined, dict) or combined.get("kind") != "planner":
        raise CheckpointError(f"{path} is not a combined planner file (expected kind 'planner'; or pass a directory)")
    return combined["tpnet"], combined["tsnet"], str(path)


def save_combined(tpnet_path: str | Path, tsnet_path: str | Path, out: str | Path) -> None:
    """One file holding both checkpoints (what `planner.weights` may point at)."""
    checkpoints.save(
        out,
        {
            "format": checkpoints.FORMAT,
            "kind": "planner",
            "tpnet": checkpoints.load(tpnet_path, "tpnet"),
            "tsnet": checkpoints.load(tsnet_path, "tsnet"),
        },
    )


def tsnet_input(prob: torch.Tensor, occupied: torch.Tensor) -> torch.Tensor:
    """TSNet input from proposals: (B, H, W) traversable probability and (B, H, W) occupied -> (B, 2, H, W).

    Each proposal is scaled to a peak of 1, so TSNet sees the shape of a proposal, not how sure
    TPNet was (training inputs from ground-truth masks and from TPNet get the same treatment)."""
    peak = prob.flatten(1).amax(dim=1).clamp_min(1e-3).view(-1, 1, 1)
    return torch.stack([prob / peak, occupied.float()], dim=1)


def fuse_batchnorm(module: torch.nn.Module) -> torch.nn.Module:
    """Fold every eval-mode BatchNorm that follows a conv into that conv (same output, fewer passes)."""
    for child in module.children():
        fuse_batchnorm(child)
    if isinstance(module, torch.nn.Sequential):
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if isinstance(conv, torch.nn.Conv2d) and isinstance(bn, torch.nn.BatchNorm2d):
                module[i] = fuse_conv_bn_eval(conv, bn)
                module[i + 1] = torch.nn.Identity()
    return module


def _model(ckpt: dict[str, Any], kind: str, source: str) -> torch.nn.Module:
    if ckpt.get("kind") != kind:
        raise CheckpointError(f"{source}: expected a {kind} checkpoint, got {ckpt.get('kind')!r}")
    model = checkpoints.build_model(kind, ckpt["model_config"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{source}: {kind} weights do not match the model config they carry: {exc}") from exc
    return fuse_batchnorm(model.eval())


class Planner:
    """k trajectory proposals per grid: propose(grids) -> (waypoints, scores, proposals)."""

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "cpu",
        tpnet: str | Path | None = None,
        waypoints: str = "tsnet",
        radius_m: float = 0.2,
    ) -> None:
        """weights: directory with tpnet.pt + tsnet.pt, or a combined file (None: the shipped weights).
        tpnet: a TPNet checkpoint to use instead of the one in `weights` (ablations).
        waypoints: 'tsnet' (the default: the paper's network for every proposal), 'geodesic' (a
        shortest path to where each proposal leaves the map, groundstation.flight.waypoints; TSNet's waypoints
        where no such path exists) or 'checked' (TSNet's, those that come within `radius_m` of an
        obstacle replaced by the geodesic path in the same proposal)."""
        if waypoints not in WAYPOINT_MODES:
            raise ValueError(f"waypoints: expected one of {', '.join(WAYPOINT_MODES)}, got {waypoints!r}")
        self.waypoints = waypoints
        self.radius_m = radius_m
        tp_ckpt, ts_ckpt, self.source = _resolve(weights)
        if tpnet is not None:
            tp_ckpt = checkpoints.load(tpnet, "tpnet")
            self.source = f"{tpnet} + {self.source}"
        self.device = torch.device(device)
        self.tpnet = cast(TPNet, _model(tp_ckpt, "tpnet", self.source).to(self.device))
        self.tsnet = _model(ts_ckpt, "tsnet", self.source).to(self.device)
        g_tp, g_ts = tp_ckpt["grid"], ts_ckpt["grid"]
        if (g_tp["rows"], g_tp["cols"]) != (g_ts["rows"], g_ts["cols"]) or abs(
            g_tp["resolution_m"] - g_ts["resolution_m"]
        ) > 1e-9:
            raise CheckpointError(f"{self.source}: TPNet grid {g_tp} and TSNet grid {g_ts} differ")
        self.rows, self.cols = int(g_tp["rows"]), int(g_tp["cols"])
        self.resolution_m = float(g_tp["resolution_m"])
        self.k = int(tp_ckpt["model_config"]["k"])
        self.n_waypoints = int(ts_ckpt["model_config"]["n_waypoints"])

    def describe(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "cols": self.cols,
            "resolution_m": self.resolution_m,
            "k": self.k,
            "T": self.n_waypoints,
            "channels": ["occupied", "free", "unknown", "track"],
            "weights": self.source,
        }

    def check_grids(self, grids: Any) -> NDArray[np.uint8]:
        """Raise PlannerInputError unless grids is (N, 4, rows, cols) uint8 of 0/1, channels 0-2 one-hot."""
        if not isinstance(grids, np.ndarray):
            raise PlannerInputError(f"grids: expected a numpy array, got {type(grids).__name__}")
        if grids.dtype != np.uint8:
            raise PlannerInputError(f"grids: expected dtype uint8, got {grids.dtype}")
        want = (4, self.rows, self.cols)
        if grids.ndim != 4 or grids.shape[1:] != want:
            raise PlannerInputError(f"grids: expected shape (N, {', '.join(map(str, want))}), got {grids.shape}")
        if grids.size and int(grids.max()) > 1:
            raise PlannerInputError(f"grids: values must be 0 or 1, found {int(grids.max())}")
        if grids.size and not np.all(grids[:, :3].sum(axis=1) == 1):
            raise PlannerInputError("grids: channels occupied/free/unknown must be one-hot (exactly one set per cell)")
        return grids

    def _tsnet(self, prob: torch.Tensor, occupied: torch.Tensor) -> NDArray[np.float32]:
        """(M, H, W) proposals and occupied cells -> (M, T, 2) TSNet waypoints inside the grid."""
        wps = self.tsnet(tsnet_input(prob, occupied))
        wps[..., 0].clamp_(0.0, float(self.rows))
        wps[..., 1].clamp_(0.0, float(self.cols))
        return wps.cpu().numpy().astype(np.float32)

    @torch.inference_mode()
    def propose(self, grids: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float16]]:
        """grids (N, 4, H, W) uint8 -> waypoints (N, k, T, 2) float32 grid (row, col) from the top-left
        corner, scores (N, k) float32 in [0, 1], proposals (N, k, H, W) float16 traversable probability."""
        g = self.check_grids(grids)
        n, k, t = g.shape[0], self.k, self.n_waypoints
        if n == 0:
            return (
                np.zeros((0, k, t, 2), np.float32),
                np.zeros((0, k), np.float32),
                np.zeros((0, k, self.rows, self.cols), np.float16),
            )
        x = torch.from_numpy(g).to(self.device).float()
        # end maps: geodesic waypoints read them for every proposal, checked ones only where TSNet's collide
        out = self.tpnet(x, ends=self.waypoints == "geodesic", features=self.waypoints == "checked")
        prob = traversable_probability(out["logits"])  # (N, k, H, W)
        scores = torch.sigmoid(out["conf_logits"])
        prob_np = prob.cpu().numpy()
        ends = end_probability(out["end_logits"]).cpu().numpy() if "end_logits" in out else None
        if self.waypoints == "geodesic":  # TSNet only for the proposals the geodesic rule cannot serve
            from groundstation.flight.waypoints import geodesic_waypoints

            wps_np = np.stack(
                [
                    geodesic_waypoints(
                        g[i],
                        prob_np[i],
                        np.full((k, t, 2), np.nan, np.float32),
                        end_prob=None if ends is None else ends[i],
                    )
                    for i in range(n)
                ]
            )
            missing = np.isnan(wps_np).any(axis=(2, 3))
            if missing.any():
                sel = torch.from_numpy(missing).to(self.device)
                wps_np[missing] = self._tsnet(prob[sel], x[:, 0:1].expand(n, k, self.rows, self.cols)[sel])
        else:
            occupied = x[:, 0:1].expand(n, k, self.rows, self.cols).reshape(n * k, self.rows, self.cols)
            wps_np = self._tsnet(prob.reshape(n * k, self.rows, self.cols), occupied).reshape(n, k, t, 2)
        if self.waypoints == "checked":
            from groundstation.flight.waypoints import colliding, repair_colliding

            radius_cells = self.radius_m / self.resolution_m
            bad = np.stack([colliding(g[i], wps_np[i], radius_cells) for i in range(n)])  # (N, k)
            ends_of: dict[int, NDArray[np.float32]] = {}
            need = np.flatnonzero(bad.any(axis=1))
            if self.tpnet.end_head is not None and len(need):  # only the scenes that need a repair
                idx = torch.from_numpy(need).to(self.device)
                maps = end_probability(self.tpnet.end_logits(out["decoder"][idx], out["main_half"][idx])).cpu().numpy()
                ends_of = {int(i): m for i, m in zip(need, maps, strict=True)}
            wps_np = np.stack(
                [
                    repair_colliding(g[i], prob_np[i], wps_np[i], radius_cells, ends_of.get(i), bad=bad[i])[0]
                    for i in range(n)
                ]
            )
        return wps_np, scores.cpu().numpy().astype(np.float32), prob_np.astype(np.float16)
