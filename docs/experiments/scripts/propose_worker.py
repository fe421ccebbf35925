# one variant: median ms of Planner.propose per mode on the X-junction, one thread; prints JSON
import json, sys, time, inspect
import numpy as np, torch
torch.set_num_threads(1)
from groundstation.flight.planner import Planner
backend, reps = sys.argv[1], int(sys.argv[2])
g = np.load("./groundstation/examples/x_junction.npz")["grids"]
has_backend = "backend" in inspect.signature(Planner).parameters
out = {}
for mode in ("tsnet", "checked", "geodesic"):
    kw = dict(waypoints=mode)
    if has_backend: kw.update(backend=backend, threads=1)
    p = Planner(**kw)
    for _ in range(5): p.propose(g)
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); p.propose(g); ts.append(time.perf_counter() - t)
    out[mode] = ts
print(json.dumps(out))
