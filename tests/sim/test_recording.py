"""TUM files, scripted paths and the recorder: logs play back through pyrealsense2 and are reproducible."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from common.config import CameraConfig, SimConfig
from common.frames import body_from_camera
from common.realsense import Playback
from sim.depth_camera import DepthCamera
from sim.recording import RecordError, ScriptedPath, TumError, read_tum, record_log, write_tum
from sim.world import load_world
from sim.world_gen import generate_world

SMALL_CAM = CameraConfig(width_px=64, height_px=48, fps=10)
FAST_SIM = SimConfig(vio_hz=50.0, seed=3)


class TestTum:
    def test_round_trip(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        stamps = np.cumsum(rng.integers(1, 10**8, 50)) + 1_700_000_000_123_456_789
        pos = rng.normal(0, 10, (50, 3))
        q = rng.normal(size=(50, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        write_tum(tmp_path / "t.tum", stamps, pos, q)
        back = read_tum(tmp_path / "t.tum")
        assert np.array_equal(back.stamps_ns, stamps)  # nanoseconds exact, even for epoch stamps
        assert np.allclose(back.positions, pos, atol=1e-9) and np.allclose(back.quats_wxyz, q, atol=1e-8)
        first = (tmp_path / "t.tum").read_text().splitlines()[1].split()
        assert float(first[7]) == pytest.approx(q[0, 0], abs=1e-8)  # qw last, as TUM wants

    def test_reads_other_tools_files(self, tmp_path: Path) -> None:
        (tmp_path / "evo.txt").write_text("# from evo\n\n1.5 1 2 3 0 0 0 1\n1.6e0 1 2 3 0 0 0.7071068 0.7071068\n")
        t = read_tum(tmp_path / "evo.txt")
        assert t.stamps_ns.tolist() == [1_500_000_000, 1_600_000_000]
        assert np.allclose(t.quats_wxyz[0], [1, 0, 0, 0]) and t.pose(1).yaw_rad == pytest.approx(math.pi / 2)
        rows = list(t)
        assert rows[1][0] == 1_600_000_000 and rows[1][1].east_m == 2.0

    @pytest.mark.parametrize("line, match", [
        ("1.0 1 2 3 0 0 0", "expected 8 fields"),
        ("1.0 1 2 x 0 0 0 1", "not numbers"),
        ("1.0 1 2 nan 0 0 0 1", "NaN"),
        ("1.0 1 2 3 0 0 0 2", "quaternion norm"),
        ("0.5 1 2 3 0 0 0 1", "does not increase"),
        ("-1 1 2 3 0 0 0 1", "not numbers|increase"),
    ])
    def test_malformed_lines(self, tmp_path: Path, line: str, match: str) -> None:
        (tmp_path / "bad.tum").write_text(f"1.0 0 0 0 0 0 0 1\n{line}\n")
        with pytest.raises(TumError, match=match) as info:
            read_tum(tmp_path / "bad.tum")
        assert "bad.tum:2" in str(info.value)

    def test_empty_and_missing(self, tmp_path: Path) -> None:
        (tmp_path / "empty.tum").write_text("# nothing\n")
        with pytest.raises(TumError, match="no poses"):
            read_tum(tmp_path / "empty.tum")
        with pytest.raises(TumError, match="not found"):
            read_tum(tmp_path / "none.tum")
        with pytest.raises(TumError):
            write_tum(tmp_path / "x.tum", [2, 1], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2)


class TestScriptedPath:
    def test_speed_and_yaw(self) -> None:
        path = ScriptedPath(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]), speed_m_s=2.0, height_m=1.2)
        assert path.duration_s == pytest.approx(4.0)
        p = path.pose_at(1.0)
        assert (p.north_m, p.east_m, p.down_m) == pytest.approx((2.0, 0.0, -1.2))
        assert p.yaw_rad == pytest.approx(0.0)
        assert path.pose_at(3.0).yaw_rad == pytest.approx(math.pi / 2)  # heading east on the second leg
        assert 0.1 < path.pose_at(2.0).yaw_rad < math.pi / 2 - 0.1  # the corner is turned smoothly
        end = path.pose_at(100.0)
        assert (end.north_m, end.east_m) == pytest.approx((4.0, 4.0))

    def test_bad_paths(self) -> None:
        with pytest.raises(RecordError):
            ScriptedPath(np.array([[0.0, 0.0]]), 1.0, 1.0)
        with pytest.raises(RecordError):
            ScriptedPath(np.array([[0.0, 0.0], [0.0, 0.0]]), 1.0, 1.0)
        with pytest.raises(RecordError):
            ScriptedPath(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.0, 1.0)


def _record(world_seed: int, out: Path, sim: SimConfig = FAST_SIM) -> dict:
    world = generate_world("corridor_L", world_seed)
    path = ScriptedPath(world.centerline_ne, 1.0, 1.0)
    return record_log(world, path, out, SMALL_CAM, sim, duration_s=1.5)


class TestRecorder:
    def test_log_plays_back_and_matches(self, tmp_path: Path) -> None:
        meta = _record(1, tmp_path / "rec")
        out = tmp_path / "rec"
        assert sorted(p.name for p in out.iterdir()) == ["depth.db3", "meta.json", "truth.tum", "vio.tum", "world.yaml"]
        assert json.loads((out / "meta.json").read_text())["frames"] == meta["frames"] == 16
        frames = list(Playback(out / "depth.db3"))
        assert len(frames) == 16
        vio, truth = read_tum(out / "vio.tum"), read_tum(out / "truth.tum")
        assert len(vio) == len(truth) == 76 and np.array_equal(vio.stamps_ns, truth.stamps_ns)
        # depth and VIO share one clock: every 5th VIO stamp is a depth stamp (50 Hz vs 10 Hz)
        assert [f[0] for f in frames] == vio.stamps_ns[::5].tolist()
        err = np.linalg.norm(vio.positions - truth.positions, axis=1)
        assert 0.0 < err.max() < 0.2
        # the stored frames are the camera's view of the stored world from the true poses
        world = load_world(out / "world.yaml")
        cam = DepthCamera(world, dataclasses.replace(SMALL_CAM, noise=False), body_from_camera(0.0))
        k = frames[0][2]
        assert k == cam.intrinsics
        clean = cam.render(truth.pose(0))
        both = (clean > 0) & (frames[0][1] > 0)
        assert both.mean() > 0.5
        assert np.median(np.abs(clean[both].astype(float) - frames[0][1][both])) < 30  # mm, noise only

    def test_same_seed_same_log(self, tmp_path: Path) -> None:
        _record(2, tmp_path / "a")
        _record(2, tmp_path / "b")
        _record(2, tmp_path / "c", dataclasses.replace(FAST_SIM, seed=4))
        a, b, c = (list(Playback(tmp_path / n / "depth.db3")) for n in "abc")
        assert all(np.array_equal(x[1], y[1]) and x[0] == y[0] for x, y in zip(a, b, strict=True))
        assert not all(np.array_equal(x[1], y[1]) for x, y in zip(a, c, strict=True))
        for name in ("vio.tum", "truth.tum", "world.yaml", "meta.json"):
            assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
        assert (tmp_path / "a" / "vio.tum").read_text() != (tmp_path / "c" / "vio.tum").read_text()

    def test_refuses_to_overwrite(self, tmp_path: Path) -> None:
        out = tmp_path / "rec"
        out.mkdir()
        (out / "keep.txt").write_text("precious")
        with pytest.raises(RecordError, match="refusing"):
            _record(1, out)
        assert [p.name for p in out.iterdir()] == ["keep.txt"]

    def test_bad_rates(self, tmp_path: Path) -> None:
        with pytest.raises(RecordError, match="vio_hz"):
            _record(1, tmp_path / "r", dataclasses.replace(FAST_SIM, vio_hz=5.0))
