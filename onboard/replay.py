"""`forkpath replay LOG [--poses FILE]`: the dry run of the mapper (and planner) over a recorded log.

Reads a RealSense recording frame by frame (playback, not real time: no frame is ever dropped for
speed) and a TUM trajectory, maps every frame with a pose close enough, and writes to `--out`:

- maps/NNNNNN.npz: grid (4, rows, cols) uint8, window pose, stamp of the depth frame;
- proposals/NNNNNN.npz: waypoints (grid and NED), scores, chosen, for the maps that got an answer;
- pictures/NNNNNN.png every `--every` frames (the ego window, track and chosen proposal);
- summary.json: counts of frames read, mapped, dropped (and why), proposals, timing.

Maps go out on Zenoh (`map`, stamped when sent so a ground station does not drop them as stale;
the log stamp is kept in the npz) and proposals are collected from `proposals` when a ground
station answers. `--local` plans in-process with groundstation.flight.planner.Planner instead. The
inputs are only ever read: an output folder that holds an input is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args
from common.config import Config
from common.frames import body_from_camera
from common.messages import MAP, PROPOSALS, STATUS, GridChannel, Header, LocalMap, Proposals
from common.net import free_port
from common.processes import Child, start_node, stop_nodes
from onboard.depth_sources import DepthSource, DepthSourceError, PlaybackDepthSource
from onboard.mapper import Mapper, MapperError
from onboard.pose_buffer import PoseBuffer
from onboard.pose_sources import PoseSourceError, TumPoseSource

if TYPE_CHECKING:
    from common.transport import Transport

log = logging.getLogger("forkpath.replay")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log", metavar="LOG", help="recording folder (`forkpath sim record`) or RealSense .db3/.bag file"
    )
    parser.add_argument(
        "--poses",
        metavar="FILE",
        help="TUM trajectory; default vio.tum next to the recording, else LOG with the suffix .tum",
    )
    parser.add_argument("--out", metavar="DIR", help="output folder; default replay-<LOG name> here")
    parser.add_argument(
        "--local",
        action="store_true",
        help="start a ground station on loopback and plan every map with it (TPNet + TSNet)",
    )
    parser.add_argument(
        "--every", type=int, default=10, metavar="N", help="write a picture every N mapped frames (0 = none)"
    )
    parser.add_argument("--no-send", action="store_true", help="do not open Zenoh: map only")
    parser.add_argument("--rate-hz", type=float, default=0.0, help="pace the maps sent (0 = as fast as mapped)")
    parser.add_argument("--wait-s", type=float, default=1.0, help="after the last map, wait this long for proposals")
    parser.add_argument(
        "--connect-s",
        type=float,
        default=3.0,
        help="wait this long for a ground station's status before mapping (0 = do not wait)",
    )
    add_config_arguments(parser)


@dataclass
class ReplayResult:
    out_dir: Path
    counters: Counter[str] = field(default_factory=Counter)
    map_ms: list[float] = field(default_factory=list)
    proposals: int = 0

    def summary(self) -> dict[str, Any]:
        ms = np.asarray(self.map_ms) if self.map_ms else np.zeros(1)
        return {
            "counters": dict(sorted(self.counters.items())),
            "proposals_written": self.proposals,
            "map_ms_median": float(np.median(ms)),
            "map_ms_p95": float(np.percentile(ms, 95)),
        }


def _check_out_dir(out: Path, inputs: list[Path]) -> None:
    """Refuse an output folder that is, holds, or lies inside the folder of an input."""
    out_r = out.resolve()
    for p in inputs:
        p_r, folder = p.resolve(), p.resolve().parent
        if out_r == p_r or out_r in p_r.parents or out_r == folder or folder in out_r.parents:
            raise UserError(
                f"output folder {out} is in or around the input {p}; replay never writes next to its "
                "inputs (choose another --out)"
            )
    if out_r.exists() and not out_r.is_dir():
        raise UserError(f"output path {out} exists and is not a folder")


LOCAL_START_S = 90.0  # the ground station imports torch and loads its weights before it answers
LOCAL_ANSWER_S = 30.0  # longest wait for the proposals of one map before going on without them


def start_local_groundstation(args: argparse.Namespace, cfg: Config, out_dir: Path) -> tuple[Transport, Child]:
    """A ground station of this config as a child process, connected to a session of ours on a free loopback
    port; returns once its first status arrives (or raises UserError with the end of its log)."""
    from common.transport import Transport

    port = free_port()
    transport = Transport(
        dataclasses.replace(cfg.transport, listen=[f"tcp/127.0.0.1:{port}"], connect=[], config_file="", mode="peer")
    )
    seen = transport.latest(STATUS, drone_id="groundstation")
    argv = ["groundstation", *(["--config", args.config] if args.config else [])]
    for o in [
        *args.overrides,
        "transport.listen=[]",
        f'transport.connect=["tcp/127.0.0.1:{port}"]',
        'transport.config_file=""',
        'transport.mode="peer"',
    ]:
        argv += ["--set", o]
    out_dir.mkdir(parents=True, exist_ok=True)
    child = start_node("groundstation", argv, out_dir / "groundstation.log")
    deadline = time.monotonic() + LOCAL_START_S
    while not seen.take(0.2):
        if not child.alive() or time.monotonic() > deadline:
            stop_nodes([child])
            transport.close()
            why = child.log_tail(1) or "no output"
            raise UserError(f"--local: the ground station did not start ({why}; log {child.log_path})")
    return transport, child


def save_map(path: Path, m: LocalMap, log_stamp_ns: int) -> None:
    np.savez_compressed(
        path,
        grid=m.grid,
        resolution_m=m.resolution_m,
        window_north_m=m.window_north_m,
        window_east_m=m.window_east_m,
        window_yaw_rad=m.window_yaw_rad,
        flight_down_m=m.flight_down_m,
        stamp_ns=log_stamp_ns,
        seq=m.header.seq,
    )


def save_proposals(path: Path, p: Proposals) -> None:
    np.savez_compressed(
        path,
        waypoints_rc=p.waypoints_rc,
        waypoints_ne=p.waypoints_ne,
        scores=p.scores,
        chosen=p.chosen,
        map_seq=p.map_seq,
        inference_ms=p.inference_ms,
    )


def save_picture(path: Path, m: LocalMap, p: Proposals | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = m.grid
    rgb = np.full(g.shape[1:] + (3,), 0.55)  # unknown grey
    rgb[g[GridChannel.FREE] == 1] = (1.0, 1.0, 1.0)
    rgb[g[GridChannel.OCCUPIED] == 1] = (0.0, 0.0, 0.0)
    rgb[g[GridChannel.TRACK] == 1] = (0.2, 0.5, 1.0)
    fig, ax = plt.subplots(figsize=(4, 4), dpi=100)
    ax.imshow(rgb, origin="upper", extent=(0, g.shape[2], g.shape[1], 0))
    if p is not None:
        for k, wp in enumerate(p.waypoints_rc):
            ax.plot(wp[:, 1], wp[:, 0], lw=2.5 if k == p.chosen else 1.0)
    ax.plot(g.shape[2] / 2, g.shape[1] / 2, "r^")
    ax.set_title(f"map {m.header.seq}", fontsize=8)
    ax.set_axis_off()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _wait_for_answer(answer: threading.Condition, answered: dict[int, Proposals], seq: int, timeout_s: float) -> bool:
    with answer:
        return answer.wait_for(lambda: seq in answered, timeout_s)


def replay(
    cfg: Config,
    source: DepthSource,
    poses: PoseBuffer,
    out_dir: Path,
    transport: Transport | None = None,
    every: int = 10,
    rate_hz: float = 0.0,
    wait_s: float = 1.0,
    b_from_c: np.ndarray | None = None,
    lockstep_s: float = 0.0,
) -> ReplayResult:
    """Map every frame of `source` with `poses`; write the results to out_dir (see module doc).

    lockstep_s > 0: after sending a map, wait up to this long for the proposals answering it."""
    for sub in ("maps", "proposals", "pictures"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    result = ReplayResult(out_dir)
    c = result.counters
    mapper = Mapper(cfg.map, body_from_camera(cfg.camera.pitch_rad) if b_from_c is None else b_from_c)
    maps: dict[int, LocalMap] = {}
    answered: dict[int, Proposals] = {}
    answer = threading.Condition()

    def on_proposals(msg: Proposals) -> None:
        with answer:
            answered[msg.map_seq] = msg
            answer.notify_all()

    if transport is not None:
        transport.subscribe(PROPOSALS, on_proposals)
    expected = (cfg.camera.height_px, cfg.camera.width_px)
    seq = 0
    last_send = 0.0
    last_stamp_ns = -1
    for sample in source:  # the source counts frames_read (and recording errors)
        if sample.depth.shape != expected or sample.depth.dtype != np.uint16:
            c["frames_wrong_size"] += 1
            continue
        if sample.stamp_ns <= last_stamp_ns:
            c["frames_backwards"] += 1
            continue
        last_stamp_ns = sample.stamp_ns
        pose = poses.pose_at(sample.stamp_ns)
        if pose is None:
            c["frames_no_pose"] += 1
            continue
        t0 = time.perf_counter()
        try:
            stats = mapper.integrate(sample.depth, sample.intrinsics, pose)
        except MapperError as exc:
            c["frames_rejected"] += 1
            log.debug("frame %d rejected: %s", c["frames_read"], exc)
            continue
        result.map_ms.append((time.perf_counter() - t0) * 1e3)
        if not stats.used:
            c["frames_empty"] += 1
            continue
        c["frames_mapped"] += 1
        seq += 1
        m = mapper.local_map(pose, Header(cfg.transport.drone_id, seq, time.time_ns()))
        save_map(out_dir / "maps" / f"{seq:06d}.npz", m, sample.stamp_ns)
        maps[seq] = m
        if transport is not None:
            if rate_hz > 0:
                time.sleep(max(0.0, last_send + 1.0 / rate_hz - time.monotonic()))
            last_send = time.monotonic()
            transport.publish(MAP, m)
            c["maps_sent"] += 1
            if lockstep_s > 0:
                if not _wait_for_answer(answer, answered, seq, lockstep_s):
                    c["maps_unanswered"] += 1
        if every > 0 and seq % every == 0:
            save_picture(out_dir / "pictures" / f"{seq:06d}.png", m, answered.get(seq))
    if transport is not None and maps:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and max(maps) not in answered:
            time.sleep(0.05)
    for map_seq, p in sorted(answered.items()):
        if map_seq in maps:
            save_proposals(out_dir / "proposals" / f"{map_seq:06d}.npz", p)
            result.proposals += 1
    c.update({k: v for k, v in source.counters.items() if v})
    c.update({k: v for k, v in poses.counters.items() if v})
    return result


def resolve_inputs(log_arg: str, poses_arg: str | None) -> tuple[Path, Path, Path | None]:
    """(recording, TUM poses, meta.json or None) from LOG (a recording folder or file) and --poses.

    A folder from `forkpath sim record` holds depth.db3, vio.tum and meta.json; next to a bare
    recording file the poses default to vio.tum in the same folder, else the file's name with .tum.
    """
    log_path = Path(log_arg)
    folder = log_path if log_path.is_dir() else log_path.parent
    if log_path.is_dir():
        log_path = log_path / "depth.db3"
    if not log_path.is_file():
        raise UserError(f"recording not found: {log_path}")
    if poses_arg:
        poses_path = Path(poses_arg)
    else:
        poses_path = folder / "vio.tum" if (folder / "vio.tum").is_file() else log_path.with_suffix(".tum")
    if not poses_path.is_file():
        raise UserError(f"pose file not found: {poses_path} (give one with --poses)")
    meta = folder / "meta.json"
    return log_path, poses_path, meta if meta.is_file() else None


def camera_extrinsics(cfg: Config, meta_path: Path | None) -> np.ndarray:
    """body_from_camera of the recording (meta.json) or, without one, from camera.pitch_rad."""
    if meta_path is None:
        return body_from_camera(cfg.camera.pitch_rad)
    try:
        value = np.asarray(json.loads(meta_path.read_text())["body_from_camera"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{meta_path}: no usable body_from_camera ({exc})") from None
    if value.shape != (4, 4) or not np.all(np.isfinite(value)):
        raise UserError(f"{meta_path}: body_from_camera must be a finite 4x4 matrix")
    return value


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    log_path, poses_path, meta_path = resolve_inputs(args.log, args.poses)
    out_dir = (
        Path(args.out)
        if args.out
        else Path(f"replay-{log_path.parent.name if log_path.name == 'depth.db3' else log_path.stem}")
    )
    if args.every < 0:
        raise UserError("--every must be 0 or more")
    inputs = [log_path, poses_path] + ([meta_path] if meta_path else [])
    _check_out_dir(out_dir, inputs)
    b_from_c = camera_extrinsics(cfg, meta_path)
    try:
        tum = TumPoseSource(poses_path)
        source = PlaybackDepthSource(log_path, cfg.camera.filters)
    except (PoseSourceError, DepthSourceError) as exc:
        raise UserError(str(exc)) from None
    buffer = PoseBuffer.from_config(cfg.map)
    tum.start(buffer.add)
    transport = None
    groundstation: Child | None = None
    groundstation_seen = False
    if args.local:
        transport, groundstation = start_local_groundstation(args, cfg, out_dir)
        groundstation_seen = True
    elif not args.no_send:
        from common.transport import Transport

        transport = Transport(cfg.transport)
        # the ground station publishes its status twice a second: once one arrives, the routes are up
        # and no map is lost to a session still connecting
        seen = transport.latest(STATUS, drone_id="groundstation")
        groundstation_seen = args.connect_s > 0 and bool(seen.take(args.connect_s))
        if not groundstation_seen:
            log.warning(
                "no ground station answered within %.1f s: maps are sent anyway, proposals may not come", args.connect_s
            )
    t0 = time.monotonic()
    try:
        result = replay(
            cfg,
            source,
            buffer,
            out_dir,
            transport,
            args.every,
            args.rate_hz,
            args.wait_s,
            b_from_c,
            lockstep_s=LOCAL_ANSWER_S if args.local else 0.0,
        )
    finally:
        source.close()
        if transport is not None:
            transport.close()
        if groundstation is not None:
            stop_nodes([groundstation])
    summary = {
        "log": str(log_path),
        "poses": str(poses_path),
        "mode": "local" if args.local else ("zenoh" if transport else "map-only"),
        "groundstation_seen": groundstation_seen,
        "wall_s": round(time.monotonic() - t0, 3),
        **result.summary(),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    counters = result.counters
    print(
        f"replay: {counters['frames_mapped']} of {counters['frames_read']} frames mapped, "
        f"{result.proposals} proposals, median {summary['map_ms_median']:.1f} ms/frame -> {out_dir}"
    )
    if counters["frames_read"] == 0:
        raise UserError(f"{log_path}: no frame could be read")
    return 0
