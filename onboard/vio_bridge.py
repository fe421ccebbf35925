"""VIO bridge: an external VIO pose stream forwarded to the flight controller as external vision.

Indoors PX4 has no GPS: EKF2 holds position only while it fuses an external-vision (EV) source,
MAVLink ODOMETRY (frame MAV_FRAME_LOCAL_FRD, child MAV_FRAME_BODY_FRD, estimator type VIO) at
30-50 Hz. `VioBridge` is the pure part: it takes poses from any pose source (Zenoh `pose` from an
external VIO process, a T265-style tracking stream, a file), checks them and hands out at most one
`VisionOdometry` per forward tick (`vio.forward_hz`); `forward_vio()` sends them through the
flight's MavsdkLink (MAVSDK Mocap `set_odometry`).

Rules (and why):
- frames: poses are local NED / body FRD with the VIO's origin and heading, so they go out as
  LOCAL_FRD (PX4 with EKF2_EV_CTRL yaw fusion takes the VIO's heading as its own); the quaternion
  is body FRD -> local, as PX4's mavlink receiver reads it; velocity is rotated into body FRD;
- stamps: the pose's own stamp (host wall clock) converted to the host monotonic clock, which is
  MAVSDK's steady clock (MAVSDK shifts it into the autopilot's clock when it can);
- covariances: diagonal from `vio.*_std_m`, in MAVLink's 21-element upper-right triangle;
- a pose is sent once, never repeated: when the VIO stops, the stream stops (PX4 then dead-reckons
  and, after EKF2_NOAID_TOUT, fails safe) rather than freezing the drone at the last pose;
- a pose older than `vio.max_age_s` is not sent (stale); stamps that do not increase, and stamps
  more than 50 ms in the future (a wrong clock, which would otherwise block every later pose), are dropped;
- a jump (a step larger than `max_jump_m + max_speed_m_s * dt`) stops forwarding: EKF2 would
  either reject it at its gate or follow it into a wall. After `recover_samples` consistent poses
  forwarding resumes with the reset counter incremented, so EKF2 resets to the new frame cleanly;
- the arrival rate over the last second is measured (`rate_hz()`), `vio.min_rate_hz` is the check.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.config import VioConfig
from common.frames import PoseNED, quat_to_matrix
from onboard.mavsdk_link import MavsdkLink, MavsdkLinkError, VisionOdometry

log = logging.getLogger("forkpath.onboard.vio")

RATE_WINDOW_S = 1.0
FUTURE_TOLERANCE_S = 0.05  # poses stamped later than now by more than this come from a wrong clock


def diagonal_urt(variances: tuple[float, ...]) -> tuple[float, ...]:
    """A 6x6 diagonal covariance as MAVLink's row-major upper-right triangle (21 values)."""
    out: list[float] = []
    for row in range(6):
        for col in range(row, 6):
            out.append(variances[row] if row == col else 0.0)
    return tuple(out)


def wall_to_monotonic_us(stamp_ns: int) -> int:
    """A host wall-clock stamp (time.time_ns) in the host monotonic clock, microseconds."""
    return (stamp_ns - (time.time_ns() - time.monotonic_ns())) // 1000


@dataclass(frozen=True)
class _Sample:
    stamp_ns: int
    pose: PoseNED
    velocity_ned_m_s: tuple[float, float, float] | None


class VioBridge:
    """Checks VIO poses and hands out what to forward. `on_pose` from any thread, `next_odometry` from one."""

    def __init__(self, cfg: VioConfig) -> None:
        self.cfg = cfg
        self.counters: Counter[str] = Counter()
        self.reset_counter = 0
        self.jumped = False
        self._lock = threading.Lock()
        self._latest: _Sample | None = None
        self._previous: _Sample | None = None
        self._sent_stamp_ns = -1
        self._consistent = 0
        self._arrivals: deque[float] = deque()
        self.last_sent_monotonic_s = -math.inf
        pos_var, ang_var, vel_var = cfg.position_std_m**2, cfg.angle_std_rad**2, cfg.velocity_std_m_s**2
        self._pose_cov = diagonal_urt((pos_var, pos_var, pos_var, ang_var, ang_var, ang_var))
        self._vel_cov = diagonal_urt((vel_var, vel_var, vel_var, math.nan, math.nan, math.nan))

    # ------------------------------------------------------------------ input

    def on_pose(self, stamp_ns: int, pose: PoseNED, velocity_ned_m_s: tuple[float, float, float] | None = None) -> None:
        """A pose from the VIO (stamp: host wall clock, ns)."""
        position = (pose.north_m, pose.east_m, pose.down_m)
        if not all(math.isfinite(v) for v in (*position, *pose.q_wxyz)):
            self.counters["vio_not_finite"] += 1
            return
        if abs(math.hypot(*pose.q_wxyz) - 1.0) > 0.1:  # not a rotation: a broken VIO, never forwarded
            self.counters["vio_bad_quaternion"] += 1
            return
        if (stamp_ns - time.time_ns()) * 1e-9 > FUTURE_TOLERANCE_S:  # a wrong clock: never let it block later poses
            self.counters["vio_from_future"] += 1
            return
        with self._lock:
            self.counters["vio_received"] += 1
            self._arrivals.append(time.monotonic())
            previous = self._previous
            if previous is not None and stamp_ns <= previous.stamp_ns:
                self.counters["vio_backwards"] += 1
                return
            sample = _Sample(stamp_ns, pose, velocity_ned_m_s)
            self._previous = sample
            if previous is not None and self._is_jump(previous, sample):
                if not self.jumped:
                    log.warning("VIO jumped: forwarding to the flight controller stopped")
                self.counters["vio_jumps"] += 1
                self.jumped = True
                self._consistent = 0
                return
            if self.jumped:
                self._consistent += 1
                if self._consistent < self.cfg.recover_samples:
                    return
                self.jumped = False
                self.reset_counter = (self.reset_counter + 1) % 256
                self.counters["vio_resets"] += 1
                log.warning("VIO consistent again: forwarding resumed, reset counter %d", self.reset_counter)
            self._latest = sample

    def _is_jump(self, a: _Sample, b: _Sample) -> bool:
        dt_s = (b.stamp_ns - a.stamp_ns) * 1e-9
        step = math.dist((a.pose.north_m, a.pose.east_m, a.pose.down_m), (b.pose.north_m, b.pose.east_m, b.pose.down_m))
        return step > self.cfg.max_jump_m + self.cfg.max_speed_m_s * dt_s

    # ------------------------------------------------------------------ output

    def rate_hz(self) -> float:
        now = time.monotonic()
        with self._lock:
            while self._arrivals and self._arrivals[0] < now - RATE_WINDOW_S:
                self._arrivals.popleft()
            return len(self._arrivals) / RATE_WINDOW_S

    def latest(self) -> tuple[int, PoseNED] | None:
        with self._lock:
            return (self._latest.stamp_ns, self._latest.pose) if self._latest is not None else None

    def next_odometry(self, now_ns: int | None = None) -> VisionOdometry | None:
        """The newest pose not sent yet, if it is fresh and the stream is healthy; else None."""
        now = time.time_ns() if now_ns is None else now_ns
        with self._lock:
            sample = self._latest
            if self.jumped or sample is None or sample.stamp_ns <= self._sent_stamp_ns:
                self.counters["vio_ticks_without_pose"] += 1
                return None
            if (now - sample.stamp_ns) * 1e-9 > self.cfg.max_age_s:
                self.counters["vio_stale"] += 1
                return None
            self._sent_stamp_ns = sample.stamp_ns
        return self._odometry(sample)

    def _odometry(self, s: _Sample) -> VisionOdometry:
        q = s.pose.q_wxyz
        velocity_body: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        vel_cov: tuple[float, ...] | None = None
        if s.velocity_ned_m_s is not None and all(math.isfinite(v) for v in s.velocity_ned_m_s):
            body = quat_to_matrix(np.asarray(q, dtype=np.float64)).T @ np.asarray(s.velocity_ned_m_s)
            velocity_body = (float(body[0]), float(body[1]), float(body[2]))
            vel_cov = self._vel_cov
        return VisionOdometry(
            time_usec=max(wall_to_monotonic_us(s.stamp_ns), 1),
            position_m=(s.pose.north_m, s.pose.east_m, s.pose.down_m),
            q_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            velocity_body_m_s=velocity_body,
            pose_covariance=self._pose_cov,
            velocity_covariance=vel_cov,
            reset_counter=self.reset_counter,
            quality_percent=0,
        )


def bridge_from_zenoh(cfg: VioConfig, transport: Any) -> VioBridge:
    """A bridge fed by an external VIO process publishing VehicleState on `forkpath/<drone>/pose`."""
    from common.messages import POSE, VehicleState

    bridge = VioBridge(cfg)

    def on_state(msg: VehicleState) -> None:
        p, q, v = msg.position_ned_m, msg.q_wxyz, msg.velocity_ned_m_s
        pose = PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
        bridge.on_pose(msg.header.stamp_ns, pose, (float(v[0]), float(v[1]), float(v[2])))

    transport.subscribe(POSE, on_state)
    return bridge


async def forward_vio(link: MavsdkLink, bridge: VioBridge) -> None:
    """Send the bridge's poses at vio.forward_hz until cancelled; link errors are counted, not fatal."""
    period_s = 1.0 / bridge.cfg.forward_hz
    next_s = time.monotonic()
    while True:
        ev = bridge.next_odometry()
        if ev is not None:
            try:
                await link.send_vision_odometry(ev)
                bridge.counters["vio_forwarded"] += 1
                bridge.last_sent_monotonic_s = time.monotonic()
            except MavsdkLinkError as exc:
                bridge.counters["vio_send_errors"] += 1
                log.debug("VIO forward failed: %s", exc)
        next_s = max(next_s + period_s, time.monotonic())
        await asyncio.sleep(max(0.0, next_s - time.monotonic()))
