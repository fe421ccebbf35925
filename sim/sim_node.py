"""`forkpath sim`: worlds, simulated depth camera and VIO, RealSense recordings.

    forkpath sim record --out DIR [--world KIND|FILE] [--seed N] [--route left,straight] [--duration S] [--path CSV]
    forkpath sim run [--world KIND|FILE] [--duration S] [--record DIR]   closed loop over Zenoh
    forkpath sim worlds list | generate KIND --out FILE | show WORLD --png FILE

`run` is the closed loop of `sim.closed_loop` over Zenoh: the mock autopilot's true state in, depth and
VIO out. With `--record DIR` the flight (flown interactively, e.g. from QGroundControl or the demo) is
also written as a recording folder like `record`'s.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args, parse_route
from common.config import Config
from sim.world import World, WorldError, load_world, save_world, world_from_pgm
from sim.world_gen import KINDS, generate_world

log = logging.getLogger("forkpath.sim")
WORLDS_DIR = Path(__file__).parent / "worlds"


# --------------------------------------------------------------------------- worlds


def resolve_world(
    spec: str,
    seed: int = 0,
    route: Sequence[str] | None = None,
    pgm_resolution_m: float = 0.05,
    flight_height_m: float = 1.0,
) -> World:
    """A world from a kind name (generated with `seed`), a shipped example name, or a .yaml/.json/.pgm file (a
    .yaml may also be a ROS map_server map's, `sim.world.load_world`)."""
    try:
        if spec in KINDS:
            return generate_world(spec, seed, route=route or None, flight_height_m=flight_height_m)
        path = Path(spec)
        if not path.exists() and (WORLDS_DIR / f"{spec}.yaml").is_file():
            path = WORLDS_DIR / f"{spec}.yaml"
        if path.suffix.lower() == ".pgm":
            return world_from_pgm(path, pgm_resolution_m, flight_height_m=flight_height_m)
        if path.suffix.lower() in (".yaml", ".yml", ".json"):
            return load_world(path)
    except WorldError as exc:
        raise UserError(str(exc)) from None
    shipped = sorted(p.stem for p in WORLDS_DIR.glob("*.yaml"))
    raise UserError(
        f"world {spec!r} is neither a kind ({', '.join(KINDS)}), a shipped world "
        f"({', '.join(shipped)}) nor a .yaml/.json/.pgm file"
    )


def plot_world(world: World, png: str | Path, height_m: float = 1.0, resolution_m: float = 0.05) -> None:
    """Top view of the occupancy slice at `height_m` with start, centre-line and junctions, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, (on, oe) = world.occupancy(height_m, resolution_m)
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.imshow(
        grid,
        origin="lower",
        cmap="gray_r",
        interpolation="nearest",
        extent=(oe, oe + grid.shape[1] * resolution_m, on, on + grid.shape[0] * resolution_m),
    )
    if len(world.centerline_ne):
        ax.plot(world.centerline_ne[:, 1], world.centerline_ne[:, 0], "r.-", label="route centre-line")
    for j in world.junctions:
        ax.plot(j.east_m, j.north_m, "bo")
        ax.annotate(f"{'/'.join(j.exits)} -> {j.choice}", (j.east_m, j.north_m), color="blue", fontsize=8)
    ax.plot(world.start.east_m, world.start.north_m, "g^", markersize=10, label="start")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{world.name} ({world.kind}) at {height_m:.2f} m, route {world.route}")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def _world_from_args(args: argparse.Namespace, cfg: Config) -> World:
    spec = args.world or cfg.sim.world
    seed = cfg.sim.world_seed if args.seed is None else args.seed
    route = parse_route(args.route) or parse_route(",".join(cfg.sim.route))
    return resolve_world(spec, seed, route, cfg.sim.pgm_resolution_m, cfg.map.flight_height_m)


# --------------------------------------------------------------------------- record


def _read_path_csv(path: str) -> np.ndarray:
    try:
        pts = np.loadtxt(path, delimiter=",", ndmin=2, comments="#")
    except (OSError, ValueError) as exc:
        raise UserError(f"path file {path}: {exc}") from None
    if pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise UserError(f"path file {path}: expected at least two 'north,east' lines")
    return pts


def cmd_record(args: argparse.Namespace, cfg: Config) -> int:
    from sim.depth_camera import CameraError
    from sim.recording import RecordError, ScriptedPath, record_log

    world = _world_from_args(args, cfg)
    waypoints = _read_path_csv(args.path) if args.path else world.centerline_ne
    if len(waypoints) < 2:
        raise UserError(f"world {world.name} has no route centre-line; give a path with --path north,east CSV")
    try:
        path = ScriptedPath(waypoints, cfg.sim.speed_m_s, cfg.map.flight_height_m)
        meta = record_log(world, path, args.out, cfg.camera, cfg.sim, duration_s=args.duration, progress=True)
    except (RecordError, CameraError) as exc:
        raise UserError(str(exc)) from None
    print(f"wrote {meta['frames']} depth frames and {meta['poses']} poses ({meta['duration_s']:.1f} s) to {args.out}")
    return 0


def cmd_run(args: argparse.Namespace, cfg: Config) -> int:
    from common.transport import Transport
    from sim.closed_loop import ClosedLoop, ClosedLoopError
    from sim.depth_camera import CameraError
    from sim.recording import RecordError
    from sim.vio import VioError

    world = _world_from_args(args, cfg)
    with Transport(cfg.transport) as transport:
        try:
            loop = ClosedLoop(cfg, world, transport, record_dir=args.record)
        except (CameraError, VioError, RecordError, ClosedLoopError) as exc:
            raise UserError(str(exc)) from None
        log.info(
            "simulating %s: depth %dx%d at %d Hz on sim/depth, VIO at %.0f Hz on pose",
            world.name,
            cfg.camera.width_px,
            cfg.camera.height_px,
            cfg.camera.fps,
            cfg.sim.vio_hz,
        )
        try:
            counts = loop.run(args.duration)
        except KeyboardInterrupt:
            loop.stop()
            counts = loop.counts
    print(" ".join(f"{k}={v}" for k, v in counts.items()))
    return 0


# --------------------------------------------------------------------------- worlds verb


def cmd_worlds(args: argparse.Namespace, cfg: Config) -> int:
    if args.action == "list":
        print("kinds:   " + " ".join(KINDS))
        print("shipped: " + " ".join(sorted(p.stem for p in WORLDS_DIR.glob("*.yaml"))))
        return 0
    if not args.target:
        raise UserError(f"worlds {args.action} needs a world kind or file")
    args.world = args.target
    world = _world_from_args(args, cfg)
    if args.action == "generate":
        if not args.out:
            raise UserError("worlds generate needs --out FILE.yaml")
        if Path(args.out).exists():
            raise UserError(f"{args.out} exists; refusing to overwrite")
        save_world(world, args.out)
        print(f"wrote {world.name}: {len(world.boxes)} boxes, route {world.route} -> {args.out}")
        return 0
    # the default picture is named after the user's argument, never after the world file's contents
    png = args.png or f"{Path(args.target).stem}.png"
    plot_world(world, png, args.height if args.height is not None else cfg.map.flight_height_m)
    print(
        f"{world.name} ({world.kind}): {len(world.boxes)} boxes, {len(world.junctions)} junctions, "
        f"route {world.route}, start ({world.start.north_m:.2f}, {world.start.east_m:.2f}) -> {png}"
    )
    return 0


# --------------------------------------------------------------------------- CLI


def _world_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=None, help="seed of a generated world (default sim.world_seed)")
    p.add_argument("--route", default=None, help="junction choices for a generated world, e.g. left,straight")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB")
    rec = verbs.add_parser("record", help="fly a scripted path and write depth.db3 + vio.tum + truth.tum + world.yaml")
    rec.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    rec.add_argument("--world", default=None, help="kind, shipped world name, or .yaml/.json/.pgm (default sim.world)")
    rec.add_argument("--duration", type=float, default=None, help="seconds to record (default: the whole path)")
    rec.add_argument("--path", default=None, help="CSV of north,east waypoints (default: the world's centre-line)")
    run = verbs.add_parser("run", help="closed loop: sim/state in, sim/depth and pose out over Zenoh")
    run.add_argument("--world", default=None, help="kind, shipped world name, or .yaml/.json/.pgm (default sim.world)")
    run.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    run.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="also record the flight (depth.db3 + vio.tum + truth.tum + world.yaml) into DIR",
    )
    wor = verbs.add_parser("worlds", help="list kinds, generate a world file, or show a world as PNG")
    wor.add_argument("action", choices=["list", "generate", "show"])
    wor.add_argument("target", nargs="?", help="world kind, shipped world name or file")
    wor.add_argument("--out", default=None, help="generate: world file to write (.yaml or .json)")
    wor.add_argument("--png", default=None, help="show: image to write (default <name>.png)")
    wor.add_argument("--height", type=float, default=None, help="show: slice height above the floor")
    for p in (rec, run, wor):
        _world_args(p)
        add_config_arguments(p)


def run(args: argparse.Namespace) -> int:
    if not getattr(args, "verb", None):
        raise UserError("choose a verb: record, run or worlds (see forkpath sim --help)")
    cfg = config_from_args(args)
    return {"record": cmd_record, "run": cmd_run, "worlds": cmd_worlds}[args.verb](args, cfg)
