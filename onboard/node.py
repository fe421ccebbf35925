"""`forkpath onboard`: the drone node. Mapping part: depth source + pose source -> mapper -> `map` on Zenoh.

A thin node: `OnboardNode` wires a DepthSource, a PoseSource, the PoseBuffer and the Mapper, and
runs the mapping loop in its own thread (`mapping_loop`). Every depth frame with a pose is
integrated; a LocalMap is published at `map.publish_hz` (default 10 Hz, the camera runs at 30)
and a Status twice a second. The pilot (onboard/pilot.py, the flight part) attaches to the same
node: it reads `latest_map` / `latest_pose` or registers in `map_listeners`.

Map stamps are the depth frame's stamp in the pose clock (camera stamp + map.camera_clock_offset_s),
so a ground station can tell how old the data behind a plan is.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args, stop_on_signals
from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import MAP, POSE, SIM_STATE, STATUS, Header, LocalMap, Status
from onboard.depth_sources import DepthSample, DepthSource, frame_fits
from onboard.latency import MapTiming
from onboard.mapper import Mapper, MapperError
from onboard.pose_buffer import Lookup, PoseBuffer
from onboard.pose_sources import PoseSource

log = logging.getLogger("forkpath.onboard")

STATUS_PERIOD_S = 0.5
MAP_TIMINGS_KEPT = 256  # as many maps as the pilot keeps (onboard.pilot.PUBLISHED_MAPS_KEPT)


class OnboardNode:
    """Depth + pose -> map over Zenoh. `start()` runs the loops in threads, `stop()` ends them."""

    def __init__(self, cfg: Config, transport: Any, depth: DepthSource, poses: PoseSource) -> None:
        self.cfg = cfg
        self.transport = transport
        self.depth = depth
        self.poses = poses
        self.buffer = PoseBuffer.from_config(cfg.map)
        self.mapper = Mapper(cfg.map, body_from_camera(cfg.camera.pitch_rad))
        self.counters: Counter[str] = Counter()
        self.latest_map: LocalMap | None = None
        self.latest_pose: tuple[int, PoseNED] | None = None
        self.map_listeners: list[Callable[[LocalMap], None]] = []
        self.map_timings: OrderedDict[int, MapTiming] = OrderedDict()  # map seq -> when its frame was handled
        self.extra_counters: list[Counter[str]] = []  # e.g. the VIO bridge's, reported in the status
        self.state = "starting"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._map_seq = 0
        self._status_seq = 0
        self._resets_seen = 0

    # ----------------------------------------------------------------- inputs

    def on_pose(self, stamp_ns: int, pose: PoseNED) -> None:
        """Pose sink (any thread)."""
        with self._lock:
            if self.buffer.add(stamp_ns, pose):
                self.latest_pose = (stamp_ns, pose)

    def _pose_for(self, sample: DepthSample) -> PoseNED | None:
        """Wait (a little) for poses bracketing the frame; None if it has to be dropped."""
        deadline = time.monotonic() + self.buffer.max_gap_s + 0.1
        while True:
            with self._lock:
                status, pose = self.buffer.lookup(sample.stamp_ns)
                if self.buffer.resets != self._resets_seen:  # VIO reset: the old map is in another frame
                    self._resets_seen = self.buffer.resets
                    self.mapper.reset()
                    self.counters["map_resets"] += 1
            if status is Lookup.OK:
                return pose
            if status is Lookup.DROPPED or time.monotonic() > deadline or self._stop.is_set():
                return None
            time.sleep(0.002)

    # ----------------------------------------------------------------- loops

    def mapping_loop(self) -> None:
        """Integrate every frame with a pose; publish the map at publish_hz. Returns when stopped."""
        period_s = 1.0 / self.cfg.map.publish_hz if self.cfg.map.publish_hz > 0 else 0.0
        last_publish = 0.0
        last_stamp_ns = -1
        while not self._stop.is_set():
            sample = self.depth.read(0.2)
            read_ns = time.time_ns()
            if sample is None:
                if self.depth.finished:
                    self.state = "depth_finished"
                    return
                self.state = "waiting_for_depth"
                continue
            self.counters["frames"] += 1
            if not frame_fits(sample):
                self.counters["frames_wrong_size"] += 1
                continue
            # >= 20 % of pixels with depth: the preflight's "depth sane"
            if np.count_nonzero(sample.depth) * 5 >= sample.depth.size:
                self.counters["frames_with_depth"] += 1
            if sample.stamp_ns <= last_stamp_ns:  # out of order or repeated: its pose would be wrong
                self.counters["frames_backwards"] += 1
                continue
            last_stamp_ns = sample.stamp_ns
            pose = self._pose_for(sample)
            posed_ns = time.time_ns()
            if pose is None:
                self.counters["frames_no_pose"] += 1
                self.state = "waiting_for_pose"
                continue
            try:
                stats = self.mapper.integrate(sample.depth, sample.intrinsics, pose)
            except MapperError as exc:
                self.counters["frames_rejected"] += 1
                log.debug("frame rejected: %s", exc)
                continue
            if not stats.used:
                self.counters["frames_empty"] += 1
                continue
            self.counters["frames_mapped"] += 1
            self.state = "mapping"
            now = time.monotonic()
            if now - last_publish >= period_s:
                last_publish = now
                self.publish_map(sample.stamp_ns + self.buffer.offset_ns, pose, (read_ns, posed_ns, time.time_ns()))

    def publish_map(self, stamp_ns: int, pose: PoseNED, handled_ns: tuple[int, int, int] | None = None) -> LocalMap:
        """Cut and publish the map at `pose`; `handled_ns` (read, posed, mapped) times its frame (MapTiming)."""
        self._map_seq += 1
        m = self.mapper.local_map(pose, Header(self.cfg.transport.drone_id, self._map_seq, max(stamp_ns, 0)))
        # the pilot learns of the map before the ground station can answer it: a plan for a map the pilot has not
        # seen is refused as forged (`unknown_map`)
        for listener in self.map_listeners:
            listener(m)
        self.transport.publish(MAP, m)
        self.counters["maps_published"] += 1
        self.latest_map = m
        if handled_ns is not None:
            self.map_timings[self._map_seq] = MapTiming(m.header.stamp_ns, *handled_ns, time.time_ns())
            while len(self.map_timings) > MAP_TIMINGS_KEPT:
                self.map_timings.popitem(last=False)
        return m

    def status(self) -> Status:
        with self._lock:
            counters = Counter(self.counters)
            counters.update(self.buffer.counters)
            latest = self.latest_pose
        counters.update(self.depth.counters)
        counters.update(self.poses.counters)
        for extra in self.extra_counters:
            counters.update(extra)
        self._status_seq += 1
        pose = latest[1] if latest else PoseNED(0.0, 0.0, 0.0)
        text = self.poses.error[:1000] if self.poses.error else ""
        return Status(
            Header(self.cfg.transport.drone_id, self._status_seq, time.time_ns()),
            "onboard",
            self.state,
            pose.north_m,
            pose.east_m,
            pose.down_m,
            pose.yaw_rad if latest else 0.0,
            counters={k: int(v) for k, v in counters.items() if v >= 0},
            text=text,
        )

    def status_loop(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            self.transport.publish(STATUS, self.status())

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self.poses.start(self.on_pose)
        for target, name in ((self.mapping_loop, "mapping"), (self.status_loop, "status")):
            t = threading.Thread(target=target, name=f"onboard-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.poses.close()
        self.depth.close()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the mapping loop ends (a finished recording) or timeout; True if it ended."""
        self._threads[0].join(timeout_s)
        return not self._threads[0].is_alive()


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--depth",
        choices=("realsense", "playback", "sim"),
        default="realsense",
        help="depth source: a RealSense camera, a recording (--log), or the simulator (sim/depth)",
    )
    parser.add_argument("--log", metavar="FILE", help="recording for --depth playback")
    parser.add_argument("--realtime", action="store_true", help="play a recording at its own pace")
    parser.add_argument(
        "--poses",
        "--pose",
        dest="poses",
        choices=("mavsdk", "tum", "zenoh", "sim"),
        default="mavsdk",
        help="pose source: autopilot telemetry, a TUM file (--tum), an external VIO on `pose`, "
        "or the simulator's true state (sim/state)",
    )
    parser.add_argument("--tum", metavar="FILE", help="TUM trajectory for --poses tum")
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0 = until Ctrl-C)")
    parser.add_argument("--summary", metavar="FILE.json", help="write the node's counters here when it stops")
    parser.add_argument(
        "--fly",
        action="store_true",
        help="also fly: connect to the autopilot (pilot.mavsdk_url), take off on a `takeoff` command, "
        "follow the ground station's plans, land on `land`",
    )
    parser.add_argument(
        "--auto-takeoff", action="store_true", help="with --fly: take off without waiting for a command"
    )
    parser.add_argument(
        "--vio",
        choices=("none", "zenoh"),
        default="none",
        help="with --fly: forward an external VIO (VehicleState on `pose`) to the flight controller as "
        "external vision (MAVLink ODOMETRY via MAVSDK Mocap), the indoor set-up without GPS",
    )
    add_config_arguments(parser)


def make_sources(cfg: Config, args: argparse.Namespace, transport: Any) -> tuple[DepthSource, PoseSource]:
    from onboard.depth_sources import DepthSourceError, LiveDepthSource, PlaybackDepthSource, ZenohDepthSource
    from onboard.pose_sources import MavsdkPoseSource, PoseSourceError, TumPoseSource, ZenohPoseSource

    try:
        poses: PoseSource
        if args.poses == "tum":
            if not args.tum:
                raise UserError("--poses tum needs --tum FILE")
            poses = TumPoseSource(args.tum)
        elif args.poses == "mavsdk" and getattr(args, "fly", False):
            from onboard.flight import LinkPoseSource

            poses = LinkPoseSource()  # the flight's MAVSDK link delivers them
        elif args.poses == "mavsdk":
            poses = MavsdkPoseSource(cfg.pilot.mavsdk_url)
        else:
            poses = ZenohPoseSource(transport, POSE if args.poses == "zenoh" else SIM_STATE)
        depth: DepthSource
        if args.depth == "playback":
            if not args.log:
                raise UserError("--depth playback needs --log FILE")
            depth = PlaybackDepthSource(args.log, cfg.camera.filters, realtime=args.realtime)
        elif args.depth == "sim":
            depth = ZenohDepthSource(transport)
        else:
            depth = LiveDepthSource(cfg.camera)
    except (DepthSourceError, PoseSourceError) as exc:
        raise UserError(str(exc)) from None
    return depth, poses


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if cfg.map.publish_hz <= 0:
        raise UserError("map.publish_hz must be positive")
    if args.vio != "none" and not args.fly:
        raise UserError("--vio forwards the VIO over the flight's MAVSDK link: it needs --fly")
    from common.transport import Transport

    transport = Transport(cfg.transport)
    stop = stop_on_signals()
    flight_result: dict[str, Any] = {}
    try:
        depth, poses = make_sources(cfg, args, transport)
        node = OnboardNode(cfg, transport, depth, poses)
        flight_thread = start_flight(cfg, args, transport, node, stop, flight_result) if args.fly else None
        node.start()
        log.info(
            "onboard: %s depth, %s poses, maps on forkpath/%s/map at %.0f Hz",
            depth.name,
            poses.name,
            cfg.transport.drone_id,
            cfg.map.publish_hz,
        )
        end = time.monotonic() + args.duration_s if args.duration_s > 0 else float("inf")
        try:
            while not stop.is_set() and time.monotonic() < end and not node.wait(0.2):
                pass
        finally:
            stop.set()
            if flight_thread is not None:
                flight_thread.join(timeout=10.0)
            node.stop()
            final = node.status()
            transport.publish(STATUS, final)
            log.info("onboard: %s", dict(final.counters))
            if args.summary:
                write_summary(args.summary, final, flight_result)
    finally:
        transport.close()
    return 1 if flight_result.get("error") else 0  # the flight could not be flown (its line is logged)


def write_summary(path: str, final: Status, flight_result: dict[str, Any]) -> None:
    summary = {"state": final.state, "mapping_counters": final.counters, **flight_result}
    Path(path).write_text(json.dumps(summary, indent=2))


def start_flight(
    cfg: Config,
    args: argparse.Namespace,
    transport: Any,
    node: OnboardNode,
    stop: threading.Event,
    result: dict[str, Any],
) -> threading.Thread:
    """Run the flight (onboard/flight.py) on its own event loop; its summary lands in `result`."""
    import asyncio

    from onboard.flight import Flight, LinkPoseSource
    from onboard.mavsdk_link import MavsdkLinkError
    from onboard.preflight import PreflightProbe
    from onboard.vio_bridge import VioBridge, bridge_from_zenoh

    bridge: VioBridge | None = None
    if args.vio == "zenoh":
        bridge = bridge_from_zenoh(cfg.vio, transport)
        node.extra_counters.append(bridge.counters)
    flight = Flight(
        cfg,
        transport,
        auto_takeoff=args.auto_takeoff,
        poses=node.poses if isinstance(node.poses, LinkPoseSource) else None,
        vio=bridge,
    )
    flight.preflight = PreflightProbe(
        cfg,
        lambda: dict(node.status().counters),
        lambda: node.latest_pose,
        lambda: list(flight.heartbeats),
        bridge,
    )
    node.map_listeners.append(flight.on_map)
    flight.map_timings = node.map_timings

    def fly() -> None:
        try:
            result.update(asyncio.run(flight.fly(stop)))
            if args.summary:  # written at once: the flight's figures must survive whatever comes next
                write_summary(args.summary, node.status(), result)
        except MavsdkLinkError as exc:
            result["error"] = str(exc)
            log.error("flight failed: %s", exc)
            stop.set()

    thread = threading.Thread(target=fly, name="onboard-flight", daemon=True)
    thread.start()
    return thread
