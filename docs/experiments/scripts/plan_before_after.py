# Planner.propose before (BASE_TREE, a checkout of the commit to compare against) and after (this tree, fp32 and
# int8 TPNet), interleaved rounds, each variant in its own process; the X-junction example and 8 scenes flown by
# `forkpath bench planners`'s generator (4 real-map test regions, 4 held-out sim worlds). Usage, from the root:
#   BASE_TREE=/tmp/base python docs/experiments/scripts/plan_before_after.py ROUNDS REPS
import json, os, subprocess, sys
import numpy as np
scenes = "/tmp/plan_before_after_scenes.npz"
if not os.path.exists(scenes):
    from groundstation.evaluation import bench_planners as bp
    x = np.load("groundstation/examples/x_junction.npz")["grids"]
    real, syn = bp.generated_grids("real", 4, 0, 128, 128, 0.05), bp.generated_grids("synthetic", 4, 0, 128, 128, 0.05)
    np.savez(scenes, grids=np.concatenate([x, real, syn]))
variants = {"before": (os.environ.get("BASE_TREE", "/tmp/base"), "fp32"), "after, fp32": (".", "fp32"), "after, int8 (default)": (".", "int8")}
rounds, reps = int(sys.argv[1]), int(sys.argv[2])
acc: dict[str, dict[str, list[float]]] = {v: {} for v in variants}
load = [os.getloadavg()[0]]
for _ in range(rounds):
    for name, (root, precision) in variants.items():
        env = dict(os.environ, PYTHONPATH=os.path.abspath(root))
        run = subprocess.run([sys.executable, os.path.abspath("docs/experiments/scripts/plan_worker.py"), scenes, precision, str(reps)], env=env, cwd=root, capture_output=True, text=True, check=True)
        for k, ts in json.loads(run.stdout.strip().splitlines()[-1]).items():
            acc[name].setdefault(k, []).extend(ts)
        load.append(os.getloadavg()[0])
print(f"load average (1 min) during the run: {min(load):.1f} - {max(load):.1f}")
print("| variant | k = 1 | k = 4 | k = 8 | t(8) / t(1) |")
print("|---|---:|---:|---:|---:|")
for name, d in acc.items():
    m = {k: float(np.median(v)) * 1e3 for k, v in d.items()}
    print(f"| {name} | {m['1']:.1f} | {m['4']:.1f} | {m['8']:.1f} | {m['8'] / m['1']:.2f} |")
