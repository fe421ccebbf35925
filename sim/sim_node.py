"""`forkpath sim`: worlds, simulated depth camera and VIO, RealSense recordings.

    forkpath sim record --out DIR [--world KIND|FILE] [--seed N] [--route left,straight] [--duration S] [--path CSV]
    forkpath sim run [--world KIND|FILE] [--duration S] [--record DIR]   closed loop over Zenoh
    forkpath sim worlds list | generate KIND --out FILE | show WORLD --png FILE

`run` subscribes to the mock autopilot's true state (`sim/state`) and publishes depth frames on
`sim/depth` at camera.fps and noisy VIO poses on `pose` at sim.vio_hz. Their stamps are the true
state's stamp plus the time since it arrived, so both share the autopilot's clock. With
`--record DIR` the flight (flown interactively, e.g. from QGroundControl or the demo) is also written
as a recording folder like `record`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args, parse_route
from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import POSE, SIM_DEPTH, SIM_STATE, DepthFrame, Header, VehicleState
from sim.world import World, WorldError, load_world, save_world, world_from_pgm
from sim.world_gen import KINDS, generate_world

log = logging.getLogger("forkpath.sim")
WORLDS_DIR = Path(__file__).parent / "worlds"


# --------------------------------------------------------------------------- worlds


def resolve_world(spec: str, seed: int = 0, route: Sequence[str] | None = None, pgm_resolution_m: float = 0.05,
                  flight_height_m: float = 1.0) -> World:
    """A world from a kind name (generated with `seed`), a shipped example name, or a .yaml/.json/.pgm file."""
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
    raise UserError(f"world {spec!r} is neither a kind ({', '.join(KINDS)}), a shipped world "
                    f"({', '.join(shipped)}) nor a .yaml/.json/.pgm file")


def plot_world(world: World, png: str | Path, height_m: float = 1.0, resolution_m: float = 0.05) -> None:
    """Top view of the occupancy slice at `height_m` with start, centre-line and junctions, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, (on, oe) = world.occupancy(height_m, resolution_m)
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.imshow(grid, origin="lower", cmap="gray_r", interpolation="nearest",
              extent=(oe, oe + grid.shape[1] * resolution_m, on, on + grid.shape[0] * resolution_m))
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


# --------------------------------------------------------------------------- closed loop


class ClosedLoop:
    """Depth and VIO from the latest true state; `stop()` ends both loops. Counters in `counts`."""

    def __init__(self, cfg: Config, world: World, transport: Any, record_dir: str | Path | None = None) -> None:
        from sim.depth_camera import DepthCamera
        from sim.recording import check_output_dir
        from sim.vio import VioNoise, VioSimulator

        self.cfg = cfg
        self.world = world
        self.record_dir = check_output_dir(record_dir) if record_dir is not None else None
        self._frames: queue.Queue[tuple[int, np.ndarray] | None] = queue.Queue()
        self._poses: list[tuple[int, PoseNED, PoseNED]] = []  # stamp, truth, VIO estimate
        self.transport = transport
        self.camera = DepthCamera(world, cfg.camera, body_from_camera(cfg.camera.pitch_rad),
                                  nthreads=cfg.sim.render_threads)
        s = cfg.sim
        self.vio = VioSimulator(VioNoise(s.vio_noise_m, s.vio_noise_rad, s.vio_drift_m_per_sqrt_s,
                                         s.vio_drift_rad_per_sqrt_s), np.random.default_rng([s.seed, 2]))
        self.rng = np.random.default_rng([s.seed, 1])
        self.counts = {"states": 0, "depth": 0, "pose": 0, "late_depth": 0}
        self._latest: tuple[VehicleState, float] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._last_stamp = {"depth": -1, "pose": -1}

    def on_state(self, msg: VehicleState) -> None:
        with self._lock:
            self._latest = (msg, time.monotonic())
            self.counts["states"] += 1

    def _now(self, topic: str) -> tuple[PoseNED, np.ndarray, int] | None:
        """Truth extrapolated to now with its velocity, and its stamp in the autopilot's clock."""
        with self._lock:
            latest = self._latest
        if latest is None:
            return None
        msg, arrival = latest
        dt = time.monotonic() - arrival
        stamp = max(msg.header.stamp_ns + int(dt * 1e9), self._last_stamp[topic] + 1)
        self._last_stamp[topic] = stamp
        p = msg.position_ned_m + msg.velocity_ned_m_s * dt
        q = msg.q_wxyz / np.linalg.norm(msg.q_wxyz)
        pose = PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
        return pose, msg.velocity_ned_m_s, stamp

    def _loop(self, rate_hz: float, step: Any, name: str) -> None:
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                step()
            except Exception:  # keep simulating; a failure is logged, not fatal
                log.exception("sim %s step failed", name)
            next_t += period
            now = time.monotonic()
            if next_t < now:  # fell behind (slow render): skip missed ticks instead of bursting
                if name == "depth":
                    self.counts["late_depth"] += 1
                next_t = now
            self._stop.wait(next_t - now)

    def _depth_step(self) -> None:
        state = self._now("depth")
        if state is None:
            return
        pose, _vel, stamp = state
        depth = self.camera.render(pose, self.rng if self.cfg.camera.noise else None)
        k = self.camera.intrinsics
        msg = DepthFrame(Header(self.cfg.transport.drone_id, self.counts["depth"], stamp), depth,
                         k.fx_px, k.fy_px, k.cx_px, k.cy_px, k.depth_scale_m)
        self.transport.publish(SIM_DEPTH, msg)
        self.counts["depth"] += 1
        if self.record_dir is not None:
            self._frames.put((stamp, depth))

    def _pose_step(self) -> None:
        state = self._now("pose")
        if state is None:
            return
        pose, vel, stamp = state
        est = self.vio.measure(pose, stamp)
        msg = VehicleState(Header(self.cfg.transport.drone_id, self.counts["pose"], stamp), est.position,
                           np.asarray(vel, dtype=np.float64), np.asarray(est.q_wxyz))
        self.transport.publish(POSE, msg)
        self.counts["pose"] += 1
        if self.record_dir is not None:
            self._poses.append((stamp, pose, est))

    def run(self, duration_s: float | None = None) -> dict[str, int]:
        """Subscribe and simulate until `stop()` or `duration_s`; returns the counters."""
        if not 1.0 <= self.cfg.sim.vio_hz <= 1000.0 or not 1 <= self.cfg.camera.fps <= 120:
            raise UserError("sim.vio_hz must be in 1..1000 and camera.fps in 1..120")
        self.transport.subscribe(SIM_STATE, self.on_state)
        writer = self._start_writer() if self.record_dir is not None else None
        threads = [threading.Thread(target=self._loop, args=(float(self.cfg.camera.fps), self._depth_step, "depth"),
                                    daemon=True, name="sim-depth"),
                   threading.Thread(target=self._loop, args=(self.cfg.sim.vio_hz, self._pose_step, "pose"),
                                    daemon=True, name="sim-vio")]
        for t in threads:
            t.start()
        try:
            self._stop.wait(duration_s)
        finally:  # Ctrl-C too: stop the loops and close the recording so no data is lost
            self._stop.set()
            for t in threads:
                t.join(timeout=10.0)
            if writer is not None:
                self._finish_recording(writer)
        return dict(self.counts)

    def _start_writer(self) -> threading.Thread:
        """Depth frames go to the RealSense recorder as they are made (an interactive flight's log)."""
        from common.realsense import write_recording

        assert self.record_dir is not None
        self.record_dir.mkdir(parents=True, exist_ok=True)

        def frames() -> Any:
            while (item := self._frames.get()) is not None:
                yield item

        def write() -> None:
            assert self.record_dir is not None
            self.counts["recorded"] = write_recording(self.record_dir / "depth.db3", frames(),
                                                      self.camera.intrinsics, fps=self.cfg.camera.fps)

        writer = threading.Thread(target=write, daemon=True, name="sim-recorder")
        writer.start()
        return writer

    def _finish_recording(self, writer: threading.Thread) -> None:
        from sim.recording import write_poses

        assert self.record_dir is not None
        self._frames.put(None)
        writer.join(timeout=60.0)
        if self._poses:
            write_poses(self.record_dir, [p[0] for p in self._poses], [p[1] for p in self._poses],
                        [p[2] for p in self._poses])
        save_world(self.world, self.record_dir / "world.yaml")
        meta = {"depth": "depth.db3", "vio": "vio.tum", "truth": "truth.tum", "world": "world.yaml",
                "frames": self.counts.get("recorded", 0), "poses": len(self._poses), "source": "closed loop",
                "intrinsics": dataclasses.asdict(self.camera.intrinsics),
                "body_from_camera": self.camera.body_from_camera.tolist(),
                "camera": dataclasses.asdict(self.cfg.camera), "sim": dataclasses.asdict(self.cfg.sim)}
        (self.record_dir / "meta.json").write_text(json.dumps(meta, indent=2))

    def stop(self) -> None:
        self._stop.set()


def cmd_run(args: argparse.Namespace, cfg: Config) -> int:
    from common.transport import Transport
    from sim.depth_camera import CameraError
    from sim.recording import RecordError
    from sim.vio import VioError

    world = _world_from_args(args, cfg)
    with Transport(cfg.transport) as transport:
        try:
            loop = ClosedLoop(cfg, world, transport, record_dir=args.record)
        except (CameraError, VioError, RecordError) as exc:
            raise UserError(str(exc)) from None
        log.info("simulating %s: depth %dx%d at %d Hz on sim/depth, VIO at %.0f Hz on pose",
                 world.name, cfg.camera.width_px, cfg.camera.height_px, cfg.camera.fps, cfg.sim.vio_hz)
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
    png = args.png or f"{world.name}.png"
    plot_world(world, png, args.height if args.height is not None else cfg.map.flight_height_m)
    print(f"{world.name} ({world.kind}): {len(world.boxes)} boxes, {len(world.junctions)} junctions, "
          f"route {world.route}, start ({world.start.north_m:.2f}, {world.start.east_m:.2f}) -> {png}")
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
    run.add_argument("--record", default=None, metavar="DIR",
                     help="also record the flight (depth.db3 + vio.tum + truth.tum + world.yaml) into DIR")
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
