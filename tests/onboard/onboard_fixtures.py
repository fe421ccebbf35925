"""Shared helpers for the onboard tests: loopback Zenoh pairs, small recordings, a fake autopilot."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from common.config import CameraConfig, SimConfig, TransportConfig
from common.frames import PoseNED
from common.net import free_port
from common.realsense import Intrinsics, write_recording
from common.transport import Transport, loopback_pair_configs

INTR = Intrinsics(848, 480, 425.0, 425.0, 423.5, 239.5, 0.001)


@contextmanager
def loopback_pair(drone_id: str = "drone1") -> Iterator[tuple[Transport, Transport, TransportConfig]]:
    """Two real Zenoh peers on 127.0.0.1 (a listens, b connects), plus a third config that connects to a."""
    port = free_port()
    a_cfg, b_cfg = loopback_pair_configs(port)
    a_cfg.drone_id = b_cfg.drone_id = drone_id
    a, b = Transport(a_cfg), Transport(b_cfg)
    try:
        yield a, b, TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], drone_id=drone_id)
    finally:
        a.close()
        b.close()


def wall_frames(n: int, start_ns: int = 1_000_000_000, period_ns: int = 33_333_333) -> list[tuple[int, np.ndarray]]:
    """n frames of a flat wall whose distance grows 1 cm per frame (distinct, checkable content)."""
    return [
        (start_ns + k * period_ns, np.full((INTR.height_px, INTR.width_px), 2000 + 10 * k, np.uint16)) for k in range(n)
    ]


def write_wall_recording(path: Path, n: int) -> list[tuple[int, np.ndarray]]:
    frames = wall_frames(n)
    assert write_recording(path, frames, INTR) == n
    return frames


def record_corridor(out: Path, duration_s: float = 1.0, fps: int = 15) -> dict[str, object]:
    """A real simulated log (`forkpath sim record` layout) flying 0.8 m/s into an L corridor."""
    from sim.recording import ScriptedPath, record_log
    from sim.world_gen import generate_world

    world = generate_world("corridor_L", 3)
    path = ScriptedPath(np.asarray(world.centerline_ne), 0.8, 1.0)
    return record_log(world, path, out, CameraConfig(fps=fps), SimConfig(), duration_s=duration_s)


class FakeAutopilot:
    """Speaks real MAVLink 2 (pymavlink) as system 1 / component 1: heartbeat, local position, attitude.

    Flies north at 0.5 m/s from (1, 2, -1) facing east. Enough for MAVSDK telemetry, not for flying.
    """

    def __init__(self, port: int, rate_hz: float = 30.0) -> None:
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self._conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.rate_hz = rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def truth(self, t_s: float) -> PoseNED:
        return PoseNED.from_yaw(1.0 + 0.5 * t_s, 2.0, -1.0, np.pi / 2)

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            t = time.monotonic() - t0
            if k % int(self.rate_hz) == 0:
                self._conn.mav.heartbeat_send(2, 12, 1, 0, 3)
            p = self.truth(t)
            q = p.q_wxyz
            self._conn.mav.local_position_ned_send(int(t * 1000), p.north_m, p.east_m, p.down_m, 0.5, 0.0, 0.0)
            self._conn.mav.attitude_quaternion_send(int(t * 1000), q[0], q[1], q[2], q[3], 0.0, 0.0, 0.0)
            k += 1
            self._stop.wait(1.0 / self.rate_hz)

    def __enter__(self) -> FakeAutopilot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._conn.close()
