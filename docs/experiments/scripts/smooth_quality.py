# held-out quality of the default planner (geodesic waypoints, int8 TPNet) of the tree on PYTHONPATH, on the test
# splits int8_quality.py uses: the real maps' test regions (forkpath eval's real_map_set, 32 per map) and 3 shards
# of 16 scenes per sim kind of datagen's default plan's test split (18 shards, 288 scenes); or REAL scenes per map
# and SHARDS per sim kind. The scenes are made once and kept in SETS.pkl, so trees compared read the same ones.
# From a tree's root, trees in turn:
#   PYTHONPATH=$PWD python docs/experiments/scripts/smooth_quality.py [SETS.pkl [REAL SHARDS]]
import json
import os
import pickle
import sys

import numpy as np

from groundstation.datagen import generate as gen
from groundstation.evaluation import evaluate as ev
from groundstation.flight.planner import Planner

cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/smooth_quality_sets.pkl"
real_per_map, shards_per_kind = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (32, 3)
if os.path.exists(cache):
    real, syn = pickle.load(open(cache, "rb"))
else:
    real = ev.real_map_set(real_per_map)
    cfg = gen.DatagenJobConfig(n_scenes=40000, shard_size=16)
    count: dict[str, int] = {}
    jobs = []
    for j in gen.plan_jobs(cfg):
        if j.split == "test" and j.source == "sim":
            count[j.world] = count.get(j.world, 0) + 1
            if count[j.world] <= shards_per_kind:
                jobs.append(j)
    parts = [gen.make_shard(j, cfg)[0] for j in jobs]
    syn = ev.EvalSet("synthetic", *[np.concatenate([p[k] for p in parts]) for k in ("grids", "waypoints", "n_goals")])
    pickle.dump((real, syn), open(cache, "wb"))
planner = Planner(threads=1)
out = {}
for data in (real, syn):
    s = ev.evaluate_set(planner, data)
    out[data.name] = {k: round(s[k], 4) for k in ("coverage", "collision_rate", "minFDE_k_m", "minADE_k_m")}
    out[data.name]["scenes"] = len(data.grids)
print(planner.describe()["precision"], json.dumps(out), flush=True)
