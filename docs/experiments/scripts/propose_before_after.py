# before (base commit, torch) vs after (torch, openvino), interleaved rounds in one run
import json, subprocess, sys, numpy as np, os
variants = {"before (749bd4b, torch)": (os.environ.get("BASE_TREE", "/tmp/base"), "torch"), "after, torch": (".", "torch"), "after, openvino": (".", "openvino")}
rounds, reps = int(sys.argv[1]), int(sys.argv[2])
acc = {v: {} for v in variants}
for r in range(rounds):
    for name, (root, be) in variants.items():
        env = dict(os.environ, PYTHONPATH=root)
        res = json.loads(subprocess.run([sys.executable, "docs/experiments/scripts/propose_worker.py", be, str(reps)], env=env, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])
        for m, ts in res.items(): acc[name].setdefault(m, []).extend(ts)
print("load", os.getloadavg())
print("| variant | tsnet | checked | geodesic |")
for name, d in acc.items():
    print(f"| {name} | " + " | ".join(f"{np.median(d[m])*1e3:.1f}" for m in ("tsnet","checked","geodesic")) + " |")
