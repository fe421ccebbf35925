"""The simulator's closed loop over real Zenoh on 127.0.0.1: true state in, depth and VIO out, recorded."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import POSE, SIM_DEPTH, SIM_STATE, DepthFrame, Header, VehicleState
from common.net import free_port as _free_port
from common.realsense import Playback
from common.transport import Transport, loopback_pair_configs
from common.tum import read_tum
from sim.closed_loop import ClosedLoop, ClosedLoopError
from sim.depth_camera import DepthCamera
from sim.recording import RecordError
from sim.world_gen import generate_world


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
                state = VehicleState(
                    Header("drone1", i, stamp0 + i * 20_000_000), truth.position, np.zeros(3), np.asarray(truth.q_wxyz)
                )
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


def test_rates_out_of_range_are_refused(tmp_path: Path) -> None:
    cfg = Config()
    cfg.sim = dataclasses.replace(cfg.sim, vio_hz=5000.0)
    with pytest.raises(ClosedLoopError, match="vio_hz"):
        ClosedLoop(cfg, generate_world("corridor_L", 0), None)  # type: ignore[arg-type]
