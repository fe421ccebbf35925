"""`forkpath sim`: the CLI verbs, and the closed loop over real Zenoh on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import POSE, SIM_DEPTH, SIM_STATE, DepthFrame, Header, VehicleState
from common.net import free_port as _free_port
from common.realsense import Playback
from common.transport import Transport, loopback_pair_configs
from common.tum import read_tum
from sim.depth_camera import DepthCamera
from sim.recording import RecordError
from sim.sim_node import ClosedLoop
from sim.world import load_world
from sim.world_gen import generate_world

SMALL = ["--set", "camera.width_px=64", "--set", "camera.height_px=48", "--set", "camera.fps=10",
         "--set", "sim.vio_hz=30"]


class TestCli:
    def test_record(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "rec"
        argv = ["sim", "record", "--out", str(out), "--world", "maze", "--seed", "3", "--route", "left,straight",
                "--duration", "1.0", *SMALL]
        assert main(argv) == 0
        assert "wrote 11 depth frames" in capsys.readouterr().out
        assert len(list(Playback(out / "depth.db3"))) == 11
        assert len(read_tum(out / "vio.tum")) == 31
        assert load_world(out / "world.yaml").route == ["left", "straight"]
        assert main(argv) == 2  # refuses to overwrite
        assert "refusing to overwrite" in capsys.readouterr().err

    def test_record_along_csv_path(self, tmp_path: Path) -> None:
        (tmp_path / "p.csv").write_text("# north,east\n0.5,0\n3.5,0\n")
        argv = ["sim", "record", "--out", str(tmp_path / "r"), "--world", "test_room", "--path",
                str(tmp_path / "p.csv"), *SMALL]
        assert main(argv) == 0
        truth = read_tum(tmp_path / "r" / "truth.tum")
        assert truth.positions[-1][:2] == pytest.approx([3.5, 0.0], abs=0.05)  # last 30 Hz sample

    @pytest.mark.parametrize("extra, message", [
        (["--world", "nowhere"], "neither a kind"),
        (["--world", "corridor_L", "--route", "straight"], "cannot be passed"),
        (["--world", "corridor_L", "--path", "/nonexistent.csv"], "path file"),
        (["--world", "corridor_L", "--set", "camera.preset=d999"], "preset"),
    ])
    def test_record_user_errors(self, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                message: str) -> None:
        code = main(["sim", "record", "--out", str(tmp_path / "r"), *extra, *SMALL])
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err

    def test_worlds_verbs(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["sim", "worlds", "list"]) == 0
        listed = capsys.readouterr().out
        assert "corridor_X" in listed and "test_room" in listed
        assert main(["sim", "worlds", "generate", "rooms", "--seed", "2", "--out", str(tmp_path / "w.yaml")]) == 0
        assert np.array_equal(load_world(tmp_path / "w.yaml").occupancy(1.0, 0.1)[0],
                              generate_world("rooms", 2).occupancy(1.0, 0.1)[0])
        assert main(["sim", "worlds", "generate", "rooms", "--out", str(tmp_path / "w.yaml")]) == 2
        png = tmp_path / "w.png"
        assert main(["sim", "worlds", "show", str(tmp_path / "w.yaml"), "--png", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def test_no_verb(self, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["sim"]) == 2
        assert "choose a verb" in capsys.readouterr().err


def test_closed_loop_over_zenoh(tmp_path: Path) -> None:
    """True states in on sim/state; depth frames of the world from that pose and VIO poses come out,
    and the flight is recorded."""
    test_cfg, sim_transport_cfg = loopback_pair_configs(_free_port())
    cfg = Config()
    cfg.transport = sim_transport_cfg
    cfg.camera = dataclasses.replace(cfg.camera, width_px=64, height_px=48, fps=10)
    cfg.sim = dataclasses.replace(cfg.sim, vio_hz=40.0)
    world = generate_world("corridor_L", 1)
    truth = PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)
    depth: list[DepthFrame] = []
    poses: list[VehicleState] = []
    with Transport(test_cfg) as tester, Transport(sim_transport_cfg) as sim_transport:
        tester.subscribe(SIM_DEPTH, lambda m: depth.append(m))  # type: ignore[arg-type]
        tester.subscribe(POSE, lambda m: poses.append(m))  # type: ignore[arg-type]
        loop = ClosedLoop(cfg, world, sim_transport, record_dir=tmp_path / "rec")
        runner = threading.Thread(target=loop.run, kwargs={"duration_s": 60.0})
        runner.start()
        try:
            stamp0 = 7_000_000_000
            deadline = time.monotonic() + 30.0
            i = 0
            while (len(depth) < 3 or len(poses) < 10) and time.monotonic() < deadline:
                state = VehicleState(Header("drone1", i, stamp0 + i * 20_000_000), truth.position, np.zeros(3),
                                     np.asarray(truth.q_wxyz))
                tester.publish(SIM_STATE, state)
                i += 1
                time.sleep(0.02)
        finally:
            loop.stop()
            runner.join(timeout=15.0)
    assert not runner.is_alive()
    assert len(depth) >= 3 and len(poses) >= 10
    cam = DepthCamera(world, dataclasses.replace(cfg.camera, noise=False), body_from_camera(0.0))
    clean = cam.render(truth)
    frame = depth[-1]
    assert frame.depth.shape == (48, 64) and frame.fx_px == cam.intrinsics.fx_px
    both = (clean > 0) & (frame.depth > 0)
    assert both.mean() > 0.5 and np.median(np.abs(clean[both].astype(float) - frame.depth[both])) < 50
    stamps = [p.header.stamp_ns for p in poses]
    assert stamps == sorted(stamps) and stamps[0] >= stamp0  # the autopilot's clock, increasing
    assert max(np.linalg.norm(p.position_ned_m - truth.position) for p in poses) < 0.2
    played = list(Playback(tmp_path / "rec" / "depth.db3"))
    assert len(played) == loop.counts["depth"] == loop.counts["recorded"]
    published = {m.header.stamp_ns: m.depth for m in depth}
    assert all(np.array_equal(published[s], d) for s, d, _k in played if s in published)
    assert len(read_tum(tmp_path / "rec" / "vio.tum")) == loop.counts["pose"]
    with pytest.raises(RecordError, match="refusing"):
        ClosedLoop(cfg, world, None, record_dir=tmp_path / "rec")
