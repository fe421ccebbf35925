"""The OpenVINO adapter: torch module -> ONNX file -> OpenVINO IR, and compiled models that run it on the CPU.

The only module that imports `openvino` and `onnx` (tests/test_layout.py). `groundstation.models.runtime`
decides what to export and where the files live; this module only converts and runs them.

Export: `torch.onnx.export` with the TorchScript tracer (the graph of a plain forward pass, batch axis
dynamic), checked by `onnx.checker`, then read by OpenVINO and saved as IR (.xml + .bin, fp32 weights).
Run: one compiled model per network on the CPU, with a latency hint, one stream, `threads` intra-op threads
and no core pinning: pinned threads on cores that other processes share wait on each other
(docs/configuration.md, `planner.threads`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import openvino as ov
import torch
from numpy.typing import NDArray

OPSET = 17  # ONNX opset: every op TPNet and TSNet use (LSTM cells, bilinear resize, pixel unshuffle) is in it

_CORE: ov.Core | None = None


def version() -> str:
    """OpenVINO's version: part of what an exported IR was made with."""
    return str(ov.get_version())


def _core() -> ov.Core:
    global _CORE
    if _CORE is None:
        _CORE = ov.Core()
    return _CORE


def export(
    module: torch.nn.Module,
    example: Sequence[torch.Tensor],
    input_names: Sequence[str],
    output_names: Sequence[str],
    onnx_path: Path,
    ir_path: Path,
) -> None:
    """Write `module` (eval mode) as ONNX at onnx_path and as OpenVINO IR at ir_path (.xml, with its .bin)."""
    dynamic = {name: {0: "batch"} for name in [*input_names, *output_names]}
    with warnings.catch_warnings():  # the tracer's notes on shape arithmetic: the batch axis stays dynamic
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            tuple(example),
            str(onnx_path),
            dynamo=False,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes=dynamic,
            opset_version=OPSET,
        )
    onnx.checker.check_model(str(onnx_path), full_check=True)
    ov.save_model(_core().read_model(str(onnx_path)), str(ir_path), compress_to_fp16=False)


class Compiled:
    """One network compiled for the CPU: call it with float32 arrays, get its outputs by name."""

    def __init__(self, ir_path: Path, threads: int) -> None:
        config = {
            "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": 1,
            "INFERENCE_NUM_THREADS": max(1, int(threads)),
            "ENABLE_CPU_PINNING": False,
        }
        self._model = _core().compile_model(_core().read_model(str(ir_path)), "CPU", config)
        self._request = self._model.create_infer_request()
        self.output_names = [o.get_any_name() for o in self._model.outputs]

    def __call__(self, *inputs: NDArray[np.float32]) -> dict[str, NDArray[np.float32]]:
        result = self._request.infer([np.ascontiguousarray(a, dtype=np.float32) for a in inputs])
        # the request reuses its output buffers on the next call: hand out copies
        return {name: np.array(result[o]) for name, o in zip(self.output_names, self._model.outputs, strict=True)}
