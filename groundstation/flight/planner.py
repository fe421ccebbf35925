"""The planner the ground station runs: TPNet for k proposals, then waypoints for each.

Waypoints (`planner.waypoints`): 'geodesic' by default (groundstation.flight.waypoints: a shortest path to
where each proposal leaves the map, collision-free by construction; TSNet only for proposals with no such
path), 'checked' (TSNet on all k in one batch, those that come within the drone radius of an obstacle
repaired geodesically) or 'tsnet' (the paper's TSNet alone).

The networks run in a backend (`planner.backend`, groundstation.models.runtime): OpenVINO on the CPU (the
default; exports cached beside the weights, made on first use or by `forkpath export`), torch for CUDA and
as the reference. Geodesic waypoints read every end map, so that mode runs TPNet, its end head and both
softmaxes as one call (`tpnet_ends`), in OpenVINO in int8 by default (`planner.precision`). Everything after
the networks is numpy (and the compiled grid kernels of groundstation.flight.kernels) and the same for both.

`Planner(weights=None)` loads the shipped checkpoints in groundstation/weights/ (tpnet.pt and
tsnet.pt). `weights` may name another directory holding both files, or one combined file written
by `save_combined`. A missing file, a file of the wrong kind, or a TPNet and TSNet trained for
different grids is a `CheckpointError` naming the file.
"""

from __future__ import annotations

import concurrent.futures
import copy
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.special import expit
from torch.nn.utils.fusion import fuse_conv_bn_eval

from common.config import SMOOTHING_MODES, WAYPOINT_MODES, Config
from groundstation.models import checkpoints, runtime
from groundstation.models.checkpoints import CheckpointError
from groundstation.models.tpnet import TPNet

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


def _traversable_np(logits: NDArray[np.float32]) -> NDArray[np.float32]:
    """(N, k, 2, H, W) logits -> (N, k, H, W) softmax probability of channel 1 (`traversable_probability`)."""
    return expit(logits[:, :, 1] - logits[:, :, 0]).astype(np.float32)


def _end_probability_np(end_logits: NDArray[np.float32]) -> NDArray[np.float32]:
    """(N, k, H, W) end logits -> softmax over each map's cells (`end_probability`)."""
    n, k, h, w = end_logits.shape
    flat = end_logits.reshape(n, k, h * w)
    e = np.exp(flat - flat.max(axis=2, keepdims=True))
    return (e / e.sum(axis=2, keepdims=True)).reshape(n, k, h, w).astype(np.float32)


def _tsnet_input_np(prob: NDArray[np.float32], occupied: NDArray[np.float32]) -> NDArray[np.float32]:
    """`tsnet_input` in numpy: (M, H, W) proposals and occupied cells -> (M, 2, H, W)."""
    peak = np.maximum(prob.reshape(len(prob), -1).max(axis=1), 1e-3)[:, None, None]
    return np.stack([prob / peak, occupied], axis=1).astype(np.float32)


FLOAT16_TINY = float(np.finfo(np.float16).tiny)


def _to_float16(prob: NDArray[np.float32]) -> NDArray[np.float16]:
    """Probabilities as float16 with values below its smallest normal number as 0: numpy converts
    subnormals ~20x slower (4 ms for k = 4 proposals), and a probability under 6e-5 is 0 to every reader.
    The cast itself is compiled (`kernels.half_bits`: numpy's rounding, bit for bit; numpy's own cast is a
    scalar loop here, ~5 ns a value); values it does not take (not finite, beyond float16) go to numpy."""
    from groundstation.flight import kernels

    p = np.ascontiguousarray(prob, dtype=np.float32)
    bits, rest = kernels.half_bits(p, FLOAT16_TINY)
    out = bits.view(np.float16).reshape(p.shape)
    if rest.any():
        out.reshape(-1)[rest] = p.reshape(-1)[rest].astype(np.float16)
    return out


def _to_float16_reference(prob: NDArray[np.float32]) -> NDArray[np.float16]:
    """`_to_float16` in numpy (the tests hold the kernel to it)."""
    return np.where(prob < FLOAT16_TINY, np.float32(0.0), prob).astype(np.float16)


def resolve_backend(backend: str, device: str) -> str:
    """'auto' -> 'openvino' on the CPU, 'torch' elsewhere; 'openvino' on another device is an error."""
    if backend not in runtime.BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(runtime.BACKENDS)}, got {backend!r}")
    on_cpu = torch.device(device).type == "cpu"
    if backend == "auto":
        return "openvino" if on_cpu else "torch"
    if backend == "openvino" and not on_cpu:
        raise ValueError(f"backend 'openvino' runs on the CPU; use backend 'torch' for device {device!r}")
    return backend


class Planner:
    """k trajectory proposals per grid: propose(grids) -> (waypoints, scores, proposals)."""

    @classmethod
    def from_config(cls, cfg: Config, **overrides: Any) -> Planner:
        """The planner a configuration flies with (planner.*, the pilot's drone radius); keyword arguments of
        `Planner` override single settings (a command line's --weights, a harness's one thread)."""
        settings: dict[str, Any] = {
            "weights": cfg.planner.weights or None,
            "device": cfg.planner.device,
            "waypoints": cfg.planner.waypoints,
            "radius_m": cfg.pilot.drone_radius_m,
            "backend": cfg.planner.backend,
            "threads": cfg.planner.threads,
            "precision": cfg.planner.precision,
            "smoothing": cfg.planner.smoothing,
        }
        return cls(**{**settings, **overrides})

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "cpu",
        tpnet: str | Path | None = None,
        waypoints: str = "geodesic",
        radius_m: float = 0.2,
        backend: str = "auto",
        threads: int = 1,
        precision: str = "int8",
        smoothing: str = "spline",
    ) -> None:
        """weights: directory with tpnet.pt + tsnet.pt, or a combined file (None: the shipped weights).
        tpnet: a TPNet checkpoint to use instead of the one in `weights` (ablations).
        waypoints: 'geodesic' (the default: a shortest path to where each proposal leaves the map,
        groundstation.flight.waypoints; TSNet's waypoints where no such path exists), 'checked' (TSNet's,
        those that come within `radius_m` of an obstacle replaced by the geodesic path in the same
        proposal) or 'tsnet' (the paper's network for every proposal).
        backend: 'auto' (OpenVINO on the CPU, torch on CUDA), 'openvino' or 'torch'; threads: the OpenVINO
        backend's intra-op threads, 0 = every core while the cores are idle, else one
        (groundstation.models.runtime; torch's threads are the process's: `torch.set_num_threads`); where
        that allows a second core, geodesic waypoints' goal-independent grid work runs beside the networks.
        precision: 'int8' (the default) or 'fp32', TPNet's in the OpenVINO backend with geodesic waypoints (the
        only mode that runs the fused network; the others and backend torch run fp32).
        smoothing: the geodesic paths' ('spline' per path, or 'batched': `waypoints.geodesic_waypoints`)."""
        if waypoints not in WAYPOINT_MODES:
            raise ValueError(f"waypoints: expected one of {', '.join(WAYPOINT_MODES)}, got {waypoints!r}")
        if smoothing not in SMOOTHING_MODES:
            raise ValueError(f"smoothing: expected one of {', '.join(SMOOTHING_MODES)}, got {smoothing!r}")
        if threads < 0:
            raise ValueError(f"threads: expected >= 0 (0 = auto), got {threads}")
        if precision not in runtime.PRECISIONS:
            raise ValueError(f"precision: expected one of {', '.join(runtime.PRECISIONS)}, got {precision!r}")
        self.waypoints = waypoints
        self.radius_m = radius_m
        self.backend_name = resolve_backend(backend, device)
        self.threads = int(threads)
        self.precision = precision
        self.smoothing = smoothing
        tp_ckpt, ts_ckpt, self.source = _resolve(weights)
        source_path = Path(weights) if weights else WEIGHTS_DIR
        home = source_path if source_path.is_dir() else source_path.parent
        self.weights_dirs: dict[str, Path | None] = {"tpnet": home, "tsnet": home}  # where exports are cached
        if tpnet is not None:
            self.weights_dirs["tpnet"] = Path(tpnet).parent
            tp_ckpt = checkpoints.load(tpnet, "tpnet")
            self.source = f"{tpnet} + {self.source}"
        self.device = torch.device(device)
        self.tpnet = cast(TPNet, _model(tp_ckpt, "tpnet", self.source).to(self.device))
        self.tsnet = _model(ts_ckpt, "tsnet", self.source).to(self.device)
        self.tp_config, self.ts_config = dict(tp_ckpt["model_config"]), dict(ts_ckpt["model_config"])
        g_tp, g_ts = tp_ckpt["grid"], ts_ckpt["grid"]
        if (g_tp["rows"], g_tp["cols"]) != (g_ts["rows"], g_ts["cols"]) or abs(
            g_tp["resolution_m"] - g_ts["resolution_m"]
        ) > 1e-9:
            raise CheckpointError(f"{self.source}: TPNet grid {g_tp} and TSNet grid {g_ts} differ")
        self.rows, self.cols = int(g_tp["rows"]), int(g_tp["cols"])
        self.resolution_m = float(g_tp["resolution_m"])
        self.k = int(tp_ckpt["model_config"]["k"])
        self.n_waypoints = int(ts_ckpt["model_config"]["n_waypoints"])
        self.backend = self._make_backend()
        self._more_cores = runtime.more_cores(self.threads)
        self._setup_pool: concurrent.futures.ThreadPoolExecutor | None = None  # made on first use
        from groundstation.flight import kernels

        kernels.warm_up()  # compiled now, not in the middle of a flight's first plans

    def _make_backend(self) -> runtime.Backend:
        if self.backend_name == "torch":
            return runtime.TorchBackend(self.tpnet, self.tsnet, self.device)
        keys = {
            "tpnet": runtime.digest(self.tpnet, self.tp_config),
            "tsnet": runtime.digest(self.tsnet, self.ts_config),
        }
        try:
            return runtime.OpenVinoBackend(
                self.tpnet,
                self.tsnet,
                keys,
                self.weights_dirs,
                (self.rows, self.cols),
                self.threads,
                fused_ends=self.waypoints == "geodesic",
                precision=self.precision,
            )
        except OSError as exc:
            raise CheckpointError(f"{self.source}: cannot export the networks for OpenVINO: {exc}") from exc

    def with_tpnet(self, model: TPNet, weights_dir: Path | None = None) -> Planner:
        """A copy of this planner with another (prepared, eval-mode) TPNet, e.g. one with other k; its
        exports go to `weights_dir` (None: the user's cache directory)."""
        other = copy.copy(self)
        other.tpnet = cast(TPNet, model.to(self.device))
        other.k = int(model.cfg.k)
        other.tp_config = dict(self.tp_config, k=other.k)
        other.weights_dirs = dict(self.weights_dirs, tpnet=weights_dir)
        other.backend = other._make_backend()
        return other

    def describe(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "cols": self.cols,
            "resolution_m": self.resolution_m,
            "k": self.k,
            "T": self.n_waypoints,
            "channels": ["occupied", "free", "unknown", "track"],
            "weights": self.source,
            "backend": self.backend_name,
            "precision": self.effective_precision(),
            "waypoints": self.waypoints,
        }

    def effective_precision(self) -> str:
        """What TPNet runs in: `precision` where it applies (OpenVINO, geodesic waypoints, an end head), else fp32."""
        fused = self.backend_name == "openvino" and self.waypoints == "geodesic" and self.tpnet.end_head is not None
        return self.precision if fused else "fp32"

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
        # the three uint8 channels added as uint8 (each 0 or 1, checked above): a sum over the axis widens every
        # cell to uint64 first, ~6x the time
        if grids.size and not np.all(grids[:, 0] + grids[:, 1] + grids[:, 2] == 1):
            raise PlannerInputError("grids: channels occupied/free/unknown must be one-hot (exactly one set per cell)")
        return grids

    def _tsnet(self, prob: NDArray[np.float32], occupied: NDArray[np.float32]) -> NDArray[np.float32]:
        """(M, H, W) proposals and occupied cells -> (M, T, 2) TSNet waypoints inside the grid."""
        wps = self.backend.tsnet(_tsnet_input_np(prob, occupied))
        wps[..., 0] = np.clip(wps[..., 0], 0.0, float(self.rows))
        wps[..., 1] = np.clip(wps[..., 1], 0.0, float(self.cols))
        return wps.astype(np.float32)

    def _end_maps(self, out: dict[str, NDArray[np.float32]], idx: NDArray[np.intp]) -> NDArray[np.float32] | None:
        """End maps (len(idx), k, H, W) of the scenes `idx`, or None without an end head."""
        if self.tpnet.end_head is None:
            return None
        return _end_probability_np(self.backend.end_logits(out["decoder"][idx], out["main_half"][idx]))

    def _setups_ahead(self, g: NDArray[np.uint8]) -> list[concurrent.futures.Future[Any]] | None:
        """The geodesic waypoints' goal-independent grid work (`waypoints.scene_setup`) of each grid, started on
        a second thread, where this planner may use a second core now (`runtime.more_cores`): the network
        and the grid kernels release the GIL, so the two run side by side. The same numbers either way."""
        if self.waypoints != "geodesic" or not self._more_cores():
            return None
        from groundstation.flight import waypoints as wp

        if self._setup_pool is None:
            self._setup_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="forkpath-scene-setup")
        return [self._setup_pool.submit(wp.scene_setup, g[i]) for i in range(len(g))]

    def propose(self, grids: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float16]]:
        """grids (N, 4, H, W) uint8 -> waypoints (N, k, T, 2) float32 grid (row, col) from the top-left
        corner, scores (N, k) float32 in [0, 1], proposals (N, k, H, W) float16 traversable probability."""
        from groundstation.flight import waypoints as wp

        g = self.check_grids(grids)
        n, k, t = g.shape[0], self.k, self.n_waypoints
        if n == 0:
            return (
                np.zeros((0, k, t, 2), np.float32),
                np.zeros((0, k), np.float32),
                np.zeros((0, k, self.rows, self.cols), np.float16),
            )
        ahead = self._setups_ahead(g)  # before the network, which it runs beside
        x = g.astype(np.float32)
        fused = self.waypoints == "geodesic" and self.tpnet.end_head is not None
        ends: NDArray[np.float32] | None = None
        if fused:  # every end map is read: the whole network and its softmaxes in one runtime call
            out = self.backend.tpnet_ends(x)
            prob, ends = out["prob"], out["end_prob"]
        else:
            out = self.backend.tpnet(x)
            prob = _traversable_np(out["logits"])  # (N, k, H, W)
        scores = expit(out["conf_logits"]).astype(np.float32)
        occupied = np.broadcast_to(x[:, None, 0], (n, k, self.rows, self.cols))
        if self.waypoints == "geodesic":  # TSNet only for the proposals the geodesic rule cannot serve
            wps = np.stack(
                [
                    wp.geodesic_waypoints(
                        g[i],
                        prob[i],
                        np.full((k, t, 2), np.nan, np.float32),
                        end_prob=None if ends is None else ends[i],
                        batched=self.smoothing == "batched",
                        setup=None if ahead is None else ahead[i].result(),
                    )
                    for i in range(n)
                ]
            )
            missing = np.isnan(wps).any(axis=(2, 3))
            if missing.any():
                wps[missing] = self._tsnet(prob[missing], occupied[missing])
        else:
            wps = self._tsnet(prob.reshape(n * k, self.rows, self.cols), occupied.reshape(n * k, self.rows, self.cols))
            wps = wps.reshape(n, k, t, 2)
        if self.waypoints == "checked":
            radius_cells = self.radius_m / self.resolution_m
            bad = np.stack([wp.colliding(g[i], wps[i], radius_cells) for i in range(n)])  # (N, k)
            need = np.flatnonzero(bad.any(axis=1))
            maps = self._end_maps(out, need) if len(need) else None  # only the scenes that need a repair
            ends_of = {} if maps is None else {int(i): m for i, m in zip(need, maps, strict=True)}
            wps = np.stack(
                [
                    wp.repair_colliding(g[i], prob[i], wps[i], radius_cells, ends_of.get(i), bad=bad[i])[0]
                    for i in range(n)
                ]
            )
        return wps.astype(np.float32), scores, _to_float16(prob)
