# CPU time (process time) of Planner.propose at k = 1, 4, 8 on the 10 scenes of `forkpath bench planners --quick
# --scenes 10` (k != 4: TPNet with random heads, as the benchmark), and its two parts apart: the fused network
# (backend.tpnet_ends) and the grid work (waypoints.geodesic_waypoints). Median ms over scenes x 5 repeats. Run it
# from a tree's root with PYTHONPATH at that tree, trees alternating (docs/experiments/plan-speed.md):
#   PYTHONPATH=$PWD python docs/experiments/scripts/k_scaling.py [SCENES.pkl] [spline|batched]
import os
import pickle
import sys
import time

import numpy as np

from groundstation.evaluation.bench_planners import BenchOptions, load_scenes, planner_with_k
from groundstation.flight import waypoints as wp
from groundstation.flight.planner import Planner

cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl"
smoothing = sys.argv[2] if len(sys.argv) > 2 else "spline"  # planner.smoothing
base = Planner(threads=1, smoothing=smoothing)
if os.path.exists(cache):
    scenes = pickle.load(open(cache, "rb"))
else:
    scenes = load_scenes(BenchOptions(synthetic_scenes=5, real_scenes=5), None, base.rows, base.cols, base.resolution_m)
    pickle.dump(scenes, open(cache, "wb"))
ks = [1, 4, 8]
models = {k: planner_with_k(base, k)[0] for k in ks}
for k in ks:
    models[k].propose(scenes[0].grid[None])
times = {k: {"propose": [], "net": [], "grid": []} for k in ks}
for _ in range(5):
    for s in scenes:
        g = s.grid
        for k in ks:
            m = models[k]
            t0 = time.process_time()
            m.propose(g[None])
            t1 = time.process_time()
            out = m.backend.tpnet_ends(g[None].astype(np.float32))
            t2 = time.process_time()
            fallback = np.full((m.k, m.n_waypoints, 2), np.nan, np.float32)
            wp.geodesic_waypoints(
                g, out["prob"][0], fallback, end_prob=out["end_prob"][0], batched=smoothing == "batched"
            )
            t3 = time.process_time()
            for name, t in (("propose", t1 - t0), ("net", t2 - t1), ("grid", t3 - t2)):
                times[k][name].append(t * 1e3)
for k in ks:
    print(smoothing, k, {n: round(float(np.median(v)), 2) for n, v in times[k].items()})
print(smoothing, "t(8)/t(1)", round(float(np.median(times[8]["propose"]) / np.median(times[1]["propose"])), 2))
