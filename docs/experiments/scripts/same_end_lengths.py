# forkpath's path length to the goal against its length to its own end, per goal it reaches, both set against the
# grid geodesic (the any-angle optimum in the benchmark's planning space); on the scenes of
# `forkpath bench planners --quick --scenes 10` (plan_overlap.py caches them). docs/experiments/plan-speed.md,
# "2026-12-25 (later)". Run from a tree's root:
#   PYTHONPATH=$PWD python docs/experiments/scripts/same_end_lengths.py [SCENES.pkl]
import os
import pickle
import sys

import numpy as np

from groundstation.evaluation import bench_planners as bp
from groundstation.evaluation.evaluate import COVERAGE_M
from groundstation.flight import geodesic as geo
from groundstation.flight.planner import Planner

cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl"
planner = Planner(threads=1)
res = planner.resolution_m
if os.path.exists(cache):
    scenes = pickle.load(open(cache, "rb"))
else:
    opts = bp.BenchOptions(synthetic_scenes=5, real_scenes=5)
    scenes = bp.load_scenes(opts, None, planner.rows, planner.cols, res)
    pickle.dump(scenes, open(cache, "wb"))
to_goal = to_end = optimum_goal = optimum_end = 0.0
for s in scenes:
    wps = planner.propose(s.grid[None])[0][0].astype(np.float64)
    for j in range(min(4, len(s.goals))):
        path = bp._nearest_end(list(wps), s.goals[j])
        if path is None or np.linalg.norm(path[-1] - s.goals[j]) * res > COVERAGE_M:
            continue
        end = bp.space_snapper(s)(path[-1])
        optimum = None if end is None else geo.geodesic_paths(s.space, s.start_rc, end[None])[0]
        if optimum is None:
            continue
        fork_m, goal_m, end_m = (geo.path_length(p) * res for p in (path, s.geodesic[j], optimum))
        # the optimum at forkpath's path clearance (waypoints.CLEARANCES_CELLS[0]) instead of the drone radius
        wide = geo.geodesic_paths(geo.scene_traversable(s.grid, s.start_rc, 5.5), s.start_rc, end[None])[0]
        wide_ratio = f"{geo.path_length(wide) * res / end_m:.3f}" if wide is not None else "-"
        to_goal += fork_m
        optimum_goal += goal_m
        optimum_end += end_m
        print(
            f"{s.name} goal {j}: / optimum to the goal {fork_m / goal_m:.3f}, to its own end {fork_m / end_m:.3f}; "
            f"the optimum at 5.5 cells / at the radius, to that end: {wide_ratio}"
        )
print(f"over the goals reached: to the goal {to_goal / optimum_goal:.4f}, to its own end {to_goal / optimum_end:.4f}")
