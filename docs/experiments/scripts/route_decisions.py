# every route decision of lockstep flights of the tree on PYTHONPATH, as JSON lines: where it was taken (distance
# from the start and from the nearest junction of the world), the unknown share of the space within 1 m of the
# drone that it can reach without crossing an occupied cell, and per side way (valid, >= 1.2 m, left or right of
# the desired heading) its length and the share of its points beyond 0.3 m within 0.2 m of an unknown cell
# (groundstation/flight/phantoms.py); a last line per flight with its junctions as judged. The measurements of
# flight-benchmark-2026-12-24.md's phantoms:
#   PYTHONPATH=$PWD python docs/experiments/scripts/route_decisions.py 0.15 maze-10 pgm-13 corridor_T-7
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy import ndimage

from common.config import load_config
from common.frames import turn_class, wrap_angle_rad
from common.messages import GridChannel
from groundstation.evaluation import lockstep
from groundstation.evaluation.bench_flights import make_world
from groundstation.flight import phantoms, policy
from sim.demo import DEMO_DEFAULTS

REAL_MAPS = Path(__file__).resolve().parents[4] / "shared" / "data" / "real-maps"


def unseen_share(m, radius_m=1.0):
    g, res = m.grid, m.resolution_m
    rows, cols = g.shape[1:]
    r, c = np.mgrid[0:rows, 0:cols]
    disc = np.hypot(r + 0.5 - rows / 2, c + 0.5 - cols / 2) * res <= radius_m
    labels, _ = ndimage.label(disc & (g[GridChannel.OCCUPIED] == 0))
    own = labels == labels[rows // 2, cols // 2]
    return round(float(g[GridChannel.UNKNOWN][own].astype(bool).mean()), 3)


def main() -> None:
    latency_s, names = float(sys.argv[1]), sys.argv[2:]
    cfg = load_config(None, list(DEMO_DEFAULTS))
    choose = lockstep.choose
    for name in names:
        kind, seed = name.rsplit("-", 1)
        world = make_world(kind, int(seed), Path(tempfile.mkdtemp()), REAL_MAPS)
        start = np.array([world.start.north_m, world.start.east_m])
        junctions = np.array([[j.north_m, j.east_m] for j in world.junctions]).reshape(-1, 2)

        def logged(state, m, wrc, wne, scores, params, valid, clearance, name=name, start=start, junctions=junctions):
            before = len(state.decisions)
            heading = m.window_yaw_rad if state.desired_yaw_rad is None else state.desired_yaw_rad
            origin = np.array([m.window_north_m, m.window_east_m])
            bearings, lengths = policy._endpoint_bearings(wne, origin)
            classes = [turn_class(float(wrap_angle_rad(b - heading))) for b in bearings]
            near = phantoms.near_unknown(m)  # once per map, for every side way
            sides = [
                (i, classes[i], round(float(lengths[i]), 2), round(phantoms.edge_share(m, wne[i], near), 2))
                for i in range(len(wne))
                if valid[i] and lengths[i] >= 1.2 and classes[i] in ("left", "right")
            ]
            chosen = choose(state, m, wrc, wne, scores, params, valid, clearance)
            if len(state.decisions) > before:
                to_junction = np.linalg.norm(junctions - origin, axis=1).min() if len(junctions) else math.nan
                record = {
                    "name": name,
                    "t_s": round(m.header.stamp_ns * 1e-9, 2),
                    "choice": state.decisions[-1].choice,
                    "from_start_m": round(float(np.linalg.norm(origin - start)), 2),
                    "to_junction_m": round(float(to_junction), 2),
                    "unseen_1m": unseen_share(m),
                    "side_ways": sides,
                }
                print(json.dumps(record), flush=True)
            return chosen

        lockstep.choose = logged
        report = lockstep.fly(world, cfg, latency_s, 150.0, None)
        judged = [(j["asked"], j["taken"]) for j in report["junctions"]]
        print(json.dumps({"name": name, "completed": bool(report["mission_completed"]), "junctions": judged}))


if __name__ == "__main__":
    main()
