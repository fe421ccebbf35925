# one variant in its own process: median ms of Planner.propose (geodesic waypoints, OpenVINO, one thread) over the
# scenes of an npz, per k (TPNet rebuilt with k heads as `forkpath bench planners` does); prints JSON
import inspect, json, sys, time
import numpy as np
from groundstation.evaluation.bench_planners import planner_with_k
from groundstation.flight.planner import Planner
scenes, precision, reps = sys.argv[1], sys.argv[2], int(sys.argv[3])
grids = np.load(scenes)["grids"]
kw = {"threads": 1}
if "precision" in inspect.signature(Planner).parameters:
    kw["precision"] = precision
base = Planner(**kw)
out = {}
for k in (1, 4, 8):
    p = planner_with_k(base, k)[0]
    for g in grids[:2]:
        p.propose(g[None])
    ts = []
    for _ in range(reps):
        for g in grids:
            t = time.perf_counter(); p.propose(g[None]); ts.append(time.perf_counter() - t)
    out[k] = ts
print(json.dumps(out))
