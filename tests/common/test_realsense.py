"""RealSense adapter against the real pyrealsense2: write .db3, play .db3 and .bag bit-exact, broken files."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from common.config import CameraConfig
from common.realsense import (
    CameraNotFoundError,
    Intrinsics,
    LiveCamera,
    Playback,
    RealSenseError,
    RecordingError,
    connected_serials,
    make_filters,
    write_recording,
)

HERE = Path(__file__).parent
BAG = HERE / "data" / "realsense_v255.bag"
K = Intrinsics(64, 48, 50.25, 50.5, 31.5, 23.75, 0.001)


def _fixture_module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("bag_fixture", HERE / "make_realsense_bag_fixture.py")
    assert spec is not None and spec.loader is not None
    source = (HERE / "make_realsense_bag_fixture.py").read_text()
    module = importlib.util.module_from_spec(spec)
    # only the constants and expected_frame(): run the file's text without its SDK import
    exec(compile(source.replace("import pyrealsense2 as rs", ""), str(spec.origin), "exec"), module.__dict__)
    return module


def _frames(n: int, seed: int = 0, k: Intrinsics = K) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        (1_000_000_000 + i * 33_333_333, rng.integers(0, 65536, (k.height_px, k.width_px), dtype=np.uint16))
        for i in range(n)
    ]


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[tuple[int, np.ndarray]]]:
    frames = _frames(12)
    path = tmp_path / "depth.db3"
    assert write_recording(path, iter(frames), K, fps=30) == 12
    return path, frames


class TestRoundTrip:
    def test_every_frame_bit_exact(self, recording: tuple[Path, list]) -> None:
        path, frames = recording
        with Playback(path) as pb:
            assert pb.frames_expected == 12 and pb.fps == 30
            got = list(pb)
        assert len(got) == len(frames)
        for (stamp, depth, k), (want_stamp, want) in zip(got, frames, strict=True):
            assert stamp == want_stamp
            assert depth.dtype == np.uint16 and np.array_equal(depth, want)
            assert k.width_px == 64 and k.height_px == 48 and k.depth_scale_m == 0.001
            assert (k.fx_px, k.fy_px, k.cx_px, k.cy_px) == (50.25, 50.5, 31.5, 23.75)

    def test_other_depth_units(self, tmp_path: Path) -> None:
        k = dataclasses.replace(K, depth_scale_m=0.0001)
        write_recording(tmp_path / "a.db3", iter(_frames(2, k=k)), k)
        pb = Playback(tmp_path / "a.db3")
        assert pb.depth_scale_m == 0.0001 and pb.intrinsics == k
        assert all(frame[2].depth_scale_m == 0.0001 for frame in pb)

    def test_slow_consumer_and_replay(self, recording: tuple[Path, list]) -> None:
        path, frames = recording
        pb = Playback(path)
        it = iter(pb)
        first = [next(it) for _ in range(3)]  # stop early: the reader must not hang
        it.close()
        again = list(pb)
        assert [f[0] for f in first] == [f[0] for f in frames[:3]]
        assert len(again) == 12 and np.array_equal(again[-1][1], frames[-1][1])

    def test_close_ends_iteration(self, recording: tuple[Path, list]) -> None:
        path, _ = recording
        pb = Playback(path, frame_timeout_s=30.0)
        got = []
        for frame in pb:
            got.append(frame)
            pb.close()  # e.g. from another thread on shutdown: ends without an error
        assert len(got) == 1

    def test_filters_run_in_playback(self, recording: tuple[Path, list]) -> None:
        path, _ = recording
        got = list(Playback(path, filters=["decimation"]))
        assert len(got) == 12
        assert got[0][1].shape == (24, 32) and got[0][2].width_px == 32  # decimation halves size and intrinsics
        with pytest.raises(RealSenseError, match="unknown filter"):
            make_filters(["blur"])


class TestBag:
    def test_v255_bag_plays_bit_exact(self) -> None:
        fx = _fixture_module()
        pb = Playback(BAG)
        assert pb.intrinsics == Intrinsics(fx.WIDTH, fx.HEIGHT, 50.5, 50.5, 31.5, 23.5, 0.001)
        got = list(pb)
        assert len(got) == fx.FRAMES
        for i, (stamp, depth, _k) in enumerate(got):
            assert stamp == fx.STAMP0_NS + i * fx.PERIOD_NS
            assert np.array_equal(depth, fx.expected_frame(i))

    @pytest.mark.parametrize("frac", [0.3, 0.95])
    def test_truncated_bag(self, tmp_path: Path, frac: float) -> None:
        data = BAG.read_bytes()
        (tmp_path / "t.bag").write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(RecordingError):
            list(Playback(tmp_path / "t.bag", frame_timeout_s=5.0))


class TestBadFiles:
    @pytest.mark.parametrize("frac", [0.2, 0.9, 0.999])
    def test_truncated_db3(self, recording: tuple[Path, list], frac: float) -> None:
        path, _ = recording
        data = path.read_bytes()
        cut = path.with_name("cut.db3")
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(RecordingError, match="cut.db3"):
            list(Playback(cut, frame_timeout_s=5.0))

    @pytest.mark.parametrize("frac", [0.2, 0.55, 0.9, 0.999])
    def test_a_cut_db3_plays_the_frames_before_the_cut_then_says_what_was_lost(
        self, tmp_path: Path, frac: float
    ) -> None:
        """A recording cut at an arbitrary byte (a copy stopped short, a recorder killed): its whole frames play,
        bit-exact and in order, then RecordingError says the rest is lost. The cut file is only read."""
        frames = _frames(60, seed=3)
        path = tmp_path / "depth.db3"
        write_recording(path, iter(frames), K)
        data = path.read_bytes()
        cut = tmp_path / "cut.db3"
        cut.write_bytes(data[: int(len(data) * frac)])
        before = cut.read_bytes()
        got: list[tuple[int, np.ndarray, Intrinsics]] = []
        pb = Playback(cut, frame_timeout_s=5.0)
        with pytest.raises(RecordingError, match="frames recovered from its readable part, the rest is lost"):
            got.extend(pb)
        pb.close()
        assert pb.damage and pb.frames_expected == len(got)
        assert 0 < len(got) < 60 and len(got) >= int(60 * frac) - 10, len(got)  # ~ what the cut kept
        for (stamp, depth, _k), (want_stamp, want) in zip(got, frames, strict=False):
            assert stamp == want_stamp and np.array_equal(depth, want)
        assert cut.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["cut.db3", "depth.db3"]

    def test_a_cut_that_leaves_no_whole_frame_is_an_error(self, recording: tuple[Path, list]) -> None:
        path, _ = recording
        cut = path.with_name("head.db3")
        cut.write_bytes(path.read_bytes()[:5000])  # the schema and the topics, no frame
        with pytest.raises(RecordingError, match="head.db3"):
            Playback(cut)

    def test_a_playback_left_mid_recording_does_not_abort_the_interpreter(
        self, recording: tuple[Path, list], tmp_path: Path
    ) -> None:
        """Stopped after two frames and never closed (an exception, a Ctrl-C): the SDK's playback thread must be
        gone before the interpreter shuts down, or the process aborts with "FATAL: exception not rethrown"."""
        import subprocess
        import sys

        path, _ = recording
        code = (
            "from common.realsense import Playback\n"
            f"frames = iter(Playback({str(path)!r}))\n"
            "next(frames); next(frames)\n"
            "print('left', flush=True)\n"
        )
        for _ in range(3):  # it aborted 3 of 3 times
            done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
            assert done.returncode == 0 and "left" in done.stdout and "FATAL" not in done.stderr, done.stderr

    def test_garbage(self, tmp_path: Path) -> None:
        for name in ("junk.db3", "junk.bag"):
            (tmp_path / name).write_bytes(b"not a recording at all" * 10)
            with pytest.raises(RecordingError):
                Playback(tmp_path / name)
        (tmp_path / "x.mp4").write_bytes(b"")
        with pytest.raises(RecordingError, match="not a RealSense recording"):
            Playback(tmp_path / "x.mp4")
        with pytest.raises(RecordingError, match="not found"):
            Playback(tmp_path / "missing.db3")

    def test_sqlite_without_depth(self, tmp_path: Path) -> None:
        import sqlite3

        con = sqlite3.connect(tmp_path / "empty.db3")
        con.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT)")
        con.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER)")
        con.commit()
        con.close()
        with pytest.raises(RecordingError, match="no depth stream"):
            Playback(tmp_path / "empty.db3")


class TestWriterRefuses:
    def test_overwrite(self, recording: tuple[Path, list]) -> None:
        path, frames = recording
        before = path.read_bytes()
        with pytest.raises(RecordingError, match="refusing to overwrite"):
            write_recording(path, iter(frames), K)
        assert path.read_bytes() == before

    def test_bag_suffix(self, tmp_path: Path) -> None:
        with pytest.raises(RecordingError, match=r"\.db3"):
            write_recording(tmp_path / "a.bag", iter(_frames(1)), K)

    @pytest.mark.parametrize("bad", ["shape", "dtype", "stamp"])
    def test_bad_frames_leave_no_file(self, tmp_path: Path, bad: str) -> None:
        frames = _frames(3)
        if bad == "shape":
            frames[1] = (frames[1][0], frames[1][1][:10])
        elif bad == "dtype":
            frames[1] = (frames[1][0], frames[1][1].astype(np.float32))
        else:
            frames[2] = (frames[0][0], frames[2][1])
        with pytest.raises(RecordingError, match="frame"):
            write_recording(tmp_path / "b.db3", iter(frames), K)
        assert not (tmp_path / "b.db3").exists()


def test_live_camera_absent() -> None:
    if connected_serials():
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(CameraNotFoundError):
        LiveCamera(CameraConfig())
