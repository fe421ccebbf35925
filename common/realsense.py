"""RealSense adapter: the only module in forkpath that imports pyrealsense2.

- `write_recording(path, frames, intrinsics)` writes depth frames to a RealSense recording through
  the SDK's own recorder (a `software_device` stands in for the camera), so any librealsense tool
  plays it back. pyrealsense2 2.59 records only the ROS 2 `.db3` (SQLite) format.
- `Playback(path)` reads `.db3` and the older ROS 1 `.bag` recordings (both are played back by
  2.59) non-real-time: every frame, in order, bit-exact, as (stamp_ns, depth uint16 (H, W),
  intrinsics). Broken files raise `RecordingError`, never crash the process. A damaged `.db3` (cut at
  any byte, a recorder that stopped short) plays the frames salvaged from its readable part, then raises
  `RecordingError` saying what was lost (`salvage_db3`).
- `LiveCamera(cfg)` streams a connected camera with the configured size, rate, depth units and
  SDK post-processing filters; `CameraNotFoundError` when none is plugged in.

Stamps: frames carry the SDK's millisecond timestamp (a double). `stamp_ns` is that value times
1e6, rounded; written stamps below 2^50 ns (13 days) come back to the nanosecond, Unix-epoch stamps
to within a microsecond. Recordings are written as fast as frames come, so the ROS message times
inside the file (used only by real-time playback) are the writing times, not the frame stamps.
"""

from __future__ import annotations

import atexit
import math
import queue
import sqlite3
import tempfile
import threading
import weakref
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.config import CameraConfig
from common.db3 import Db3Error, is_sqlite, salvage_db3

RECORDING_SUFFIXES = (".db3", ".bag")
FILTER_NAMES = ("decimation", "threshold", "spatial", "temporal", "hole_filling")
_END = object()


class RealSenseError(RuntimeError):
    """Base class of every error this adapter raises."""


class RecordingError(RealSenseError):
    """A recording that cannot be written or read: wrong suffix, truncated, corrupt, no depth stream."""


class CameraNotFoundError(RealSenseError):
    """No RealSense camera (or not the requested serial) is connected."""


def _rs() -> ModuleType:
    import pyrealsense2 as rs  # imported on use: Intrinsics and the errors are needed without the SDK

    return rs


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth stream (librealsense convention: integer pixel coordinates)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    depth_scale_m: float = 0.001

    def matrix(self) -> NDArray[np.float64]:
        """3x3 camera matrix K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])


def _round_scale(scale: float) -> float:
    """The SDK keeps depth units as float32; give back the decimal value that was set (7 digits)."""
    return float(f"{scale:.7g}")


def _intrinsics_of(profile: Any, depth_scale_m: float) -> Intrinsics:
    k = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(
        int(k.width), int(k.height), float(k.fx), float(k.fy), float(k.ppx), float(k.ppy), _round_scale(depth_scale_m)
    )


# --------------------------------------------------------------------------- filters


def make_filters(names: Iterable[str]) -> list[Any]:
    """SDK post-processing blocks in the given order (default settings), e.g. ["decimation", "spatial"]."""
    rs = _rs()
    makers = {
        "decimation": rs.decimation_filter,
        "threshold": rs.threshold_filter,
        "spatial": rs.spatial_filter,
        "temporal": rs.temporal_filter,
        "hole_filling": rs.hole_filling_filter,
    }
    out = []
    for name in names:
        if name not in makers:
            raise RealSenseError(f"unknown filter {name!r} (known: {', '.join(FILTER_NAMES)})")
        out.append(makers[name]())
    return out


def _apply_filters(frame: Any, filters: list[Any]) -> Any:
    for f in filters:
        frame = f.process(frame)
    return frame


def _unpack(frame: Any, depth_scale_m: float) -> tuple[int, NDArray[np.uint16], Intrinsics]:
    """(stamp_ns, a copy of the depth image, intrinsics of this frame's profile)."""
    depth = np.array(frame.get_data(), dtype=np.uint16, copy=True)
    stamp_ns = int(round(frame.get_timestamp() * 1e6))
    units = frame.as_depth_frame().get_units() if frame.is_depth_frame() else depth_scale_m
    return stamp_ns, depth, _intrinsics_of(frame.get_profile(), units or depth_scale_m)


# --------------------------------------------------------------------------- writing


def write_recording(
    path: str | Path,
    frames: Iterable[tuple[int, NDArray[np.uint16]]],
    intrinsics: Intrinsics,
    fps: int = 30,
    device_name: str = "forkpath simulated D4xx",
) -> int:
    """Record (stamp_ns, depth uint16 (H, W)) frames into a new `.db3` file; returns the frame count.

    Refuses to overwrite an existing file. Stamps must increase; every frame must match the
    intrinsics' size. On a bad frame the partial file is removed and RecordingError raised. On Ctrl-C or SIGTERM
    (KeyboardInterrupt) the file is closed with the frames written so far, a whole shorter recording, and the
    interrupt raised again.
    """
    rs = _rs()
    p = Path(path)
    if p.suffix != ".db3":
        raise RecordingError(f"{p}: pyrealsense2 {rs.__version__} records only .db3 files")
    if p.exists():
        raise RecordingError(f"{p} exists; refusing to overwrite a recording")
    if not p.parent.is_dir():
        raise RecordingError(f"{p.parent} is not a directory")
    k = intrinsics
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, device_name)
    sensor = dev.add_sensor("Stereo Module")
    rs_k = rs.intrinsics()
    rs_k.width, rs_k.height = k.width_px, k.height_px
    rs_k.fx, rs_k.fy, rs_k.ppx, rs_k.ppy = k.fx_px, k.fy_px, k.cx_px, k.cy_px
    rs_k.model = rs.distortion.brown_conrady
    rs_k.coeffs = [0.0] * 5
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = rs.stream.depth, 0, 0
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = k.width_px, k.height_px, fps, 2, rs.format.z16
    stream.intrinsics = rs_k
    profile = sensor.add_video_stream(stream).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, k.depth_scale_m)
    recorder = rs.recorder(str(p), dev)
    sensor.open(profile)
    # The recorder taps the stream; nobody else needs the frames. A queue, not a Python callback: the SDK calls
    # the callback in this thread and swallows what it raises, Ctrl-C's KeyboardInterrupt included.
    sensor.start(rs.frame_queue(1))
    count, last_ns = 0, -1
    try:
        for stamp_ns, depth in frames:
            depth = np.ascontiguousarray(depth)
            if depth.dtype != np.uint16 or depth.shape != (k.height_px, k.width_px):
                raise RecordingError(
                    f"frame {count}: {depth.dtype} {depth.shape}, expected uint16 ({k.height_px}, {k.width_px})"
                )
            if int(stamp_ns) <= last_ns:
                raise RecordingError(f"frame {count}: stamp {stamp_ns} ns does not increase")
            last_ns = int(stamp_ns)
            f = rs.software_video_frame()
            f.pixels = depth
            f.bpp, f.stride = 2, 2 * k.width_px
            f.timestamp = stamp_ns / 1e6
            f.domain = rs.timestamp_domain.global_time
            f.frame_number = count
            f.depth_units = k.depth_scale_m
            f.profile = profile
            sensor.on_video_frame(f)
            count += 1
    except KeyboardInterrupt:
        _close_writer(sensor, recorder)
        raise
    except BaseException:
        _close_writer(sensor, recorder)
        p.unlink(missing_ok=True)
        raise
    _close_writer(sensor, recorder)
    return count


def recorded_frames(path: str | Path) -> int:
    """Depth frames in a .db3 recording (RecordingError if it is not a whole one)."""
    return _db3_frame_count(Path(path))


def _close_writer(sensor: Any, recorder: Any) -> None:
    sensor.stop()
    sensor.close()
    recorder.pause()  # flushes; dropping the last reference closes the file
    del recorder


# --------------------------------------------------------------------------- playback


class _DamagedDb3(RecordingError):
    """A .db3 whose SQLite file is damaged (truncated, torn): its readable part may still be salvaged."""


def _db3_frame_count(p: Path) -> int:
    """Depth image messages in a ROS 2 bag, checking the SQLite file is whole first."""
    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            check = con.execute("PRAGMA quick_check").fetchone()
            if check is None or check[0] != "ok":
                lines = [ln for ln in str(check[0] if check else "").splitlines() if ln and not ln.startswith("***")]
                raise _DamagedDb3(f"{p}: damaged recording (SQLite: {lines[0] if lines else 'no check result'})")
            rows = con.execute(
                "SELECT t.name, COUNT(m.id) FROM topics t LEFT JOIN messages m ON m.topic_id = t.id "
                "WHERE t.name LIKE '%/image/data%' GROUP BY t.id"
            ).fetchall()
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        if is_sqlite(p):
            raise _DamagedDb3(f"{p}: damaged recording (SQLite: {exc})") from None
        raise RecordingError(f"{p}: not a readable .db3 recording ({exc})") from None
    depth_rows = [n for name, n in rows if "Depth" in name]
    if not depth_rows:
        raise RecordingError(f"{p}: no depth stream in this recording")
    return int(depth_rows[0])


class Playback:
    """Iterate a recording's depth frames non-real-time: (stamp_ns, depth uint16 (H, W), intrinsics).

    Every frame comes out, in order, exactly as stored; the reader waits for the consumer. Use as
    a context manager or call `close()`; iterating again restarts from the first frame.
    `filters` (names from FILTER_NAMES) run the SDK's post-processing on each frame first.
    """

    def __init__(self, path: str | Path, filters: Iterable[str] = (), frame_timeout_s: float = 10.0) -> None:
        rs = _rs()
        self.path = Path(path)
        if self.path.suffix not in RECORDING_SUFFIXES:
            raise RecordingError(f"{self.path}: not a RealSense recording (expected {' or '.join(RECORDING_SUFFIXES)})")
        if not self.path.is_file():
            raise RecordingError(f"recording not found: {self.path}")
        self.frames_expected: int | None = None
        self.damage = ""  # a damaged .db3 plays the frames salvaged from it; this says what was lost
        self._salvage_dir: tempfile.TemporaryDirectory[str] | None = None
        play_path = self.path
        if self.path.suffix == ".db3":
            try:
                self.frames_expected = _db3_frame_count(self.path)
            except _DamagedDb3 as exc:
                play_path = self._salvage(str(exc))
        else:
            with self.path.open("rb") as fh:
                if not fh.read(13) == b"#ROSBAG V2.0\n":
                    raise RecordingError(f"{self.path}: not a ROS bag (bad header)")
        self._filter_names = list(filters)
        self._timeout_s = frame_timeout_s
        self._ctx = rs.context()
        try:
            self._device = self._ctx.load_device(str(play_path))
        except RuntimeError as exc:
            raise RecordingError(f"{self.path}: cannot open recording ({exc})") from None
        self._playback = self._device.as_playback()
        self._playback.set_real_time(False)
        self._sensor, self._profile = self._depth_stream()
        self.depth_scale_m = (
            _round_scale(self._sensor.as_depth_sensor().get_depth_scale()) if self._sensor.is_depth_sensor() else 0.001
        )
        self.intrinsics = _intrinsics_of(self._profile, self.depth_scale_m)
        self.fps = int(self._profile.fps())
        self._running = False
        self._closed = False
        self._closing = threading.Event()
        _OPEN_PLAYBACKS.add(self)

    def _salvage(self, why: str) -> Path:
        """Play the readable part of a damaged .db3: a copy in a temporary folder (never next to the input)."""
        self._salvage_dir = tempfile.TemporaryDirectory(prefix="forkpath-salvage-")
        copy = Path(self._salvage_dir.name) / "depth.db3"
        try:
            salvage_db3(self.path, copy)
            self.frames_expected = _db3_frame_count(copy)
        except (RecordingError, Db3Error) as exc:
            self._salvage_dir.cleanup()
            raise RecordingError(f"{why}; {exc}") from None
        if self.frames_expected == 0:
            self._salvage_dir.cleanup()
            raise RecordingError(f"{why}; no whole frame in its readable part")
        self.damage = f"{why}; {self.frames_expected} frames recovered from its readable part, the rest is lost"
        return copy

    def _depth_stream(self) -> tuple[Any, Any]:
        rs = _rs()
        for sensor in self._device.query_sensors():
            for prof in sensor.get_stream_profiles():
                if prof.stream_type() == rs.stream.depth and prof.format() == rs.format.z16:
                    return sensor, prof
        raise RecordingError(f"{self.path}: no Z16 depth stream in this recording")

    def __enter__(self) -> Playback:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[tuple[int, NDArray[np.uint16], Intrinsics]]:
        rs = _rs()
        if self._running:
            raise RecordingError("this Playback is already being iterated")
        if self._closed:
            raise RecordingError(f"{self.path}: this Playback is closed")
        filters = make_filters(self._filter_names)
        frames: queue.Queue[Any] = queue.Queue(maxsize=4)
        self._closing.clear()

        def put(item: Any) -> None:  # blocking put = back-pressure on the SDK's reader thread
            while not self._closing.is_set():
                try:
                    frames.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue

        def on_frame(frame: Any) -> None:
            try:
                put(_unpack(_apply_filters(frame, filters), self.depth_scale_m))
            except Exception as exc:  # delivered to the consumer instead of dying in the SDK thread
                put(exc)

        playing = threading.Event()

        def on_status(status: Any) -> None:
            # a 'stopped' left over from ending the previous iteration early arrives before 'playing'
            if status == rs.playback_status.playing:
                playing.set()
            elif status == rs.playback_status.stopped and playing.is_set():
                put(_END)

        self._playback.set_status_changed_callback(on_status)
        self._playback.seek(_timedelta0())
        self._sensor.open(self._profile)
        self._sensor.start(on_frame)
        self._running = True
        count = 0
        try:
            waited_s = 0.0
            while not self._closing.is_set():
                try:
                    item = frames.get(timeout=0.1)
                except queue.Empty:
                    waited_s += 0.1
                    if waited_s >= self._timeout_s:
                        raise RecordingError(
                            f"{self.path}: no frame for {self._timeout_s} s after frame {count}"
                        ) from None
                    continue
                waited_s = 0.0
                if item is _END:
                    break
                if isinstance(item, Exception):
                    raise RecordingError(f"{self.path}: frame {count}: {item}") from item
                count += 1
                yield item
            if self._closing.is_set():
                return
            if self.damage:
                raise RecordingError(self.damage)
            if self.frames_expected is not None and count != self.frames_expected:
                raise RecordingError(f"{self.path}: played {count} of {self.frames_expected} frames (truncated?)")
        finally:
            self._stop(frames)

    def _stop(self, frames: queue.Queue[Any]) -> None:
        if not self._running:
            return
        self._closing.set()  # unblocks a reader waiting on a full queue
        while True:
            try:
                frames.get_nowait()
            except queue.Empty:
                break
        try:
            self._sensor.stop()
            self._sensor.close()
        except RuntimeError:
            pass
        self._running = False
        if self._closed:
            self._release()

    def close(self) -> None:
        """Release the file (an iteration in progress ends at its next frame, and releases it then)."""
        self._closed = True
        self._closing.set()
        if not self._running:
            self._release()

    def _release(self) -> None:
        """Destroy the SDK's device now, in this thread: left to the interpreter's exit, its playback thread
        calls back into a Python that is shutting down and the process aborts ("exception not rethrown")."""
        self._sensor = self._profile = self._playback = self._device = self._ctx = None
        if self._salvage_dir is not None:
            self._salvage_dir.cleanup()


_OPEN_PLAYBACKS: weakref.WeakSet[Playback] = weakref.WeakSet()


@atexit.register
def _release_playbacks() -> None:
    """Playbacks never closed (a test's `list(Playback(f))`, an exception) are released before the interpreter
    shuts down, while their SDK threads can still call into Python; later they would abort the process."""
    for playback in list(_OPEN_PLAYBACKS):
        playback._closed = True
        playback._closing.set()
        if playback._running:  # a generator left suspended: stop its sensor here, it will never resume
            try:
                playback._playback.pause()  # no more frames or status changes while the sensor stops
                playback._sensor.stop()
                playback._sensor.close()
            except RuntimeError:
                pass
            playback._running = False
        playback._release()


def _timedelta0() -> Any:
    import datetime

    return datetime.timedelta(0)


# --------------------------------------------------------------------------- live camera


def connected_serials() -> list[str]:
    """Serial numbers of the RealSense cameras plugged in now."""
    rs = _rs()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


class LiveCamera:
    """A connected RealSense depth stream: size, rate and depth units from CameraConfig, with filters.

    `read(timeout_s)` gives (stamp_ns, depth uint16 (H, W), intrinsics); stamps use the camera's
    global time domain (host clock) where the device supports it.
    """

    def __init__(self, cfg: CameraConfig) -> None:
        rs = _rs()
        self.cfg = cfg
        ctx = rs.context()
        devices = list(ctx.query_devices())
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not devices:
            raise CameraNotFoundError("no RealSense camera connected")
        if cfg.serial and cfg.serial not in serials:
            raise CameraNotFoundError(f"camera {cfg.serial} not connected (found: {', '.join(serials)})")
        device = devices[serials.index(cfg.serial)] if cfg.serial else devices[0]
        depth_sensor = device.first_depth_sensor()
        if depth_sensor.supports(rs.option.depth_units):
            depth_sensor.set_option(rs.option.depth_units, cfg.depth_scale_m)
        if depth_sensor.supports(rs.option.global_time_enabled):
            depth_sensor.set_option(rs.option.global_time_enabled, 1.0)
        self.depth_scale_m = _round_scale(depth_sensor.get_depth_scale())
        self._filters = make_filters(cfg.filters)
        rs_cfg = rs.config()
        rs_cfg.enable_device(device.get_info(rs.camera_info.serial_number))
        rs_cfg.enable_stream(rs.stream.depth, cfg.width_px, cfg.height_px, rs.format.z16, cfg.fps)
        self._pipeline = rs.pipeline(ctx)
        try:
            profile = self._pipeline.start(rs_cfg)
        except RuntimeError as exc:
            raise RealSenseError(f"cannot start depth {cfg.width_px}x{cfg.height_px}@{cfg.fps}: {exc}") from None
        self.intrinsics = _intrinsics_of(profile.get_stream(rs.stream.depth), self.depth_scale_m)

    def read(self, timeout_s: float = 1.0) -> tuple[int, NDArray[np.uint16], Intrinsics]:
        try:
            frames = self._pipeline.wait_for_frames(int(math.ceil(timeout_s * 1000)))
        except RuntimeError as exc:
            raise RealSenseError(f"no depth frame within {timeout_s} s: {exc}") from None
        return _unpack(_apply_filters(frames.get_depth_frame(), self._filters), self.depth_scale_m)

    def __iter__(self) -> Iterator[tuple[int, NDArray[np.uint16], Intrinsics]]:
        while True:
            yield self.read()

    def close(self) -> None:
        try:
            self._pipeline.stop()
        except RuntimeError:
            pass

    def __enter__(self) -> LiveCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
