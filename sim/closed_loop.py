"""The simulator's closed loop: the mock autopilot's true state in, depth frames and VIO poses out.

Subscribes to `sim/state` and publishes depth frames on `sim/depth` at camera.fps and noisy VIO poses
on `pose` at sim.vio_hz. Their stamps are the true state's stamp plus the time since it arrived, so
both share the autopilot's clock. With a `record_dir` the flight is also written as a recording
folder like `forkpath sim record`'s.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import POSE, SIM_DEPTH, SIM_STATE, DepthFrame, Header, VehicleState
from sim.depth_camera import DepthCamera
from sim.recording import check_output_dir
from sim.vio import VioNoise, VioSimulator
from sim.world import World, save_world

if TYPE_CHECKING:
    from common.transport import Transport

log = logging.getLogger("forkpath.sim")
# The mock autopilot rests a landed vehicle with its origin on the floor (down 0); a real camera is
# mounted above the feet. Rendered from inside the floor plane the camera would see nothing at all.
CAMERA_MIN_HEIGHT_M = 0.1


class ClosedLoopError(ValueError):
    """A closed loop that cannot run with this config."""


class ClosedLoop:
    """Depth and VIO from the latest true state; `stop()` ends both loops. Counters in `counts`."""

    def __init__(self, cfg: Config, world: World, transport: Transport, record_dir: str | Path | None = None) -> None:
        if not 1.0 <= cfg.sim.vio_hz <= 1000.0 or not 1 <= cfg.camera.fps <= 120:
            raise ClosedLoopError("sim.vio_hz must be in 1..1000 and camera.fps in 1..120")
        self.cfg = cfg
        self.world = world
        self.record_dir = check_output_dir(record_dir) if record_dir is not None else None
        self._frames: queue.Queue[tuple[int, np.ndarray] | None] = queue.Queue()
        self._poses: list[tuple[int, PoseNED, PoseNED]] = []  # stamp, truth, VIO estimate
        self.transport = transport
        self.camera = DepthCamera(
            world, cfg.camera, body_from_camera(cfg.camera.pitch_rad), nthreads=cfg.sim.render_threads
        )
        s = cfg.sim
        self.vio = VioSimulator(
            VioNoise(s.vio_noise_m, s.vio_noise_rad, s.vio_drift_m_per_sqrt_s, s.vio_drift_rad_per_sqrt_s),
            np.random.default_rng([s.seed, 2]),
        )
        self.rng = np.random.default_rng([s.seed, 1])
        self.counts = {"states": 0, "depth": 0, "pose": 0, "late_depth": 0}
        self._latest: tuple[VehicleState, float] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._last_stamp = {"depth": -1, "pose": -1}

    def on_state(self, msg: VehicleState) -> None:
        with self._lock:
            self._latest = (msg, time.monotonic())
            self.counts["states"] += 1

    def _now(self, topic: str) -> tuple[PoseNED, np.ndarray, int] | None:
        """Truth extrapolated to now with its velocity, and its stamp in the autopilot's clock."""
        with self._lock:
            latest = self._latest
        if latest is None:
            return None
        msg, arrival = latest
        dt = time.monotonic() - arrival
        stamp = max(msg.header.stamp_ns + int(dt * 1e9), self._last_stamp[topic] + 1)
        self._last_stamp[topic] = stamp
        p = msg.position_ned_m + msg.velocity_ned_m_s * dt
        q = msg.q_wxyz / np.linalg.norm(msg.q_wxyz)
        pose = PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
        return pose, msg.velocity_ned_m_s, stamp

    def _loop(self, rate_hz: float, step: Any, name: str) -> None:
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                step()
            except Exception:  # keep simulating; a failure is logged, not fatal
                log.exception("sim %s step failed", name)
            next_t += period
            now = time.monotonic()
            if next_t < now:  # fell behind (slow render): skip missed ticks instead of bursting
                if name == "depth":
                    self.counts["late_depth"] += 1
                next_t = now
            self._stop.wait(next_t - now)

    def _depth_step(self) -> None:
        state = self._now("depth")
        if state is None:
            return
        pose, _vel, stamp = state
        if pose.down_m > -CAMERA_MIN_HEIGHT_M:  # landed: the camera sits above the floor, not in its plane
            pose = PoseNED(pose.north_m, pose.east_m, -CAMERA_MIN_HEIGHT_M, pose.q_wxyz)
        depth = self.camera.render(pose, self.rng if self.cfg.camera.noise else None)
        k = self.camera.intrinsics
        msg = DepthFrame(
            Header(self.cfg.transport.drone_id, self.counts["depth"], stamp),
            depth,
            k.fx_px,
            k.fy_px,
            k.cx_px,
            k.cy_px,
            k.depth_scale_m,
        )
        self.transport.publish(SIM_DEPTH, msg)
        self.counts["depth"] += 1
        if self.record_dir is not None:
            self._frames.put((stamp, depth))

    def _pose_step(self) -> None:
        state = self._now("pose")
        if state is None:
            return
        pose, vel, stamp = state
        est = self.vio.measure(pose, stamp)
        msg = VehicleState(
            Header(self.cfg.transport.drone_id, self.counts["pose"], stamp),
            est.position,
            np.asarray(vel, dtype=np.float64),
            np.asarray(est.q_wxyz),
        )
        self.transport.publish(POSE, msg)
        self.counts["pose"] += 1
        if self.record_dir is not None:
            self._poses.append((stamp, pose, est))

    def run(self, duration_s: float | None = None) -> dict[str, int]:
        """Subscribe and simulate until `stop()` or `duration_s`; returns the counters."""
        self.transport.subscribe(SIM_STATE, self.on_state)
        writer = self._start_writer() if self.record_dir is not None else None
        threads = [
            threading.Thread(
                target=self._loop,
                args=(float(self.cfg.camera.fps), self._depth_step, "depth"),
                daemon=True,
                name="sim-depth",
            ),
            threading.Thread(
                target=self._loop, args=(self.cfg.sim.vio_hz, self._pose_step, "pose"), daemon=True, name="sim-vio"
            ),
        ]
        for t in threads:
            t.start()
        try:
            self._stop.wait(duration_s)
        finally:  # Ctrl-C too: stop the loops and close the recording so no data is lost
            self._stop.set()
            for t in threads:
                t.join(timeout=10.0)
            if writer is not None:
                self._finish_recording(writer)
        return dict(self.counts)

    def _start_writer(self) -> threading.Thread:
        """Depth frames go to the RealSense recorder as they are made (an interactive flight's log)."""
        from common.realsense import write_recording

        assert self.record_dir is not None
        self.record_dir.mkdir(parents=True, exist_ok=True)

        def frames() -> Any:
            while (item := self._frames.get()) is not None:
                yield item

        def write() -> None:
            assert self.record_dir is not None
            self.counts["recorded"] = write_recording(
                self.record_dir / "depth.db3", frames(), self.camera.intrinsics, fps=self.cfg.camera.fps
            )

        writer = threading.Thread(target=write, daemon=True, name="sim-recorder")
        writer.start()
        return writer

    def _finish_recording(self, writer: threading.Thread) -> None:
        from sim.recording import write_poses

        assert self.record_dir is not None
        self._frames.put(None)
        writer.join(timeout=60.0)
        if self._poses:
            write_poses(
                self.record_dir, [p[0] for p in self._poses], [p[1] for p in self._poses], [p[2] for p in self._poses]
            )
        save_world(self.world, self.record_dir / "world.yaml")
        meta = {
            "depth": "depth.db3",
            "vio": "vio.tum",
            "truth": "truth.tum",
            "world": "world.yaml",
            "frames": self.counts.get("recorded", 0),
            "poses": len(self._poses),
            "source": "closed loop",
            "intrinsics": dataclasses.asdict(self.camera.intrinsics),
            "body_from_camera": self.camera.body_from_camera.tolist(),
            "camera": dataclasses.asdict(self.cfg.camera),
            "sim": dataclasses.asdict(self.cfg.sim),
        }
        (self.record_dir / "meta.json").write_text(json.dumps(meta, indent=2))

    def stop(self) -> None:
        self._stop.set()
