import json, os, sys, time, subprocess
import numpy as np, torch
from groundstation.flight.planner import Planner
g = np.load("./groundstation/examples/x_junction.npz")["grids"]
x = g.astype(np.float32)
conf = {}
for be in ("openvino", "torch"):
    for th in (1, 2):
        conf[(be, th)] = Planner(waypoints="geodesic", backend=be, threads=th)
def run(be, th, reps):
    torch.set_num_threads(th)
    p = conf[(be, th)]
    for _ in range(3): p.propose(g)
    a, b = [], []
    for _ in range(reps):
        t = time.perf_counter(); p.backend.tpnet(x); a.append(time.perf_counter() - t)
        t = time.perf_counter(); p.propose(g); b.append(time.perf_counter() - t)
    return a, b
res = {}
for load in ("as is", "+2 busy processes"):
    spin = []
    if load != "as is":
        spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
        time.sleep(1)
    try:
        for rnd in range(3):
            for key in conf:
                a, b = run(*key, 15)
                r = res.setdefault((load,) + key, ([], []))
                r[0].extend(a); r[1].extend(b)
    finally:
        for p in spin: p.kill(); p.wait()
print("load avg", os.getloadavg())
print("| load | backend | threads | TPNet median / p95 ms | propose (geodesic) median / p95 ms |")
for (load, be, th), (a, b) in res.items():
    print(f"| {load} | {be} | {th} | {np.median(a)*1e3:.1f} / {np.percentile(a,95)*1e3:.1f} | {np.median(b)*1e3:.1f} / {np.percentile(b,95)*1e3:.1f} |")
