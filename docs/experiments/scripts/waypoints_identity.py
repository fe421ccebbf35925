# Are a tree's geodesic waypoints bit-identical to another's? `make` (in the reference tree) records inputs (the
# 10 bench scenes at k = 1, 3, 4, 8 with the benchmark's random heads, and 46 demo-maze maps from MAPS.pkl, a
# pickled list of LocalMaps, at k = 3, 4) and the outputs of geodesic_waypoints (with and without end maps, with
# taken ends) and repair_colliding; `check` (in the tree under test) recomputes them and counts differences:
#   PYTHONPATH=$PWD python docs/experiments/scripts/waypoints_identity.py make DIR [MAPS.pkl]
#   PYTHONPATH=$PWD python docs/experiments/scripts/waypoints_identity.py check DIR
import pickle
import sys

import numpy as np

from groundstation.flight import waypoints as wp

verb, folder = sys.argv[1], sys.argv[2]
if verb == "make":
    from groundstation.evaluation.bench_planners import BenchOptions, load_scenes, planner_with_k
    from groundstation.flight.planner import Planner

    base = Planner(threads=1)
    scenes = load_scenes(BenchOptions(synthetic_scenes=5, real_scenes=5), None, base.rows, base.cols, base.resolution_m)
    maps = pickle.load(open(sys.argv[3], "rb"))[::3] if len(sys.argv) > 3 else []
    inputs = []
    for k in (1, 4, 8, 3):
        m = planner_with_k(base, k)[0]
        for g in [s.grid for s in scenes] + ([lm.grid for lm in maps] if k in (4, 3) else []):
            o = m.backend.tpnet_ends(g[None].astype(np.float32))
            inputs.append((g, o["prob"][0], o["end_prob"][0]))
    pickle.dump(inputs, open(f"{folder}/inputs.pkl", "wb"))
inputs = pickle.load(open(f"{folder}/inputs.pkl", "rb"))
rng = np.random.default_rng(5)
outs = []
for g, prob, ends in inputs:
    k = prob.shape[0]
    fb = np.full((k, 16, 2), np.nan, np.float32)
    outs.append(wp.geodesic_waypoints(g, prob, fb, end_prob=ends))
    outs.append(wp.geodesic_waypoints(g, prob, fb))
    outs.append(wp.geodesic_waypoints(g, prob, fb, end_prob=ends, taken=[(20.5, 64.5), (64.5, 10.5)]))
    angles = rng.uniform(-3, 3, k)
    straight = np.stack([np.linspace([64, 64], [64 + 50 * np.sin(a), 64 - 50 * np.cos(a)], 16) for a in angles])
    outs.append(wp.repair_colliding(g, prob, straight.astype(np.float32), 4.0, ends)[0])
if verb == "make":
    np.savez(f"{folder}/outputs.npz", *outs)
    print(len(outs), "outputs recorded")
else:
    ref = np.load(f"{folder}/outputs.npz")
    bad = sum(not np.array_equal(ref[f"arr_{i}"], o, equal_nan=True) for i, o in enumerate(outs))
    print(f"{len(outs)} outputs, {bad} differ")
