# What a narrower TPNet would save: the fused int8 network (TPNet, end head, softmaxes; `backend.tpnet_ends`) of the
# shipped widths against randomly initialised TPNets of narrower widths (timing only: NNCF calibrates them on the
# shipped calibration grids like the real one), one thread, on the 10 scenes of `forkpath bench planners --quick
# --scenes 10`, calls interleaved; then OpenVINO's per-layer times (PERF_COUNT) by layer type. Run it from a tree's root:
#   PYTHONPATH=$PWD python docs/experiments/scripts/narrow_tpnet_timing.py [SCENES.pkl]
import collections
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from groundstation.flight.planner import Planner, fuse_batchnorm
from groundstation.models import checkpoints
from groundstation.models import openvino_runtime as ovr

scenes = pickle.load(open(sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl", "rb"))
base = Planner(threads=1)
variants = {"shipped " + "/".join(map(str, base.tp_config["widths"])): base}
for widths in ((16, 32, 64), (12, 24, 48)):
    torch.manual_seed(0)
    model = fuse_batchnorm(checkpoints.build_model("tpnet", dict(base.tp_config, widths=list(widths))).eval())
    variants["random " + "/".join(map(str, widths))] = base.with_tpnet(model, Path(tempfile.mkdtemp()))
xs = [s.grid[None].astype(np.float32) for s in scenes]
times: dict[str, list[float]] = {n: [] for n in variants}
for _ in range(8):
    for x in xs:
        for n, p in variants.items():
            t0 = time.perf_counter()
            p.backend.tpnet_ends(x)
            times[n].append((time.perf_counter() - t0) * 1e3)
for n, p in variants.items():
    params = sum(q.numel() for q in p.tpnet.parameters())
    print(f"{n}: {params} parameters, fused int8 network median {np.median(times[n]):.3f} ms")
    model = ovr._core().read_model(str(p.backend.exports["tpnet_ends_int8"].ir))
    model.reshape({"x": [1, 4, 128, 128]})
    config = {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1, "PERF_COUNT": True, "INFERENCE_PRECISION_HINT": "f32"}
    request = ovr._core().compile_model(model, "CPU", config).create_infer_request()
    by_type: dict[str, float] = collections.defaultdict(float)
    for x in xs * 3:
        request.infer([x])
        for info in request.profiling_info:
            by_type[info.node_type] += info.real_time.total_seconds() * 1e3 / (3 * len(xs))
    top = sorted(by_type.items(), key=lambda kv: -kv[1])[:4]
    print("   by layer type (ms):", ", ".join(f"{t} {v:.2f}" for t, v in top), f"(all {sum(by_type.values()):.2f})")
