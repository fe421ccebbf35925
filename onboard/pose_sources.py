"""Pose sources behind one interface: each delivers (stamp_ns, PoseNED) to a sink, usually a PoseBuffer.

- `MavsdkPoseSource(url)`: the autopilot's odometry over MAVSDK telemetry (VIO fused by the flight
  controller: the usual set-up), on a private asyncio loop in a thread.
- `TumPoseSource(path)`: a forkpath TUM trajectory file (NED); all poses are delivered at `start`.
- `FilePoseSource(path, fmt, frame)`: TUM, EuRoC csv or KITTI poses in a stated frame (`common.pose_files`,
  converted by `frames.pose_to_ned`).
- `BagPoseSource(path, topic, ...)`: Odometry / PoseStamped / tf poses of a ROS bag (`common.rosbags_io`),
  ENU / FLU by the ROS convention unless told otherwise.
- `ZenohPoseSource(transport, topic)`: VehicleState messages from an external VIO process (`pose`)
  or the simulator's true state (`sim/state`).

Sources never raise from their threads: failures are counted in `counters` and logged, and
`error` holds the last one, so the node can report it in its status.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.frames import FrameError, PoseNED, pose_to_ned
from common.messages import POSE, SIM_STATE, Topic, VehicleState
from common.tum import TumError, read_tum

if TYPE_CHECKING:
    from common.transport import Transport

log = logging.getLogger("forkpath.onboard.poses")

PoseSink = Callable[[int, PoseNED], Any]


class PoseSourceError(ValueError):
    """A pose source that cannot start: unreadable file, bad format, no autopilot."""


class PoseSource:
    """Common interface: `start(sink)` begins delivering poses, `close()` stops."""

    name = "pose"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.error = ""
        self.frame = "ned"  # the convention the poses were read in (converted to NED before the sink)

    def start(self, sink: PoseSink) -> None:
        raise NotImplementedError

    def stamps_ns(self) -> list[int]:
        """The stamps of every pose a finite source (a file, a bag) holds; empty for a live one."""
        return []

    def close(self) -> None:
        pass


def pose_from_state(msg: VehicleState) -> PoseNED:
    p, q = msg.position_ned_m, msg.q_wxyz
    return PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


class ZenohPoseSource(PoseSource):
    """VehicleState on `forkpath/<drone>/pose` (external VIO) or `.../sim/state` (simulator)."""

    def __init__(self, transport: Transport, topic: Topic[VehicleState] = POSE) -> None:
        super().__init__()
        if topic not in (POSE, SIM_STATE):
            raise PoseSourceError(f"pose topic must be {POSE.name!r} or {SIM_STATE.name!r}, got {topic.name!r}")
        self.transport = transport
        self.topic = topic
        self.name = f"zenoh:{topic.name}"

    def start(self, sink: PoseSink) -> None:
        def on_msg(msg: VehicleState) -> None:
            self.counters["poses_received"] += 1
            sink(msg.header.stamp_ns, pose_from_state(msg))

        self.transport.subscribe(self.topic, on_msg)


def read_tum_poses(path: str | Path) -> list[tuple[int, PoseNED]]:
    """A TUM trajectory (`stamp_s north east down qx qy qz qw`, body FRD -> NED) as (stamp_ns, pose).

    One reader and writer for the format (`common.tum`), shared with the recorder.
    """
    p = Path(path)
    if not p.is_file():
        raise PoseSourceError(f"pose file not found: {p}")
    try:
        return list(read_tum(p))
    except TumError as exc:  # it names the line
        raise PoseSourceError(str(exc)) from None


class _ListPoseSource(PoseSource):
    """Poses read up front (a file or a bag), delivered in order when started; `rate_hz` is their median rate."""

    def __init__(self, poses: list[tuple[int, PoseNED]], where: str) -> None:
        super().__init__()
        if not poses:
            raise PoseSourceError(f"{where}: no poses")
        self.poses = poses
        stamps = np.asarray([t for t, _ in poses], dtype=np.int64)
        period_ns = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
        self.rate_hz = 1e9 / period_ns if period_ns > 0 else 0.0

    def start(self, sink: PoseSink) -> None:
        for stamp_ns, pose in self.poses:
            sink(stamp_ns, pose)
        self.counters["poses_received"] += len(self.poses)

    def stamps_ns(self) -> list[int]:
        return [t for t, _ in self.poses]


def _to_ned(
    rows: list[tuple[int, np.ndarray, np.ndarray]], frame: str, b_from_c: np.ndarray | None, where: str
) -> list[tuple[int, PoseNED]]:
    try:
        return [(int(t), pose_to_ned(p, q, frame, b_from_c)) for t, p, q in rows]
    except FrameError as exc:
        raise PoseSourceError(f"{where}: {exc}") from None


class TumPoseSource(_ListPoseSource):
    """All poses of a forkpath TUM file (body FRD -> NED), delivered in file order when started."""

    name = "tum"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        super().__init__(read_tum_poses(self.path), str(self.path))


class FilePoseSource(_ListPoseSource):
    """A pose file (TUM, EuRoC csv, KITTI) whose poses are in `frame` ('ned', 'enu' or 'optical')."""

    def __init__(
        self, path: str | Path, fmt: str = "auto", frame: str = "ned", b_from_c: np.ndarray | None = None
    ) -> None:
        from common.pose_files import PoseFileError, detect_format, read_pose_file

        self.path = Path(path)
        try:
            self.format = detect_format(self.path) if fmt == "auto" else fmt
            traj = read_pose_file(self.path, self.format)
        except PoseFileError as exc:
            raise PoseSourceError(str(exc)) from None
        rows = list(zip(traj.stamps_ns.tolist(), traj.positions, traj.quats_wxyz, strict=True))
        super().__init__(_to_ned(rows, frame, b_from_c, str(self.path)), str(self.path))
        self.frame = frame
        self.name = f"{self.format}:{self.path.name}"


class BagPoseSource(_ListPoseSource):
    """The poses of one topic of a ROS bag (Odometry, PoseStamped, tf), in `frame` (ROS: 'enu')."""

    def __init__(
        self,
        path: str | Path,
        topic: str,
        world_frame: str = "",
        body_frame: str = "",
        frame: str = "enu",
        b_from_c: np.ndarray | None = None,
    ) -> None:
        from common.rosbags_io import BagError, read_bag_poses

        self.path = Path(path)
        try:
            bag = read_bag_poses(self.path, topic, world_frame, body_frame)
        except BagError as exc:
            raise PoseSourceError(str(exc)) from None
        where = f"{self.path} {topic}"
        super().__init__(_to_ned(bag.poses, frame, b_from_c, where), where)
        self.counters.update(bag.counters)
        self.frame = frame
        self.frames = (bag.frame_id, bag.child_frame_id)
        self.name = f"rosbag:{topic} ({bag.frame_id} -> {bag.child_frame_id or 'pose'})"


class MavsdkPoseSource(PoseSource):
    """The flight controller's local position + attitude over MAVSDK, on a private event loop."""

    name = "mavsdk"

    def __init__(self, url: str, connect_timeout_s: float = 10.0) -> None:
        super().__init__()
        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.connected = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task[None] | None = None
        self._thread: threading.Thread | None = None

    def start(self, sink: PoseSink) -> None:
        self._thread = threading.Thread(target=self._run, args=(sink,), name="mavsdk-poses", daemon=True)
        self._thread.start()

    def _run(self, sink: PoseSink) -> None:
        self._loop = asyncio.new_event_loop()
        self._task = self._loop.create_task(self._follow(sink))
        try:
            self._loop.run_until_complete(self._task)
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # reported in status; the node decides what no pose means
            self.error = str(exc)
            self.counters["pose_source_errors"] += 1
            log.error("MAVSDK pose source stopped: %s", exc)
        finally:
            self._loop.close()

    async def _follow(self, sink: PoseSink) -> None:
        from onboard.mavsdk_link import MavsdkLink

        link = MavsdkLink(self.url)
        await link.connect(self.connect_timeout_s)
        self.connected.set()
        try:
            async for stamp_ns, pose in link.poses():
                self.counters["poses_received"] += 1
                if math.isfinite(pose.north_m):
                    sink(stamp_ns, pose)
        finally:
            await link.close()

    def close(self) -> None:
        loop, task = self._loop, self._task
        if loop is not None and task is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(task.cancel)
            except RuntimeError:  # loop closed in between
                pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
