"""`forkpath bench link`: maps and plans over a lossy, slow link, per Zenoh transport (sim.link_faults).

    forkpath bench link [--loss 0.1] [--delay-ms 200] [--transports quic,tls,...] [--issue-table] [--out DIR]

Runs the clean link and the asked condition (or, with --issue-table, clean / 200 ms / 10 % + 200 ms /
30 % + 200 ms) for each transport and writes DIR/link/link.md and link.json: maps received, the age of the
maps the planner used (median / p95), plan age back on the drone, plans older than 1 s. Needs root.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from common.cli import UserError
from sim.link_faults import (
    CLEAN,
    ISSUE_CONDITIONS,
    TRANSPORTS,
    Condition,
    LinkBenchOptions,
    LinkUnavailable,
    results_table,
    run_link_bench,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("link (forkpath bench link)")
    group.add_argument("--loss", type=float, default=0.1, help="link: packet loss probability, each way (0.1)")
    group.add_argument("--delay-ms", type=float, default=200.0, help="link: one-way delay in ms (200)")
    group.add_argument(
        "--transports",
        default=",".join(TRANSPORTS),
        help=f"link: transports to compare ({','.join(TRANSPORTS)}; udp and tcp: plain references)",
    )
    group.add_argument("--window-s", type=float, default=15.0, help="link: seconds measured per condition (15)")
    group.add_argument(
        "--issue-table", action="store_true", help="link: clean, 200 ms, 10 %% + 200 ms and 30 %% + 200 ms"
    )


def simulated_maps(n: int = 60, seed: int = 3) -> np.ndarray:
    """(n, 4, rows, cols) grids: the onboard mapper over the simulated depth camera along the centre-line of
    the demo's world (the maps the drone sends on that flight)."""
    from common.config import Config
    from common.frames import PoseNED, body_from_camera
    from common.messages import Header
    from onboard.mapper import Mapper
    from sim.depth_camera import DepthCamera
    from sim.world_gen import generate_world

    cfg = Config()
    cfg.camera.width_px, cfg.camera.height_px = 424, 240  # the demo's stream
    world = generate_world(
        "maze", seed=seed, route=["left", "right"], width_range_m=(1.6, 2.4), segment_range_m=(5.5, 6.5)
    )
    cam = DepthCamera(world, cfg.camera, body_from_camera(cfg.camera.pitch_rad))
    mapper = Mapper(cfg.map, body_from_camera(cfg.camera.pitch_rad))
    line = world.centerline_ne
    seg = np.diff(line, axis=0)
    along = np.r_[0.0, np.cumsum(np.linalg.norm(seg, axis=1))]
    rng = np.random.default_rng(seed)
    grids = []
    for i, s in enumerate(np.linspace(0.0, along[-1], n)):
        k = min(int(np.searchsorted(along, s, side="right")) - 1, len(seg) - 1)
        ne = line[k] + (s - along[k]) / max(along[k + 1] - along[k], 1e-9) * seg[k]
        yaw = math.atan2(seg[k][1], seg[k][0])
        pose = PoseNED.from_yaw(float(ne[0]), float(ne[1]), -cfg.map.flight_height_m, yaw)
        mapper.integrate(cam.render(pose, rng), cam.intrinsics, pose)
        grids.append(mapper.local_map(pose, Header("drone1", i, 0)).grid)
    return np.stack(grids)


def options_from_args(args: argparse.Namespace) -> LinkBenchOptions:
    if not (0.0 <= args.loss < 1.0 and math.isfinite(args.loss)):
        raise UserError(f"--loss {args.loss}: expected a probability in [0, 1)")
    if not (0.0 <= args.delay_ms <= 10_000.0):
        raise UserError(f"--delay-ms {args.delay_ms}: expected 0 to 10000")
    if not (1.0 <= args.window_s <= 3600.0):
        raise UserError(f"--window-s {args.window_s}: expected 1 to 3600")
    transports = tuple(t.strip() for t in args.transports.split(",") if t.strip())
    bad = [t for t in transports if t not in TRANSPORTS]
    if bad or not transports:
        raise UserError(f"--transports {args.transports!r}: choose from {','.join(TRANSPORTS)}")
    asked = Condition(args.loss, args.delay_ms)
    conditions = ISSUE_CONDITIONS if args.issue_table else (CLEAN,) if asked == CLEAN else (CLEAN, asked)
    return LinkBenchOptions(conditions, transports, args.window_s, out=Path(args.out) / "link")


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    try:
        opts.out.mkdir(parents=True, exist_ok=True)
        maps_path = opts.out / "maps.npz"
        np.savez_compressed(maps_path, grids=simulated_maps())
        results = run_link_bench(opts, maps_path)
    except LinkUnavailable as exc:
        raise UserError(f"cannot build the test link: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot write {opts.out}: {exc}") from None
    print(results_table(results))
    print(f"wrote {opts.out / 'link.md'}, {opts.out / 'link.json'}")
    return 1 if any(r.error for r in results) else 0
