# held-out quality of the geodesic planner, TPNet in fp32 vs int8 (planner.precision), on test splits made by datagen:
# the real maps' test regions (forkpath eval's real_map_set, 32 per map) and 3 shards of 16 scenes per sim kind
# of datagen's default plan's test split (18 shards, 288 scenes). Run from the repository root: PYTHONPATH=. python ...
import json, numpy as np
from groundstation.datagen import generate as gen
from groundstation.evaluation import evaluate as ev
from groundstation.flight.planner import Planner

real = ev.real_map_set(32)
cfg = gen.DatagenJobConfig(n_scenes=40000, shard_size=16)
count: dict[str, int] = {}
jobs = []
for j in gen.plan_jobs(cfg):
    if j.split == "test" and j.source == "sim":
        count[j.world] = count.get(j.world, 0) + 1
        if count[j.world] <= 3:
            jobs.append(j)
parts = [gen.make_shard(j, cfg)[0] for j in jobs]
syn = ev.EvalSet("synthetic", *[np.concatenate([p[k] for p in parts]) for k in ("grids", "waypoints", "n_goals")])
for precision in ("fp32", "int8"):
    planner = Planner(threads=1, precision=precision)
    out = {}
    for data in (real, syn):
        s = ev.evaluate_set(planner, data)
        out[data.name] = {k: round(s[k], 4) for k in ("coverage", "collision_rate", "minFDE_k_m", "minADE_k_m")}
        out[data.name]["scenes"] = len(data.grids)
    print(precision, json.dumps(out), flush=True)
