# Time of geodesic.smooth_waypoints per call, on the calls `Planner.propose` makes at k = 8 (random heads, as the
# benchmark) on the 10 scenes of `forkpath bench planners --quick --scenes 10`. Run it from a tree's root with
# PYTHONPATH at that tree, trees alternating (docs/results.md, Planners):
#   PYTHONPATH=$PWD python docs/experiments/scripts/smooth_calls.py [SCENES.pkl]
import os
import pickle
import sys
import time

from groundstation.evaluation.bench_planners import BenchOptions, load_scenes, planner_with_k
from groundstation.flight import geodesic
from groundstation.flight.planner import Planner

cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl"
base = Planner(threads=1)
if os.path.exists(cache):
    scenes = pickle.load(open(cache, "rb"))
else:
    scenes = load_scenes(BenchOptions(synthetic_scenes=5, real_scenes=5), None, base.rows, base.cols, base.resolution_m)
    pickle.dump(scenes, open(cache, "wb"))
calls = []
smooth = geodesic.smooth_waypoints


def record(*args, **kwargs):
    calls.append((args, kwargs))
    return smooth(*args, **kwargs)


geodesic.smooth_waypoints = record
model = planner_with_k(base, 8)[0]
for s in scenes:
    model.propose(s.grid[None])
geodesic.smooth_waypoints = smooth
t0 = time.perf_counter()
for _ in range(20):
    for args, kwargs in calls:
        smooth(*args, **kwargs)
print(f"{len(calls)} calls, {(time.perf_counter() - t0) / 20 / len(calls) * 1e6:.1f} us per call")
