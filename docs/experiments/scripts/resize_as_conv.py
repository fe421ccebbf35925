# The fused network's two bilinear 2x resizes (the proposals' logit difference, the end logits) as an edge pad and a
# fixed depthwise transposed convolution (kernel [0.25, 0.75, 0.75, 0.25] in each axis: the same interpolation, its sums
# in another order), exported and quantised like the shipped one (the transposed convolutions kept in float32), against
# the shipped export: time (one thread, batch of one, calls interleaved) and how far the outputs move. Not shipped:
# docs/experiments/plan-speed.md. Run it from a tree's root:
#   PYTHONPATH=$PWD python docs/experiments/scripts/resize_as_conv.py [SCENES.pkl]
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from groundstation.flight.planner import Planner
from groundstation.models import calibration, runtime
from groundstation.models import openvino_runtime as ovr

scenes = pickle.load(open(sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl", "rb"))
planner = Planner(threads=1)
real_interpolate = F.interpolate
taps = torch.tensor([0.25, 0.75, 0.75, 0.25])


def bilinear_2x_as_conv(x: torch.Tensor, size=None, scale_factor=None, mode="nearest", align_corners=None):
    h, w = x.shape[-2:]
    doubled = size is not None and tuple(size) == (2 * h, 2 * w)
    if mode != "bilinear" or align_corners or not doubled:
        return real_interpolate(x, size=size, scale_factor=scale_factor, mode=mode, align_corners=align_corners)
    c = int(x.shape[1])  # a constant in the trace: the export needs a kernel of known shape
    weight = torch.outer(taps, taps).expand(c, 1, 4, 4).contiguous()
    return F.conv_transpose2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), weight, stride=2, padding=3, groups=c)


x0 = torch.zeros(1, 4, planner.rows, planner.cols)
graph = runtime._TPNetEndsGraph(planner.tpnet).eval()
with torch.no_grad():
    probe = torch.randn(1, planner.k, 64, 64)
    print("conv == bilinear (torch):", float((bilinear_2x_as_conv(probe, size=(128, 128), mode="bilinear",
          align_corners=False) - real_interpolate(probe, size=(128, 128), mode="bilinear", align_corners=False)).abs().max()))
work = Path(tempfile.mkdtemp())
F.interpolate = bilinear_2x_as_conv  # only while exporting
try:
    ovr.export(graph, (x0,), ("x",), runtime.TPNET_ENDS_OUTPUTS, work / "conv.onnx", work / "conv.xml")
finally:
    F.interpolate = real_interpolate
grids = calibration.load().astype(np.float32)
ovr.quantize_int8(work / "conv.xml", work / "conv_int8.xml", [(g[None],) for g in grids],
                  (*runtime.INT8_KEEP_FP32, r".*ConvTranspose.*", r".*/Pad.*"))
shipped = {"fp32": planner.backend.exports["tpnet_ends"].ir, "int8": planner.backend.exports["tpnet_ends_int8"].ir}
ovr.quantize_int8(shipped["fp32"], work / "again_int8.xml", [(g[None],) for g in grids], runtime.INT8_KEEP_FP32)
again = ovr.Compiled(work / "again_int8.xml", 1, batch_one=True)
variants = {
    "shipped fp32": ovr.Compiled(shipped["fp32"], 1, batch_one=True),
    "conv fp32": ovr.Compiled(work / "conv.xml", 1, batch_one=True),
    "shipped int8": ovr.Compiled(shipped["int8"], 1, batch_one=True),
    "conv int8": ovr.Compiled(work / "conv_int8.xml", 1, batch_one=True),
}
xs = [s.grid[None].astype(np.float32) for s in scenes]
for prec in ("fp32", "int8"):
    diffs = [max(float(np.abs(variants[f"conv {prec}"](x)[n] - variants[f"shipped {prec}"](x)[n]).max())
                 for n in ("prob", "end_prob")) for x in xs]
    print(f"{prec}: largest change of a probability, conv against shipped: {max(diffs):.2e}")
redo = [max(float(np.abs(again(x)[n] - variants["shipped int8"](x)[n]).max()) for n in ("prob", "end_prob")) for x in xs]
print(f"int8: the shipped export quantised again, against the shipped int8: {max(redo):.2e}")
times: dict[str, list[float]] = {n: [] for n in variants}
for _ in range(10):
    for x in xs:
        for n, c in variants.items():
            t0 = time.perf_counter()
            c(x)
            times[n].append((time.perf_counter() - t0) * 1e3)
print("median ms:", {n: round(float(np.median(v)), 3) for n, v in times.items()})
