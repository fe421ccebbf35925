# Planner.propose (geodesic waypoints, int8 TPNet, OpenVINO) with threads = 1 and 2 (2: the network on two intra-op
# threads and, from 2026-12-25, the grid work's goal-independent part on a second thread beside it), idle and with two
# spinning processes, on the 10 scenes of `forkpath bench planners --quick --scenes 10`, rounds interleaved. Run it from
# a tree's root with PYTHONPATH at that tree (docs/experiments/plan-speed.md):
#   PYTHONPATH=$PWD python docs/experiments/scripts/plan_overlap.py [SCENES.pkl] [ROUNDS]
import os
import pickle
import subprocess
import sys
import time

import numpy as np

from groundstation.evaluation.bench_planners import BenchOptions, load_scenes
from groundstation.flight.planner import Planner

cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/k_scaling_scenes.pkl"
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
planners = {t: Planner(threads=t) for t in (1, 2)}
if os.path.exists(cache):
    scenes = pickle.load(open(cache, "rb"))
else:
    base = planners[1]
    scenes = load_scenes(BenchOptions(synthetic_scenes=5, real_scenes=5), None, base.rows, base.cols, base.resolution_m)
    pickle.dump(scenes, open(cache, "wb"))
times: dict[tuple[str, int], list[float]] = {}
for load in ("idle", "+2 busy"):
    spin = []
    if load != "idle":
        spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
        time.sleep(1)
    try:
        for p in planners.values():
            for s in scenes:
                p.propose(s.grid[None])
        for _ in range(rounds):
            for s in scenes:
                for t, p in planners.items():
                    for _ in range(3):
                        t0 = time.perf_counter()
                        p.propose(s.grid[None])
                        times.setdefault((load, t), []).append((time.perf_counter() - t0) * 1e3)
    finally:
        for proc in spin:
            proc.kill()
            proc.wait()
print("| load | threads | propose median / p95 ms |")
for (load, t), v in times.items():
    print(f"| {load} | {t} | {np.median(v):.2f} / {np.percentile(v, 95):.2f} |")
for load in ("idle", "+2 busy"):
    print(load, "threads 2 / 1 (median)", round(float(np.median(times[(load, 2)]) / np.median(times[(load, 1)])), 3))
