# The fused TPNet with its last two resizes, sigmoid and end softmax after the runtime (`runtime.ENDS_CUTS`,
# `postprocess`) against the same IR compiled whole: network outputs and `Planner.propose`'s waypoints on the
# real maps' test regions (32 per map) and the bench's scenes, at k = 4 (the shipped heads) and k = 1, 8 (the
# bench's random heads), int8 and fp32; then the fused call's time, both interleaved, one thread.
#   PYTHONPATH=$PWD python docs/experiments/scripts/resize_after_runtime.py
import time

import numpy as np

from groundstation.evaluation import evaluate as ev
from groundstation.evaluation.bench_planners import BenchOptions, load_scenes, planner_with_k
from groundstation.flight.planner import Planner
from groundstation.models import openvino_runtime as ovr

real = ev.real_map_set(32)
base = Planner(threads=1)
bench = load_scenes(BenchOptions(synthetic_scenes=20, real_scenes=20), None, base.rows, base.cols, base.resolution_m)
bench_grids = np.stack([s.grid for s in bench])
for precision in ("int8", "fp32"):
    base = Planner(threads=1, precision=precision)
    for k in (4, 1, 8):
        planner = planner_with_k(base, k)[0]
        grids = np.concatenate([real.grids, bench_grids]) if k == 4 else bench_grids
        backend = planner.backend
        name = "tpnet_ends_int8" if precision == "int8" else "tpnet_ends"
        whole = ovr.Compiled(backend.exports[name].ir, 1, batch_one=True)
        cut = backend.tpnet_ends
        d_prob = d_end = d_wp = 0.0
        same = 0
        times: dict[str, list[float]] = {"whole": [], "cut": []}
        for g in grids:
            x = g[None].astype(np.float32)
            for label, call in (("whole", whole), ("cut", cut)):
                t0 = time.perf_counter()
                call(x)
                times[label].append(time.perf_counter() - t0)
            a, b = whole(x), cut(x)
            d_prob = max(d_prob, float(np.abs(a["prob"] - b["prob"]).max()))
            d_end = max(d_end, float(np.abs(a["end_prob"] - b["end_prob"]).max()))
            w_cut = planner.propose(g[None])[0]
            backend.tpnet_ends = lambda x, whole=whole: whole(x)  # the whole graph, as before the cut
            w_whole = planner.propose(g[None])[0]
            backend.tpnet_ends = cut
            same += bool(np.array_equal(w_cut, w_whole, equal_nan=True))
            d_wp = max(d_wp, float(np.nanmax(np.abs(w_cut - w_whole))) if np.isfinite(w_cut).any() else 0.0)
        ms = {label: 1e3 * float(np.median(v)) for label, v in times.items()}
        print(
            f"{precision} k={k}: {len(grids)} grids, waypoints identical in {same}, largest waypoint difference "
            f"{d_wp:.3g} cells; prob {d_prob:.2g}, end_prob {d_end:.2g}; fused call median "
            f"{ms['whole']:.2f} ms whole, {ms['cut']:.2f} ms cut",
            flush=True,
        )
