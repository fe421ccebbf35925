"""Inference backends for TPNet and TSNet: the same three calls in torch (the reference) or in OpenVINO.

A backend takes and returns float32 numpy arrays with exactly the shapes and names the torch modules use:
- `tpnet(x)`: x (N, 4, H, W) -> logits (N, k, 2, H, W), conf_logits (N, k), decoder (N, w1, H/2, W/2),
  main_half (N, 2k, H/2, W/2) (`TPNet.forward(x, ends=False, features=True)`);
- `end_logits(decoder, main_half)` -> (N, k, H, W) (`TPNet.end_logits`; only for a TPNet with an end head);
- `tsnet(x)`: x (N, 2, H, W) -> waypoints (N, T, 2) (`TSNet.forward`);
- `tpnet_ends(x)`: x (N, 4, H, W) -> prob (N, k, H, W) (`traversable_probability`), conf_logits (N, k) and
  end_prob (N, k, H, W) (`end_probability`): the whole network and both softmaxes in one call, for a caller
  that reads every end map (the geodesic waypoints; only for a TPNet with an end head). OpenVINO compiles the
  exported graph up to its two last resizes (`ENDS_CUTS`) and `postprocess` upsamples and takes both softmaxes.

'openvino' runs exported copies of the loaded (batch-norm folded) modules: ONNX files and OpenVINO IR
written once per checkpoint and kept in a cache keyed by `digest` (a hash of the model config, every
weight, and the export's own version), so a changed checkpoint never meets a stale export. The cache lives
next to the checkpoint (`CACHE_DIRNAME` in the weights directory), or under the user's cache directory
(`user_cache_dir`) where that cannot be written (an installed, read-only package). A missing export is
made on first use (about a second per network) or ahead of time by `forkpath export`.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional as F

from common.config import PLANNER_BACKENDS, PLANNER_PRECISIONS
from groundstation.models import postprocess
from groundstation.models.tpnet import TPNet, end_probability

BACKENDS = PLANNER_BACKENDS  # planner.backend; auto = openvino on the CPU, torch on CUDA
PRECISIONS = PLANNER_PRECISIONS  # planner.precision: the fused TPNet's in OpenVINO (torch is always fp32)
EXPORT_VERSION = 3  # bump when what is exported changes (graph wrappers, opset, names)
INT8_RECIPE = 1  # bump when the int8 recipe changes (calibration grids, preset, layers kept in fp32)
CACHE_DIRNAME = ".export-cache"
# Layers of the fused TPNet kept in fp32 by the int8 export: the stem (its one-hot input gains nothing from
# int8) and the output layers (proposal logits, end logits, confidence), whose rounding moves every cell's
# probability; with them in fp32 the held-out coverage stays within 0.01 (docs/experiments/plan-speed.md, "int8").
INT8_KEEP_FP32 = (r".*/stem/.*", r".*/main_head/.*", r".*/end_head/end_head\.3/.*", r".*/conf_head/.*")

Array = NDArray[np.float32]


class Backend(Protocol):
    name: str

    def tpnet(self, x: Array) -> dict[str, Array]: ...

    def end_logits(self, decoder: Array, main_half: Array) -> Array: ...

    def tsnet(self, x: Array) -> Array: ...

    def tpnet_ends(self, x: Array) -> dict[str, Array]: ...


TPNET_OUTPUTS = ("logits", "conf_logits", "decoder", "main_half")
TPNET_ENDS_OUTPUTS = ("prob", "conf_logits", "end_prob")
# The fused graph's outputs compiled up to their last resize: OpenVINO's upsampling vectorises over channels, of
# which these maps have k, and was a fifth of the int8 network's time (docs/experiments/plan-speed.md). Cut from the
# exported IR, not exported anew, so an int8 IR keeps its quantisers and every value the resizes read.
ENDS_CUTS = {"prob": "diff_half", "end_prob": "end_half"}


class _TPNetGraph(torch.nn.Module):
    """What the Planner reads from TPNet, as a graph of tensors (no dict, no flags)."""

    def __init__(self, net: TPNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(x, ends=False, features=True)
        return tuple(out[name] for name in TPNET_OUTPUTS)


class _TPNetEndsGraph(torch.nn.Module):
    """TPNet with its end head and both softmaxes: what the geodesic waypoints read, in one graph (the decoder
    features never leave the runtime)."""

    def __init__(self, net: TPNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(x, ends=True, features=True)
        # softmax over a proposal's 2 logits is the sigmoid of their difference, and the bilinear upsampling is
        # linear: the difference is taken at half resolution, so k maps are upsampled instead of 2k (the same
        # probabilities to float rounding; the full-resolution logits are then unused and pruned from the graph)
        n, _, h2, w2 = out["main_half"].shape
        half = out["main_half"].view(n, -1, 2, h2, w2)
        diff = F.interpolate(half[:, :, 1] - half[:, :, 0], size=(2 * h2, 2 * w2), mode="bilinear", align_corners=False)
        return torch.sigmoid(diff), out["conf_logits"], end_probability(out["end_logits"])


class _EndGraph(torch.nn.Module):
    def __init__(self, net: TPNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, decoder: torch.Tensor, main_half: torch.Tensor) -> torch.Tensor:
        return self.net.end_logits(decoder, main_half)


@functools.lru_cache(maxsize=1)
def graph_code() -> str:
    """sha256 of the source that shapes an export: the networks' modules and the graph wrappers above. In each
    export's name, so a cache entry made by other code (an older checkout, an experiment) is never taken for this
    code's, whether or not EXPORT_VERSION was bumped."""
    from groundstation.models import tpnet, tsnet

    parts = [inspect.getsource(m) for m in (tpnet, tsnet, _TPNetGraph, _TPNetEndsGraph, _EndGraph)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def digest(module: torch.nn.Module, model_config: dict[str, Any]) -> str:
    """Hash of a module's weights and config, EXPORT_VERSION and `graph_code()`: the name of its exports in the
    cache."""
    h = hashlib.sha256(
        json.dumps({"export": EXPORT_VERSION, "code": graph_code(), "config": model_config}, sort_keys=True).encode()
    )
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:20]


def user_cache_dir() -> Path:
    """Where exports go when the weights' directory is read-only: $XDG_CACHE_HOME/forkpath (~/.cache/forkpath)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "forkpath" / "exports"


def _writable_dir(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path):
            pass
    except OSError:
        return False
    return True


def cache_roots(weights_dir: Path | None) -> list[Path]:
    """Cache directories in order of preference: beside the weights, then the user's cache."""
    roots = [weights_dir / CACHE_DIRNAME] if weights_dir is not None else []
    return [*roots, user_cache_dir()]


@dataclass(frozen=True)
class Export:
    """One exported network: its ONNX file (None for an int8 IR, made from another IR) and OpenVINO IR."""

    name: str
    onnx: Path | None
    ir: Path


def _export_entry(root: Path, name: str, key: str, with_onnx: bool = True) -> Export:
    d = root / f"{name}-{key}"
    return Export(name, d / f"{name}.onnx" if with_onnx else None, d / f"{name}.xml")


def ensure_export(
    name: str,
    key: str,
    weights_dir: Path | None,
    make: Callable[[Path, Path], None],
    with_onnx: bool = True,
    meta_extra: dict[str, Any] | None = None,
) -> Export:
    """The cached export `name`-`key`, made by make(onnx_path, ir_path) if no cache root holds it yet
    (with_onnx=False: an IR alone; meta_extra: more of what must match for an entry to count).

    An entry counts only when its meta.json names this key and the OpenVINO version that wrote it; it is
    written in a temporary directory and renamed into place, so a killed export leaves nothing half-made."""
    from groundstation.models import openvino_runtime as ovr

    meta = {"key": key, "export_version": EXPORT_VERSION, "openvino": ovr.version(), **(meta_extra or {})}
    roots = cache_roots(weights_dir)

    def valid(entry: Export) -> bool:
        try:
            return bool(
                json.loads((entry.ir.parent / "meta.json").read_text()) == meta
                and entry.ir.is_file()
                and (entry.onnx is None or entry.onnx.is_file())
            )
        except (OSError, ValueError):
            return False

    for root in roots:
        if valid(entry := _export_entry(root, name, key, with_onnx)):
            return entry
    for root in roots:
        if not _writable_dir(root):
            continue
        entry = _export_entry(root, name, key, with_onnx)
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root))
        try:
            make(tmp / f"{name}.onnx", tmp / entry.ir.name)
            (tmp / "meta.json").write_text(json.dumps(meta))
            if valid(entry):  # another process made it meanwhile (and may be reading it): theirs stays
                return entry
            if entry.ir.parent.exists():  # stale or torn: replaced whole
                shutil.rmtree(entry.ir.parent, ignore_errors=True)
            try:
                os.replace(tmp, entry.ir.parent)
            except OSError:  # another process put it there first; theirs is as good
                shutil.rmtree(tmp, ignore_errors=True)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return entry
    raise OSError(f"no writable cache directory for the exported models (tried: {', '.join(map(str, roots))})")


class TorchBackend:
    """The torch modules themselves (the reference; the backend for CUDA)."""

    name = "torch"

    def __init__(self, tpnet: TPNet, tsnet: torch.nn.Module, device: torch.device) -> None:
        self.tpnet_module, self.tsnet_module, self.device = tpnet, tsnet, device

    def _t(self, a: Array) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(self.device)

    @torch.inference_mode()
    def tpnet(self, x: Array) -> dict[str, Array]:
        out = self.tpnet_module(self._t(x), ends=False, features=True)
        return {name: out[name].cpu().numpy() for name in TPNET_OUTPUTS}

    @torch.inference_mode()
    def end_logits(self, decoder: Array, main_half: Array) -> Array:
        return self.tpnet_module.end_logits(self._t(decoder), self._t(main_half)).cpu().numpy()

    @torch.inference_mode()
    def tsnet(self, x: Array) -> Array:
        return self.tsnet_module(self._t(x)).cpu().numpy()

    @torch.inference_mode()
    def tpnet_ends(self, x: Array) -> dict[str, Array]:
        out = _TPNetEndsGraph(self.tpnet_module)(self._t(x))
        return {name: t.cpu().numpy() for name, t in zip(TPNET_ENDS_OUTPUTS, out, strict=True)}


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def cores_idle() -> bool:
    """True when the 1-minute load average leaves more than half a core idle besides this planner's own:
    intra-op threads then find their cores free; on busy cores they wait on each other (torch's threads were
    80x slower there), so one thread is used instead."""
    return os.getloadavg()[0] < cpu_count() - 0.5


class IdleCores:
    """`cores_idle()`, read at most every CHECK_S (the load average moves over seconds; each read is a
    syscall and a file parse)."""

    CHECK_S = 1.0

    def __init__(self) -> None:
        self._checked_at, self._idle = -1e9, False

    def __call__(self) -> bool:
        now = time.monotonic()
        if now - self._checked_at > self.CHECK_S:
            self._checked_at, self._idle = now, cores_idle()
        return self._idle


def threads_follow_load(threads: int) -> bool:
    """Whether a `threads` setting leaves the number of cores to the load, call by call: 0 (auto) on a machine
    with more than one core."""
    return threads == 0 and cpu_count() > 1


def more_cores(threads: int) -> Callable[[], bool]:
    """Whether work may use more than one core now, for a `threads` setting (0 = auto): threads >= 2 always,
    auto while `cores_idle()`, one thread never."""
    if threads_follow_load(threads):
        return IdleCores()
    return lambda: threads >= 2


class _Threaded:
    """One network compiled for 1 thread and, with threads = 0 (auto), also for every core; each call runs the
    all-core copy while `cores_idle()` (`IdleCores`) and the 1-thread copy otherwise."""

    def __init__(
        self, ir_path: Path, threads: int, batch_one: bool = False, cuts: dict[str, str] | None = None
    ) -> None:
        from groundstation.models import openvino_runtime as ovr

        self.auto = threads_follow_load(threads)
        self.one = ovr.Compiled(ir_path, 1 if threads == 0 else threads, batch_one, cuts)
        self.all = ovr.Compiled(ir_path, cpu_count(), batch_one, cuts) if self.auto else None
        self._idle = IdleCores()

    def __call__(self, *inputs: Array) -> dict[str, Array]:
        if self.all is None:
            return self.one(*inputs)
        return (self.all if self._idle() else self.one)(*inputs)


def int8_export(fp32: Export, key: str, weights_dir: Path | None) -> Export:
    """The int8 quantisation of the fused TPNet export `fp32` (NNCF, calibrated on the shipped validation
    grids, `groundstation.models.calibration`; INT8_KEEP_FP32 layers stay fp32), cached like every export."""
    from groundstation.models import calibration
    from groundstation.models import openvino_runtime as ovr

    def make(_onnx_path: Path, ir_path: Path) -> None:
        grids = calibration.load().astype(np.float32)
        ovr.quantize_int8(fp32.ir, ir_path, [(g[None],) for g in grids], INT8_KEEP_FP32)

    return ensure_export(
        f"{fp32.name}_int8",
        key,
        weights_dir,
        make,
        with_onnx=False,
        meta_extra={
            "int8_recipe": INT8_RECIPE,
            "int8_keep_fp32": list(INT8_KEEP_FP32),
            "nncf": ovr.nncf_version(),
            "calibration": calibration.digest(),
        },
    )


class OpenVinoBackend:
    """Exported copies of the modules in OpenVINO on the CPU, `threads` intra-op threads each (0: auto, every
    core while they are idle, else one; `_Threaded`)."""

    name = "openvino"

    def __init__(
        self,
        tpnet: TPNet,
        tsnet: torch.nn.Module,
        keys: dict[str, str],
        dirs: dict[str, Path | None],
        grid_shape: tuple[int, int],
        threads: int = 1,
        fused_ends: bool = False,
        precision: str = "int8",
    ) -> None:
        """keys: 'tpnet' and 'tsnet' -> `digest` of each module; dirs: the same -> where its checkpoint lives
        (None: the user's cache directory only); grid_shape: (rows, cols) of the grids the networks take;
        fused_ends: also export `tpnet_ends` (a TPNet with an end head only); precision: 'int8' runs
        `tpnet_ends` as its int8 quantisation (`int8_export`), 'fp32' as exported."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.precision = precision
        from groundstation.models import openvino_runtime as ovr

        rows, cols = grid_shape
        w1, k = tpnet.cfg.widths[0], tpnet.cfg.k
        x = torch.zeros(1, tpnet.cfg.in_channels, rows, cols)
        dec, half = torch.zeros(1, w1, rows // 2, cols // 2), torch.zeros(1, 2 * k, rows // 2, cols // 2)
        xs = torch.zeros(1, 2, rows, cols)

        def make(
            module: torch.nn.Module, example: tuple[torch.Tensor, ...], ins: tuple[str, ...], outs: tuple[str, ...]
        ) -> Callable[[Path, Path], None]:
            return lambda onnx_path, ir_path: ovr.export(module, example, ins, outs, onnx_path, ir_path)

        self.exports = {
            "tpnet": ensure_export(
                "tpnet", keys["tpnet"], dirs["tpnet"], make(_TPNetGraph(tpnet), (x,), ("x",), TPNET_OUTPUTS)
            ),
            "tsnet": ensure_export("tsnet", keys["tsnet"], dirs["tsnet"], make(tsnet, (xs,), ("x",), ("waypoints",))),
        }
        if tpnet.end_head is not None:
            self.exports["tpnet_end"] = ensure_export(
                "tpnet_end",
                keys["tpnet"],
                dirs["tpnet"],
                make(_EndGraph(tpnet), (dec, half), ("decoder", "main_half"), ("end_logits",)),
            )
        # the network each plan runs first (the fused one with geodesic waypoints, else TPNet) also gets a copy fixed
        # at a batch of 1 (`ovr.Compiled`), for a plan of one map; every compiled copy costs start-up and shut-down
        fused = fused_ends and tpnet.end_head is not None
        self._tp = _Threaded(self.exports["tpnet"].ir, threads, batch_one=not fused)
        self._ts = _Threaded(self.exports["tsnet"].ir, threads)
        self._end = _Threaded(self.exports["tpnet_end"].ir, threads) if "tpnet_end" in self.exports else None
        self._ends: _Threaded | None = None
        if fused:
            self.exports["tpnet_ends"] = ensure_export(
                "tpnet_ends",
                keys["tpnet"],
                dirs["tpnet"],
                make(_TPNetEndsGraph(tpnet), (x,), ("x",), TPNET_ENDS_OUTPUTS),
            )
            if precision == "int8":
                self.exports["tpnet_ends_int8"] = int8_export(self.exports["tpnet_ends"], keys["tpnet"], dirs["tpnet"])
            ends_ir = self.exports[f"tpnet_ends{'_int8' if precision == 'int8' else ''}"].ir
            self._ends = _Threaded(ends_ir, threads, batch_one=True, cuts=ENDS_CUTS)

    def tpnet(self, x: Array) -> dict[str, Array]:
        out = self._tp(x)
        return {name: out[name] for name in TPNET_OUTPUTS}

    def end_logits(self, decoder: Array, main_half: Array) -> Array:
        if self._end is None:
            raise ValueError("this TPNet has no end head (train.end_head)")
        return self._end(decoder, main_half)["end_logits"]

    def tsnet(self, x: Array) -> Array:
        return self._ts(x)["waypoints"]

    def tpnet_ends(self, x: Array) -> dict[str, Array]:
        if self._ends is None:
            raise ValueError("tpnet_ends: this backend was made without fused_ends, or its TPNet has no end head")
        out = self._ends(x)
        return {
            "prob": postprocess.traversable_from_half(out["diff_half"]),
            "conf_logits": out["conf_logits"],
            "end_prob": postprocess.end_probability_from_half(out["end_half"]),
        }
