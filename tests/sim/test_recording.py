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
from common.tum import read_tum
from sim.depth_camera import DepthCamera
from sim.recording import RecordError, ScriptedPath, record_log
from sim.world import load_world
from sim.world_gen import generate_world

SMALL_CAM = CameraConfig(width_px=64, height_px=48, fps=10)
FAST_SIM = SimConfig(vio_hz=50.0, seed=3)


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
