"""Depth sources: recorded playback (real pyrealsense2), the simulator over real Zenoh, a missing camera."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import CameraConfig
from common.messages import SIM_DEPTH, DepthFrame, Header
from common.net import wait_until
from common.realsense import Intrinsics
from onboard.depth_sources import (
    BagDepthSource,
    DepthSample,
    DepthSourceError,
    LiveDepthSource,
    PlaybackDepthSource,
    ZenohDepthSource,
    frame_fits,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from onboard_fixtures import INTR, loopback_pair, write_wall_recording  # noqa: E402


class TestPlayback:
    def test_every_frame_in_order_bit_exact(self, tmp_path: Path) -> None:
        frames = write_wall_recording(tmp_path / "wall.db3", 6)
        with PlaybackDepthSource(tmp_path / "wall.db3") as src:
            got = list(src)
        assert [s.stamp_ns for s in got] == [t for t, _ in frames]
        assert all(np.array_equal(s.depth, d) for s, (_, d) in zip(got, frames, strict=True))
        assert got[0].intrinsics.width_px == 848 and got[0].intrinsics.fx_px == pytest.approx(INTR.fx_px)
        assert src.finished and src.counters["frames_read"] == 6

    def test_realtime_paces_by_stamps(self, tmp_path: Path) -> None:
        write_wall_recording(tmp_path / "wall.db3", 4)  # 3 periods of 33 ms
        t0 = time.monotonic()
        with PlaybackDepthSource(tmp_path / "wall.db3", realtime=True) as src:
            assert len(list(src)) == 4
        assert time.monotonic() - t0 >= 0.09

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(DepthSourceError, match="not found"):
            PlaybackDepthSource(tmp_path / "nope.db3")

    def test_garbage_file(self, tmp_path: Path) -> None:
        bad = tmp_path / "bad.db3"
        bad.write_bytes(b"this is not a recording" * 100)
        with pytest.raises(DepthSourceError):
            PlaybackDepthSource(bad)

    def test_wrong_suffix(self, tmp_path: Path) -> None:
        bad = tmp_path / "depth.png"
        bad.write_bytes(b"\x89PNG")
        with pytest.raises(DepthSourceError, match="RealSense recording"):
            PlaybackDepthSource(bad)

    def test_truncated_file_is_an_error_or_counted(self, tmp_path: Path) -> None:
        good = tmp_path / "wall.db3"
        write_wall_recording(good, 6)
        data = good.read_bytes()
        cut = tmp_path / "cut.db3"
        cut.write_bytes(data[: len(data) * 2 // 3])
        try:
            src = PlaybackDepthSource(cut)
        except DepthSourceError as exc:
            assert str(exc)  # a clear message, no crash
            return
        with src:
            n = len(list(src))
        assert src.finished and (n < 6 or src.counters["recording_errors"] == 1)


class TestZenoh:
    def test_frames_from_the_simulator_topic(self) -> None:
        with loopback_pair() as (a, b, _):
            src = ZenohDepthSource(b)
            depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)

            def frame(seq: int) -> DepthFrame:
                return DepthFrame(Header("drone1", seq, 1000 + seq), depth, 40.0, 41.0, 31.5, 23.5, 0.001)

            got: list[DepthSample] = []

            def publish_and_read(seq: int) -> bool:
                a.publish(SIM_DEPTH, frame(seq))
                sample = src.read(0.05)
                if sample is not None:
                    got.append(sample)
                return any(g.stamp_ns == 1000 + seq for g in got)

            assert wait_until(lambda: publish_and_read(0))  # routes appear asynchronously
            a.publish_raw("forkpath/drone1/sim/depth", b"garbage")  # rejected by the transport, source unaffected
            assert wait_until(lambda: publish_and_read(99))
            s = got[0]
            assert np.array_equal(s.depth, depth)
            assert (s.intrinsics.width_px, s.intrinsics.height_px, s.intrinsics.fy_px) == (64, 48, 41.0)
            assert wait_until(lambda: b.rejected["sim/depth"] >= 1)

    def test_slow_consumer_drops_oldest_and_counts(self) -> None:
        with loopback_pair() as (a, b, _):
            src = ZenohDepthSource(b, queue_size=2)
            depth = np.zeros((8, 8), np.uint16)
            seq = iter(range(10**6))
            assert wait_until(
                lambda: (
                    a.publish(SIM_DEPTH, DepthFrame(Header("drone1", next(seq), 1), depth, 5.0, 5.0, 3.5, 3.5, 0.001)),
                    src.counters["frames_dropped_slow_consumer"] >= 3,
                )[1]
            )
            assert src.read(1.0) is not None


def test_no_camera_is_a_clear_error() -> None:
    # the real SDK with no device attached (CI, this machine): a typed error, not a crash
    with pytest.raises(DepthSourceError, match="RealSense"):
        LiveDepthSource(CameraConfig(serial="000000000000"))


def test_bag_depth_source_reads_a_ros2_bag_and_counts_what_it_skips(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "common"))
    from rosbag_fixtures import write_bag

    intr = Intrinsics(424, 240, 220.0, 220.0, 211.5, 119.5, 0.001)
    frames = [(1_000_000_000 + k * 33_333_333, np.full((240, 424), 1500 + k, np.uint16)) for k in range(3)]
    bag = write_bag(tmp_path / "bag", frames, intr, [], raw_images=None)
    with BagDepthSource(bag) as src:
        got = list(src)
        assert src.finished and src.counters["frames_read"] == 3 and src.frames_expected == 3
    assert [s.stamp_ns for s in got] == [s for s, _ in frames] and got[2].depth[0, 0] == 1502
    assert got[0].intrinsics == intr and all(frame_fits(s) for s in got)
    with pytest.raises(DepthSourceError, match="no depth image topic"):
        BagDepthSource(write_bag(tmp_path / "empty", [], intr, []))
