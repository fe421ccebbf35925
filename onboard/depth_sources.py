"""Depth sources behind one interface: `read(timeout_s) -> DepthSample | None`, `finished`, `close()`.

- `LiveDepthSource(cfg)`: a RealSense camera through `common.realsense.LiveCamera` (stream size,
  depth scale and SDK post-processing filters from CameraConfig).
- `PlaybackDepthSource(path)`: a recording through `common.realsense.Playback` (pyrealsense2
  playback, not real time: every frame is delivered, none dropped, so a dry run is repeatable;
  `realtime=True` paces frames by their stamps for a node fed by a recording).
- `BagDepthSource(path, image_topic, info_topic)`: `sensor_msgs/Image` depth with its `CameraInfo` from a
  ROS 1 or ROS 2 bag (`common.rosbags_io`), every frame in order.
- `ZenohDepthSource(transport)`: DepthFrame messages on `forkpath/<drone>/sim/depth` (the simulator).

Every frame carries its own size and intrinsics (any RealSense mode, any ROS camera): nothing here
filters on the configured size, which is only what a live camera is asked for. Sources count what
they skip in `counters` (undecodable frames, frames
dropped because the consumer was slower than the camera) instead of raising mid-stream. Only a
source that cannot start at all raises `DepthSourceError`.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.messages import SIM_DEPTH, DepthFrame
from common.realsense import Intrinsics

log = logging.getLogger("forkpath.onboard.depth")


class DepthSourceError(ValueError):
    """A depth source that cannot start: no camera, unreadable or corrupt recording."""


@dataclass
class DepthSample:
    """One depth image: stamp in the camera clock, uint16 depth (height, width), its intrinsics."""

    stamp_ns: int
    depth: NDArray[np.uint16]
    intrinsics: Intrinsics


def frame_fits(sample: DepthSample) -> bool:
    """A uint16 image of the size its own intrinsics give. The configured camera size is not checked: it is
    what a live camera is asked for, and recordings (or a decimation filter) bring their own."""
    intr = sample.intrinsics
    return sample.depth.dtype == np.uint16 and sample.depth.shape == (intr.height_px, intr.width_px)


class DepthSource:
    """Common interface of every depth source."""

    name = "depth"

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.finished = False  # True once a finite source (a recording) has no more frames
        self.error = ""  # why a finite source ended early, if it did
        self.first_error = ""  # why the first frame it skipped was skipped

    def read(self, timeout_s: float = 1.0) -> DepthSample | None:
        """The next frame, or None if none came within timeout_s (or the source is finished)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[DepthSample]:
        while not self.finished:
            sample = self.read(1.0)
            if sample is not None:
                yield sample

    def __enter__(self) -> DepthSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PlaybackDepthSource(DepthSource):
    """Every frame of a RealSense recording, in order, as fast as the consumer reads."""

    name = "playback"

    def __init__(self, path: str | Path, filters: list[str] | tuple[str, ...] = (), realtime: bool = False) -> None:
        super().__init__()
        self.realtime = realtime  # sleep between frames as their stamps say (a node fed by a recording)
        self._first: tuple[int, float] | None = None
        from common.realsense import Playback, RealSenseError

        self.path = Path(path)
        try:
            self._playback = Playback(self.path, filters)
            self._frames = iter(self._playback)
        except RealSenseError as exc:
            raise DepthSourceError(str(exc)) from None

    def read(self, timeout_s: float = 1.0) -> DepthSample | None:
        if self.finished:
            return None
        try:
            stamp_ns, depth, intr = next(self._frames)
        except StopIteration:
            self.finished = True
            return None
        except Exception as exc:  # RecordingError: a truncated or corrupt file ends the stream early
            self.finished = True
            self.counters["recording_errors"] += 1
            self.error = f"{self.path}: recording ends early: {exc}"
            log.warning("%s", self.error)
            return None
        self.counters["frames_read"] += 1
        if self.realtime:
            if self._first is None:
                self._first = (int(stamp_ns), time.monotonic())
            due = self._first[1] + (int(stamp_ns) - self._first[0]) * 1e-9
            time.sleep(max(0.0, due - time.monotonic()))
        return DepthSample(int(stamp_ns), np.asarray(depth), intr)

    def close(self) -> None:
        """Stop the SDK's playback threads now, even mid-recording (its generator's cleanup stops the sensor): a
        thread of the SDK still calling into Python as the interpreter exits aborts the process."""
        self._playback.close()
        try:
            self._frames.close()  # type: ignore[attr-defined]
        except ValueError:  # being iterated in another thread: that one stops at its next frame
            pass
        self.finished = True


class BagDepthSource(DepthSource):
    """Every depth frame of one image topic of a ROS bag, in order, with the intrinsics of its camera info."""

    name = "rosbag"

    def __init__(self, path: str | Path, image_topic: str = "", info_topic: str = "") -> None:
        super().__init__()
        from common.rosbags_io import BagDepthReader, BagError

        self.path = Path(path)
        self._error_type = BagError
        try:
            self._reader = BagDepthReader(self.path, image_topic, info_topic)
        except BagError as exc:
            raise DepthSourceError(str(exc)) from None
        self.name = f"rosbag:{self._reader.image_topic}"
        self._frames = iter(self._reader)

    @property
    def frames_expected(self) -> int:
        return self._reader.frames_expected

    @property
    def image_topic(self) -> str:
        return self._reader.image_topic

    def read(self, timeout_s: float = 1.0) -> DepthSample | None:
        if self.finished:
            return None
        try:
            stamp_ns, depth, intr = next(self._frames)
        except StopIteration:
            self.finished = True
            from common.rosbags_io import damage

            if damage(self.path):  # a cut bag, read from its salvaged part: say what was lost
                self.counters["recording_errors"] += 1
                self.error = damage(self.path)
            return None
        except self._error_type as exc:  # no camera info, or a file that breaks mid-way
            self.finished = True
            self.counters["recording_errors"] += 1
            self.error = str(exc)
            log.warning("%s", exc)
            return None
        finally:
            for key, count in self._reader.counters.items():  # the reader's skips, by reason
                self.counters[key] = count
            self.first_error = self._reader.first_error
        self.counters["frames_read"] += 1
        return DepthSample(stamp_ns, depth, intr)

    def close(self) -> None:
        self.finished = True


class LiveDepthSource(DepthSource):
    """A RealSense camera (pyrealsense2 pipeline inside common.realsense.LiveCamera)."""

    name = "realsense"

    def __init__(self, camera_cfg: Any) -> None:
        super().__init__()
        from common.realsense import LiveCamera, RealSenseError

        self._error_type = RealSenseError
        try:
            self._camera = LiveCamera(camera_cfg)
        except RealSenseError as exc:
            raise DepthSourceError(f"cannot start the RealSense camera: {exc}") from None

    def read(self, timeout_s: float = 1.0) -> DepthSample | None:
        try:
            stamp_ns, depth, intr = self._camera.read(timeout_s)
        except self._error_type as exc:  # no frame in time or a USB hiccup: count it and keep going
            self.counters["camera_timeouts"] += 1
            log.warning("camera read failed: %s", exc)
            return None
        self.counters["frames_read"] += 1
        return DepthSample(int(stamp_ns), np.asarray(depth), intr)

    def close(self) -> None:
        self._camera.close()


class ZenohDepthSource(DepthSource):
    """Simulated depth frames from `sim/depth`; keeps the newest few, counts the ones it had to drop."""

    name = "zenoh:sim/depth"

    def __init__(self, transport: Any, queue_size: int = 2) -> None:
        super().__init__()
        self._queue: queue.Queue[DepthFrame] = queue.Queue(maxsize=queue_size)
        transport.subscribe(SIM_DEPTH, self._on_frame)

    def _on_frame(self, msg: DepthFrame) -> None:
        while True:
            try:
                self._queue.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.counters["frames_dropped_slow_consumer"] += 1
                except queue.Empty:
                    pass

    def read(self, timeout_s: float = 1.0) -> DepthSample | None:
        try:
            msg = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None
        self.counters["frames_read"] += 1
        h, w = msg.depth.shape
        intr = Intrinsics(w, h, msg.fx_px, msg.fy_px, msg.cx_px, msg.cy_px, msg.depth_scale_m)
        return DepthSample(msg.header.stamp_ns, msg.depth, intr)
