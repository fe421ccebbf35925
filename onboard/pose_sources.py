"""Pose sources behind one interface: each delivers (stamp_ns, PoseNED) to a sink, usually a PoseBuffer.

- `MavsdkPoseSource(url)`: the autopilot's odometry over MAVSDK telemetry (VIO fused by the flight
  controller: the usual set-up), on a private asyncio loop in a thread.
- `TumPoseSource(path)`: a TUM trajectory file (replay); all poses are delivered at `start`.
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

from common.frames import PoseNED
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

    def start(self, sink: PoseSink) -> None:
        raise NotImplementedError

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


class TumPoseSource(PoseSource):
    """All poses of a TUM file, delivered in file order when started."""

    name = "tum"

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        self.poses = read_tum_poses(self.path)
        if not self.poses:
            raise PoseSourceError(f"{self.path}: no poses")

    def start(self, sink: PoseSink) -> None:
        for stamp_ns, pose in self.poses:
            sink(stamp_ns, pose)
        self.counters["poses_received"] += len(self.poses)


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
