"""`forkpath replay LOG [--poses FILE]`: the dry run of the mapper (and planner) over a recorded log.

LOG is a `forkpath sim record` folder, a RealSense recording (`.db3` / `.bag`, played by pyrealsense2),
or a ROS bag (ROS 2 folder, `.db3`, `.mcap`, ROS 1 `.bag`: `sensor_msgs/Image` depth with its
`CameraInfo`, read by `rosbags`); which one is decided by content, not by suffix. Poses come from a
pose file (TUM, EuRoC csv, KITTI: `--pose-format`, `--pose-frame`) or from a pose topic of the bag.
Every frame brings its own resolution and intrinsics; the configured camera size is not a filter.

Frames are read one by one (playback, not real time: no frame is ever dropped for speed), every frame
with a pose close enough is mapped, and `--out` gets:

- maps/NNNNNN.npz: grid (4, rows, cols) uint8, window pose, stamp of the depth frame;
- proposals/NNNNNN.npz: waypoints (grid and NED), scores, chosen, for the maps that got an answer;
- pictures/NNNNNN.png every `--every` frames (the ego window, track and chosen proposal);
- mosaic.png / mosaic.npz: the whole run's occupancy in the world frame with the track;
- summary.json: counts of frames read, mapped, dropped (and why, with the setting that would change
  it), pose and frame rates, the mosaic's counters, timing.

Maps go out on Zenoh (`map`, stamped when sent so a ground station does not drop them as stale;
the log stamp is kept in the npz) and proposals are collected from `proposals` when a ground
station answers. `--local` starts a ground station as a child process on loopback and plans every
map with it. The inputs are only ever read: an output folder that holds an input is refused.

Exit status: 0 when at least one frame was mapped, even from a truncated or damaged recording (it replays
what it has; summary.json and a note say what was lost); 2 with the reason when no frame could be read or
none mapped; 130 (Ctrl-C) or 143 (SIGTERM) when a signal stopped it: the reading stops, and what was mapped
is written as usual, with `"interrupted": true` in summary.json; a `--local` ground station is stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.cli import Terminated, UserError, add_config_arguments, config_from_args, signals_deferred
from common.config import Config
from common.frames import POSE_FRAMES, body_from_camera
from common.messages import MAP, PROPOSALS, STATUS, GridChannel, Header, LocalMap, Proposals
from common.net import free_port
from common.pose_files import POSE_FORMATS
from common.processes import Child, start_node, stop_nodes
from onboard.depth_sources import BagDepthSource, DepthSource, DepthSourceError, PlaybackDepthSource, frame_fits
from onboard.map_report import Mosaic
from onboard.mapper import Mapper, MapperError
from onboard.pose_buffer import PoseBuffer, diagnose
from onboard.pose_sources import BagPoseSource, FilePoseSource, PoseSource, PoseSourceError

if TYPE_CHECKING:
    from common.rosbags_io import TopicInfo
    from common.transport import Transport

log = logging.getLogger("forkpath.replay")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log",
        metavar="LOG",
        help="`forkpath sim record` folder, RealSense .db3/.bag, or ROS bag (ROS 2 folder, .db3, .mcap, ROS 1 .bag)",
    )
    parser.add_argument("--list-topics", action="store_true", help="list the topics of LOG (a bag) and exit")
    parser.add_argument(
        "--poses",
        metavar="FILE",
        help="pose file (TUM, EuRoC data.csv, KITTI); default: the bag's pose topic, else vio.tum next to the "
        "recording, else LOG with the suffix .tum",
    )
    parser.add_argument("--pose-format", choices=("auto", *POSE_FORMATS), default="auto", help="format of --poses")
    parser.add_argument(
        "--pose-frame",
        choices=("auto", *POSE_FRAMES),
        default="auto",
        help="convention of the poses: ned (body FRD in local NED), enu (ROS: body FLU in ENU), optical (camera "
        "optical frame in the first camera's); auto: ned for TUM, enu for EuRoC and bag topics, optical for KITTI",
    )
    parser.add_argument("--depth-topic", default="", help="bag: the sensor_msgs/Image depth topic")
    parser.add_argument("--camera-info-topic", default="", help="bag: its sensor_msgs/CameraInfo topic")
    parser.add_argument("--pose-topic", default="", help="bag: Odometry, PoseStamped or /tf topic of the poses")
    parser.add_argument("--world-frame", default="", help="bag: the pose's parent frame (e.g. odom), for /tf")
    parser.add_argument("--body-frame", default="", help="bag: the pose's child frame (e.g. base_link), for /tf")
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
    frame_stamps_ns: list[int] = field(default_factory=list)  # every frame that reached the pose lookup
    no_pose_stamps_ns: list[int] = field(default_factory=list)
    resolutions: Counter[str] = field(default_factory=Counter)  # "WxH" -> frames
    first_rejection: str = ""
    mosaic: Mosaic | None = None
    heights_m: list[float] = field(default_factory=list)  # -down of each mapped frame's pose
    clock_offset_estimate_s: float | None = None  # reported, never applied: map.camera_clock_offset_s applies one
    interrupted: KeyboardInterrupt | None = None  # Ctrl-C or SIGTERM (common.cli.Terminated) stopped the reading
    notes: list[str] = field(default_factory=list)  # what explain() found, as printed and in summary.json

    def summary(self) -> dict[str, Any]:
        ms = np.asarray(self.map_ms) if self.map_ms else np.zeros(1)
        stamps = np.asarray(self.frame_stamps_ns, dtype=np.int64)
        return {
            "counters": dict(sorted(self.counters.items())),
            "proposals_written": self.proposals,
            "map_ms_median": float(np.median(ms)),
            "map_ms_p95": float(np.percentile(ms, 95)),
            "resolutions": dict(self.resolutions),
            "frame_rate_hz": round(1e9 / float(np.median(np.diff(stamps))), 3) if len(stamps) > 1 else 0.0,
            "mosaic": self.mosaic.counters() if self.mosaic is not None else {},
            "interrupted": self.interrupted is not None,
        }


def _check_out_dir(out: Path, inputs: list[Path]) -> None:
    """Refuse an output folder that is, holds, or lies inside the folder of an input."""
    out_r = out.resolve()
    for p in inputs:
        p_r = p.resolve()
        folder = p_r if p_r.is_dir() else p_r.parent  # a ROS 2 bag is a folder of its own
        if out_r == p_r or out_r in p_r.parents or out_r == folder or folder in out_r.parents:
            raise UserError(
                f"output folder {out} is in or around the input {p}; replay never writes next to its "
                "inputs (choose another --out)"
            )
    if out_r.exists() and not out_r.is_dir():
        raise UserError(f"output path {out} exists and is not a folder")


MOSAIC_EVERY = 25  # mapped frames between merges of the rolling world grid into the mosaic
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
    try:
        while not seen.take(0.2):
            if not child.alive() or time.monotonic() > deadline:
                why = child.log_tail(1) or "no output"
                raise UserError(f"--local: the ground station did not start ({why}; log {child.log_path})")
    except BaseException:  # not started, or Ctrl-C / SIGTERM while it starts: it goes with us
        with signals_deferred():
            stop_nodes([child])
            transport.close()
        raise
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
    finish: Callable[[ReplayResult], None] | None = None,
) -> ReplayResult:
    """Map every frame of `source` with `poses`; write the results to out_dir (see module doc).

    lockstep_s > 0: after sending a map, wait up to this long for the proposals answering it.
    Ctrl-C or SIGTERM stops the reading (`result.interrupted`); what was mapped is still written. From the end of
    the reading, `finish(result)` included, a further signal waits until the outputs are written."""
    for sub in ("maps", "proposals", "pictures"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    with signals_deferred():  # imported now, whole: the mosaic is drawn after a signal, when 2 s are all there is
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    result = ReplayResult(out_dir)
    c = result.counters
    mapper = Mapper(cfg.map, body_from_camera(cfg.camera.pitch_rad) if b_from_c is None else b_from_c)
    mosaic = result.mosaic = Mosaic(cfg.map.resolution_m)
    merged_origin: tuple[float, float] | None = None
    maps: dict[int, LocalMap] = {}
    answered: dict[int, Proposals] = {}
    answer = threading.Condition()

    def on_proposals(msg: Proposals) -> None:
        with answer:
            answered[msg.map_seq] = msg
            answer.notify_all()

    if transport is not None:
        transport.subscribe(PROPOSALS, on_proposals)
    seq = 0
    last_send = 0.0
    last_stamp_ns = -1
    try:
        for sample in source:  # the source counts frames_read (and recording errors)
            if not frame_fits(sample):  # its own intrinsics, not the configured camera size
                c["frames_wrong_size"] += 1
                continue
            result.resolutions[f"{sample.intrinsics.width_px}x{sample.intrinsics.height_px}"] += 1
            if sample.stamp_ns <= last_stamp_ns:
                c["frames_backwards"] += 1
                continue
            last_stamp_ns = sample.stamp_ns
            result.frame_stamps_ns.append(sample.stamp_ns)
            pose = poses.pose_at(sample.stamp_ns)
            if pose is None:
                c["frames_no_pose"] += 1
                result.no_pose_stamps_ns.append(sample.stamp_ns)
                continue
            t0 = time.perf_counter()
            try:
                stats = mapper.integrate(sample.depth, sample.intrinsics, pose)
            except MapperError as exc:
                c["frames_rejected"] += 1
                result.first_rejection = result.first_rejection or str(exc)
                log.debug("frame %d rejected: %s", c["frames_read"], exc)
                continue
            result.map_ms.append((time.perf_counter() - t0) * 1e3)
            if not stats.used:
                c["frames_empty"] += 1
                result.first_rejection = result.first_rejection or stats.reason
                continue
            if mapper.origin_ne_m != merged_origin or (c["frames_mapped"] + 1) % MOSAIC_EVERY == 0:
                # the world grid rolled (cells fell off its edge) or enough has changed: keep it in the mosaic
                mosaic.merge(*mapper.world_layers())
                merged_origin = mapper.origin_ne_m
            seq += 1
            m = mapper.local_map(pose, Header(cfg.transport.drone_id, seq, time.time_ns()))
            # a map file is written whole or not at all, and a frame counts as mapped with its file: a signal
            # between the two left the summary counting a map that was never written
            with signals_deferred():
                save_map(out_dir / "maps" / f"{seq:06d}.npz", m, sample.stamp_ns)
                c["frames_mapped"] += 1
                mosaic.add_pose(pose.north_m, pose.east_m)
                result.heights_m.append(-pose.down_m)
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
                with signals_deferred():
                    save_picture(out_dir / "pictures" / f"{seq:06d}.png", m, answered.get(seq))
    except KeyboardInterrupt as exc:  # stop reading; the outputs of what was mapped are still written
        result.interrupted = exc
        log.warning("interrupted: writing what was mapped")
    with signals_deferred():
        _finish_outputs(result, mapper, source, poses, maps, answered, transport, wait_s)
        if finish is not None:
            finish(result)
    return result


def _finish_outputs(
    result: ReplayResult,
    mapper: Mapper,
    source: DepthSource,
    poses: PoseBuffer,
    maps: dict[int, LocalMap],
    answered: dict[int, Proposals],
    transport: Transport | None,
    wait_s: float,
) -> None:
    """The proposals that came, the mosaic, the sources' counters."""
    c = result.counters
    out_dir = result.out_dir
    if transport is not None and maps and result.interrupted is None:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and max(maps) not in answered:
            time.sleep(0.05)
    for map_seq, p in sorted(answered.items()):
        if map_seq in maps:
            save_proposals(out_dir / "proposals" / f"{map_seq:06d}.npz", p)
            result.proposals += 1
    if c["frames_mapped"] and result.mosaic is not None:
        result.mosaic.merge(*mapper.world_layers())
        result.mosaic.save(out_dir / "mosaic.npz", out_dir / "mosaic.png")
    c.update({k: v for k, v in source.counters.items() if v})
    c.update({k: v for k, v in poses.counters.items() if v})


@dataclass
class Inputs:
    """What LOG and the flags name: the depth recording, its kind, and where the poses come from."""

    log: Path  # the recording file, or the ROS 2 bag folder
    kind: str  # "realsense" (pyrealsense2 playback) or "rosbag"
    poses: Path | None  # a pose file, or None when the poses are a bag topic
    pose_topic: str = ""
    meta: Path | None = None  # meta.json of a `forkpath sim record` folder
    topics: list[TopicInfo] = field(default_factory=list)


def _default_pose_file(folder: Path, log_path: Path) -> Path:
    return folder / "vio.tum" if (folder / "vio.tum").is_file() else log_path.with_suffix(".tum")


def resolve_inputs(args: argparse.Namespace) -> Inputs:
    """Inputs from LOG (a recording folder, a ROS 2 bag folder or a file) and --poses / --pose-topic.

    A folder from `forkpath sim record` holds depth.db3, vio.tum and meta.json. A .db3 or .bag file is a
    RealSense recording when its topics are librealsense's, else a ROS bag; .mcap is always a ROS bag.
    """
    from common.rosbags_io import BagError, bag_path, is_realsense, list_topics

    log_path = Path(args.log)
    folder = log_path if log_path.is_dir() else log_path.parent
    if log_path.is_dir() and not (log_path / "metadata.yaml").is_file():
        log_path = log_path / "depth.db3"
    if not log_path.exists():
        raise UserError(f"recording not found: {log_path}")
    meta = folder / "meta.json"
    meta_path = meta if meta.is_file() and log_path.name == "depth.db3" else None
    kind, topics = "realsense", []
    if bag_path(log_path) is not None:
        try:
            topics = list_topics(log_path)
        except BagError as exc:
            if log_path.suffix == ".mcap" or log_path.is_dir():
                raise UserError(str(exc)) from None
            topics = []  # not a bag rosbags can read: pyrealsense2 says what is wrong with it
        kind = "realsense" if (not topics and log_path.suffix in (".db3", ".bag")) or is_realsense(topics) else "rosbag"
    elif log_path.suffix not in (".db3", ".bag"):
        raise UserError(f"{log_path}: not a recording (.db3, .bag, .mcap or a ROS 2 bag folder)")
    if args.poses and args.pose_topic:
        raise UserError("give the poses either as a file (--poses) or as a bag topic (--pose-topic), not both")
    if args.poses:
        poses = Path(args.poses)
        if not poses.is_file():
            raise UserError(f"pose file not found: {poses} (give one with --poses)")
        return Inputs(log_path, kind, poses, meta=meta_path, topics=topics)
    if kind == "rosbag":
        from common.rosbags_io import choose_pose_topic

        try:
            topic = choose_pose_topic(topics, args.pose_topic)
        except BagError as exc:
            raise UserError(str(exc)) from None
        if topic is not None:
            return Inputs(log_path, kind, None, topic, meta_path, topics)
        default = _default_pose_file(folder if log_path.is_file() else log_path.parent, log_path)
        if not default.is_file():
            raise UserError(
                f"{log_path}: no pose topic in this bag and no {default}: give --poses FILE or --pose-topic"
            )
        return Inputs(log_path, kind, default, meta=meta_path, topics=topics)
    if args.pose_topic:
        raise UserError(f"{log_path} is a RealSense recording without pose topics: give the poses with --poses")
    poses = _default_pose_file(folder, log_path)
    if not poses.is_file():
        raise UserError(f"pose file not found: {poses} (give one with --poses)")
    return Inputs(log_path, kind, poses, meta=meta_path, topics=topics)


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


def open_sources(
    args: argparse.Namespace, cfg: Config, inputs: Inputs, b_from_c: np.ndarray
) -> tuple[DepthSource, PoseSource]:
    """The depth source and the pose source the inputs name (UserError with the reason if one cannot start)."""
    try:
        if inputs.poses is not None:
            frame = args.pose_frame
            if frame == "auto":
                from common.pose_files import detect_format

                fmt = detect_format(inputs.poses) if args.pose_format == "auto" else args.pose_format
                frame = {"tum": "ned", "euroc": "enu", "kitti": "optical"}[fmt]
            pose_source: PoseSource = FilePoseSource(inputs.poses, args.pose_format, frame, b_from_c)
        else:
            frame = "enu" if args.pose_frame == "auto" else args.pose_frame
            pose_source = BagPoseSource(
                inputs.log, inputs.pose_topic, args.world_frame, args.body_frame, frame, b_from_c
            )
        if inputs.kind == "rosbag":
            source: DepthSource = BagDepthSource(inputs.log, args.depth_topic, args.camera_info_topic)
        else:
            source = PlaybackDepthSource(inputs.log, cfg.camera.filters)
    except (PoseSourceError, DepthSourceError, ValueError) as exc:
        raise UserError(str(exc)) from None
    return source, pose_source


def bag_extrinsics(inputs: Inputs, pose_source: PoseSource, source: DepthSource) -> tuple[np.ndarray, str] | None:
    """body_from_camera from the bag's /tf_static: the pose's body frame (FLU) to the depth images' frame, or
    None when the bag does not connect them (then camera.pitch_rad says how the camera is mounted)."""
    if not (isinstance(pose_source, BagPoseSource) and isinstance(source, BagDepthSource)):
        return None
    body = pose_source.frames[1]
    if not body or pose_source.frame != "enu":
        return None
    from common.frames import R_FLU_FROM_FRD
    from common.rosbags_io import BagError, chain, image_frame_id, static_transforms

    try:
        image_frame = image_frame_id(inputs.log, source.image_topic)
        t = chain(static_transforms(inputs.log), body, image_frame) if image_frame else None
    except BagError:
        return None
    if t is None:
        return None
    frd_from_flu = np.eye(4)
    frd_from_flu[:3, :3] = R_FLU_FROM_FRD.T
    return frd_from_flu @ t, f"/tf_static {body} -> {image_frame}"


def explain(
    result: ReplayResult, buffer: PoseBuffer, pose_source: PoseSource, source: DepthSource, cfg: Config
) -> list[str]:
    """One line per reason frames were lost (or a rate worth knowing), each with what to change."""
    c = result.counters
    notes = []
    if result.interrupted is not None:
        name = "SIGTERM" if isinstance(result.interrupted, Terminated) else "SIGINT"
        notes.append(f"interrupted ({name}): stopped after {c['frames_read']} frames; the counts are of those")
    if source.error:
        notes.append(source.error)
    if c["frames_no_pose"]:
        d = diagnose(
            result.frame_stamps_ns,
            result.no_pose_stamps_ns,
            pose_source.stamps_ns(),
            buffer.max_gap_s,
            cfg.map.camera_clock_offset_s,
        )
        notes.append(d.message(pose_source.name))
        result.clock_offset_estimate_s = d.clock_offset_s
    frame_hz = result.summary()["frame_rate_hz"]
    pose_hz = buffer.rate_hz
    if c["frames_mapped"] and pose_hz and frame_hz and pose_hz < 0.95 * frame_hz:
        notes.append(
            f"poses ({pose_hz:.1f} Hz) are slower than the frames ({frame_hz:.1f} Hz): each frame's pose is "
            f"interpolated across up to {buffer.max_gap_s:.3g} s"
        )
    if c["frames_wrong_size"]:
        notes.append(f"{c['frames_wrong_size']} frames do not match their own intrinsics' size (a corrupt recording?)")
    if c["frames_backwards"]:
        notes.append(f"{c['frames_backwards']} frames had a stamp not after the previous frame's: skipped")
    if c["frames_undecodable"]:
        notes.append(f"{c['frames_undecodable']} depth images could not be decoded ({source.first_error})")
    if c["frames_info_mismatch"]:
        notes.append(f"{c['frames_info_mismatch']} depth images differ in size from their camera info: no intrinsics")
    if c["frames_rejected"] or c["frames_empty"]:
        notes.append(
            f"{c['frames_rejected'] + c['frames_empty']} frames gave the mapper nothing to use "
            f"({result.first_rejection}; map.min_valid_fraction {cfg.map.min_valid_fraction}, "
            f"depth scale from the recording)"
        )
    occupied = result.mosaic.counters()["cells_occupied"] if result.mosaic is not None else 0
    if c["frames_mapped"] and not occupied:
        height = float(np.median(result.heights_m))
        notes.append(
            f"no frame saw an obstacle at the flight height: the poses fly {height:.2f} m above their origin, the map "
            f"is cut at map.flight_height_m = {cfg.map.flight_height_m} m (+-{cfg.map.height_band_m / 2:.2f} m); "
            f"check --pose-frame (now {pose_source.frame}) and map.flight_height_m"
        )
    jumps = c["pose_rejected_jump"]
    if jumps:
        notes.append(
            f"{jumps} poses jumped faster than map.pose_max_speed_m_s = {cfg.map.pose_max_speed_m_s} and were "
            "rejected (wrong --pose-frame, or a VIO reset)"
        )
    return notes


def list_topics_of(args: argparse.Namespace) -> int:
    """Print the bag's topics, then what replay would take from it (or why it needs a flag)."""
    from common.rosbags_io import (
        BagError,
        choose_depth_topics,
        choose_pose_topic,
        describe_topics,
        is_realsense,
        list_topics,
    )

    try:
        topics = list_topics(args.log)
    except BagError as exc:
        raise UserError(str(exc)) from None
    print(describe_topics(topics))
    if is_realsense(topics):
        print("replay: a RealSense recording (played by pyrealsense2); poses from --poses FILE")
        return 0
    try:
        image, info = choose_depth_topics(topics, args.depth_topic, args.camera_info_topic)
        pose = choose_pose_topic(topics, args.pose_topic) or "none (give --poses FILE)"
        print(f"replay: depth {image}, camera info {info}, poses {pose}")
    except BagError as exc:
        print(f"replay: {exc}")
    return 0


def write_summary(
    result: ReplayResult,
    args: argparse.Namespace,
    cfg: Config,
    inputs: Inputs,
    source: DepthSource,
    pose_source: PoseSource,
    buffer: PoseBuffer,
    transport: Transport | None,
    groundstation_seen: bool,
    extrinsics_from: str,
    t0: float,
) -> None:
    """summary.json in the output folder, and the lines that say what was done."""
    log_path = inputs.log
    out_dir = result.out_dir
    notes = explain(result, buffer, pose_source, source, cfg)
    summary = {
        "log": str(log_path),
        "log_kind": inputs.kind,
        "depth_source": source.name,
        "poses": str(inputs.poses) if inputs.poses else f"{log_path} {inputs.pose_topic}",
        "pose_source": pose_source.name,
        "pose_frame": pose_source.frame,
        "camera_extrinsics_from": extrinsics_from,
        "pose_rate_hz": round(buffer.rate_hz, 3),
        "pose_max_gap_s": round(buffer.max_gap_s, 6),
        "pose_gap_from": "pose rate" if buffer.auto_gap else "map.pose_max_gap_s",
        "camera_clock_offset_s": cfg.map.camera_clock_offset_s,
        "clock_offset_estimate_s": result.clock_offset_estimate_s,
        "mode": "local" if args.local else ("zenoh" if transport else "map-only"),
        "groundstation_seen": groundstation_seen,
        "wall_s": round(time.monotonic() - t0, 3),
        **result.summary(),
        "notes": notes,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    counters = result.counters
    print(
        f"replay: {counters['frames_mapped']} of {counters['frames_read']} frames mapped, "
        f"{result.proposals} proposals, median {summary['map_ms_median']:.1f} ms/frame -> {out_dir}"
    )
    for note in notes:
        print(f"replay: note: {note}")
    result.notes = notes


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.list_topics:
        return list_topics_of(args)
    inputs = resolve_inputs(args)
    log_path = inputs.log
    out_dir = (
        Path(args.out)
        if args.out
        else Path(f"replay-{log_path.parent.name if log_path.name == 'depth.db3' else log_path.stem}")
    )
    if args.every < 0:
        raise UserError("--every must be 0 or more")
    input_paths = [log_path] + ([inputs.poses] if inputs.poses else []) + ([inputs.meta] if inputs.meta else [])
    _check_out_dir(out_dir, input_paths)
    b_from_c = camera_extrinsics(cfg, inputs.meta)
    extrinsics_from = "meta.json" if inputs.meta else "camera.pitch_rad"
    source, pose_source = open_sources(args, cfg, inputs, b_from_c)
    from_bag = bag_extrinsics(inputs, pose_source, source)
    if from_bag is not None:
        b_from_c, extrinsics_from = from_bag
    buffer = PoseBuffer.from_config(cfg.map, capacity=max(len(pose_source.stamps_ns()), 1))  # all of a file
    pose_source.start(buffer.add)
    transport: Transport | None = None
    groundstation: Child | None = None
    groundstation_seen = False
    t0 = time.monotonic()
    finished: list[ReplayResult] = []

    def finish(result: ReplayResult) -> None:
        """Stop reading and sending, stop the local ground station, write summary.json and say what was done."""
        if finished:
            return
        finished.append(result)
        source.close()
        if transport is not None:
            transport.close()
        if groundstation is not None:
            stop_nodes([groundstation])
        write_summary(
            result, args, cfg, inputs, source, pose_source, buffer, transport, groundstation_seen, extrinsics_from, t0
        )

    try:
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
                    "no ground station answered within %.1f s: maps are sent anyway, proposals may not come",
                    args.connect_s,
                )
        t0 = time.monotonic()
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
            finish=finish,
        )
    except KeyboardInterrupt as exc:  # before the reading began (Zenoh, the local ground station starting)
        if not finished:
            with signals_deferred():
                finish(ReplayResult(out_dir, interrupted=exc))
        raise
    except BaseException:
        if not finished:
            with signals_deferred():
                source.close()
                if transport is not None:
                    transport.close()
                if groundstation is not None:
                    stop_nodes([groundstation])
        raise
    if result.interrupted is not None:
        raise result.interrupted  # exit 130 (Ctrl-C) or 143 (SIGTERM), with the outputs written
    counters, notes = result.counters, result.notes
    if counters["frames_read"] == 0:
        raise UserError(f"{log_path}: no frame could be read" + (f" ({notes[0]})" if notes else ""))
    if counters["frames_mapped"] == 0:
        raise UserError(f"0 of {counters['frames_read']} frames mapped: " + ("; ".join(notes) or "no reason found"))
    return 0
