"""The OpenVINO adapter: torch module -> ONNX file -> OpenVINO IR (fp32, or int8 by NNCF's post-training
quantisation), and compiled models that run it on the CPU.

The only module that imports `openvino`, `onnx` and `nncf` (tests/test_layout.py). `groundstation.models.runtime`
decides what to export and where the files live; this module only converts and runs them.

Export: `torch.onnx.export` with the TorchScript tracer (the graph of a plain forward pass, batch axis
dynamic), checked by `onnx.checker`, then read by OpenVINO and saved as IR (.xml + .bin, fp32 weights).
Run: one compiled model per network on the CPU, with a latency hint, one stream, `threads` intra-op threads
and no core pinning: pinned threads on cores that other processes share wait on each other
(docs/configuration.md, `planner.threads`).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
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
    import onnx  # only to export: its import (~0.5 s, most of it ml_dtypes) stays off every planner's start-up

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


def nncf_version() -> str:
    """NNCF's version, without importing it (imported only to quantise: seconds, never on the planning path)."""
    import importlib.metadata

    try:
        return importlib.metadata.version("nncf")
    except importlib.metadata.PackageNotFoundError as exc:
        raise OSError("the int8 export needs nncf (pip install nncf; or planner.precision = 'fp32')") from exc


def quantize_int8(
    ir_in: Path, ir_out: Path, calibration: Sequence[Sequence[NDArray[np.float32]]], keep_fp32: Sequence[str]
) -> None:
    """Post-training int8 quantisation of the IR at ir_in (NNCF, the default 'performance' preset: symmetric
    int8 weights and activations), calibrated on `calibration` (each item: one call's inputs, batch of 1),
    written as IR at ir_out. keep_fp32: regular expressions over node names of the layers left in fp32 (every
    pattern must match a node)."""
    import nncf  # noqa: I001 (imported here: see nncf_version)

    model = _core().read_model(str(ir_in))
    nncf.set_log_level(logging.ERROR)
    with contextlib.redirect_stdout(io.StringIO()):  # its progress bars: a caller's stdout may be JSON
        quantized = nncf.quantize(
            model,
            nncf.Dataset(list(calibration), lambda item: item[0] if len(item) == 1 else list(item)),
            subset_size=len(calibration),
            ignored_scope=nncf.IgnoredScope(patterns=list(keep_fp32)),
        )
    ov.save_model(quantized, str(ir_out), compress_to_fp16=False)


RESIZE_SEARCH_DEPTH = 8  # nodes walked up from an output to find its last resize


def cut_at_resizes(model: ov.Model, cuts: dict[str, str]) -> ov.Model:
    """`model` with each output named in `cuts` replaced by the input of the last resize (`Interpolate`) before it,
    under the new name `cuts[name]`; the other outputs as they are. The nodes kept are the model's own (in an int8
    IR its quantisers too), so the new outputs are the values the resize read; what followed the resize is left
    out of the compiled graph."""
    outputs = []
    for out in model.outputs:
        name = out.get_any_name()
        source = out.get_node().input_value(0)  # what the Result reads
        if name in cuts:
            node = source.get_node()
            for _ in range(RESIZE_SEARCH_DEPTH):
                if node.get_type_name() == "Interpolate":
                    break
                if node.get_input_size() == 0:
                    raise ValueError(f"cut_at_resizes: no resize before output {name!r}")
                node = node.input_value(0).get_node()
            else:
                raise ValueError(f"cut_at_resizes: no resize within {RESIZE_SEARCH_DEPTH} nodes of output {name!r}")
            source = node.input_value(0)
            source.get_tensor().set_names({cuts[name]})
        outputs.append(ov.opset13.result(source))
    missing = set(cuts) - {o.get_any_name() for o in model.outputs}
    if missing:
        raise ValueError(f"cut_at_resizes: the model has no output {sorted(missing)}")
    return ov.Model(outputs, model.get_parameters(), model.get_friendly_name())


class Compiled:
    """One network compiled for the CPU: call it with float32 arrays, get its outputs by name.

    batch_one: also compile a copy whose inputs are fixed at a batch of 1, for the calls with one item (a plan for
    one map): with every shape known at compile time OpenVINO plans the layers' memory once (the fused TPNet's call
    6-10 % faster, the same outputs). cuts: outputs ended at their last resize (`cut_at_resizes`)."""

    def __init__(
        self, ir_path: Path, threads: int, batch_one: bool = False, cuts: dict[str, str] | None = None
    ) -> None:
        config = {
            "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": 1,
            "INFERENCE_NUM_THREADS": max(1, int(threads)),
            "ENABLE_CPU_PINNING": False,
            # float32 wherever the network is not int8: OpenVINO's CPU default is bf16 on cores that have it
            # (AVX512_BF16, AMX), which are then not the networks torch checks (experiments/inference-runtime.md)
            "INFERENCE_PRECISION_HINT": "f32",
        }

        def read() -> ov.Model:
            model = _core().read_model(str(ir_path))
            return cut_at_resizes(model, cuts) if cuts else model

        self._model = _core().compile_model(read(), "CPU", config)
        self._request = self._model.create_infer_request()
        self.output_names = [o.get_any_name() for o in self._model.outputs]
        self._one: ov.InferRequest | None = None
        self._held: list[NDArray[np.float32]] = []
        if batch_one:
            model = read()
            model.reshape({i.get_any_name(): [1, *list(i.get_partial_shape())[1:]] for i in model.inputs})
            self._one = _core().compile_model(model, "CPU", config).create_infer_request()

    def __call__(self, *inputs: NDArray[np.float32]) -> dict[str, NDArray[np.float32]]:
        """The outputs by name, fresh arrays (the request's own buffers are overwritten by its next call), each
        copied once. The inputs are handed over as tensors on their own memory and the request run without
        arguments: `infer(inputs)` inspects and dispatches them in Python first (~0.3 ms a call)."""
        if len(inputs) != len(self._model.inputs):
            raise ValueError(f"expected {len(self._model.inputs)} inputs, got {len(inputs)}")
        request = self._one if self._one is not None and all(a.shape[:1] == (1,) for a in inputs) else self._request
        # a tensor on an array's memory does not keep the array alive: held here until the next call replaces them
        self._held = [np.ascontiguousarray(a, dtype=np.float32) for a in inputs]
        for i, a in enumerate(self._held):
            request.set_input_tensor(i, ov.Tensor(a, shared_memory=True))
        request.infer()
        return {name: request.get_output_tensor(i).data.copy() for i, name in enumerate(self.output_names)}
