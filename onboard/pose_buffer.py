"""Pose buffer: time-ordered poses interpolated (position lerp, attitude slerp) to depth-frame stamps.

Pure code. Poses arrive in the pose source's clock; camera stamps are moved into it by adding
`camera_clock_offset_s`. A frame gets a pose only when poses bracket its stamp, each within
`pose_max_gap_s` of it: no extrapolation, so a frame newer than the newest pose waits (`PENDING`)
and one with no close pose is dropped and counted. Incoming poses that are non-finite, not newer
than the previous one, or imply a jump faster than `pose_max_speed_m_s` are rejected and counted;
`RESET_AFTER_JUMPS` consecutive jumps are taken as a VIO reset: the buffer restarts from the new pose
and `resets` tells the owner to clear its map.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from enum import Enum

import numpy as np

from common.config import MapConfig
from common.frames import PoseNED, quat_slerp

RESET_AFTER_JUMPS = 10


class Lookup(Enum):
    OK = "ok"
    PENDING = "pending"  # newer than every pose but still within the gap: ask again later
    DROPPED = "dropped"  # no pose close enough, and none will come


class PoseBuffer:
    """Bounded buffer of (stamp_ns, PoseNED) with interpolation to camera stamps."""

    def __init__(
        self,
        max_gap_s: float = 0.05,
        camera_clock_offset_s: float = 0.0,
        max_speed_m_s: float = 10.0,
        capacity: int = 2000,
    ) -> None:
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.offset_ns = int(round(camera_clock_offset_s * 1e9))
        self.max_speed_m_s = max_speed_m_s
        self._stamps: deque[int] = deque(maxlen=capacity)
        self._poses: deque[PoseNED] = deque(maxlen=capacity)
        self.counters: Counter[str] = Counter()
        self._jumps_in_a_row = 0
        self.resets = 0

    @staticmethod
    def from_config(cfg: MapConfig) -> PoseBuffer:
        return PoseBuffer(cfg.pose_max_gap_s, cfg.camera_clock_offset_s, cfg.pose_max_speed_m_s)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def newest_stamp_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    @property
    def newest(self) -> PoseNED | None:
        return self._poses[-1] if self._poses else None

    def add(self, stamp_ns: int, pose: PoseNED) -> bool:
        """Append a pose; returns False (and counts why) if it is rejected."""
        values = (pose.north_m, pose.east_m, pose.down_m, *pose.q_wxyz)
        if not all(math.isfinite(v) for v in values) or not 0.9 < math.sqrt(sum(q * q for q in pose.q_wxyz)) < 1.1:
            self.counters["pose_rejected_nonfinite"] += 1
            return False
        if self._stamps and stamp_ns <= self._stamps[-1]:
            self.counters["pose_rejected_backwards"] += 1
            return False
        if self._poses:
            last = self._poses[-1]
            dt_s = (stamp_ns - self._stamps[-1]) * 1e-9
            dist_m = float(np.linalg.norm(pose.position - last.position))
            if dist_m > self.max_speed_m_s * dt_s + 0.05:  # 5 cm slack for VIO jitter at high rates
                self._jumps_in_a_row += 1
                self.counters["pose_rejected_jump"] += 1
                if self._jumps_in_a_row < RESET_AFTER_JUMPS:
                    return False
                self._stamps.clear()
                self._poses.clear()
                self.resets += 1
                self.counters["pose_resets"] += 1
        self._jumps_in_a_row = 0
        self._stamps.append(stamp_ns)
        self._poses.append(pose)
        self.counters["pose_accepted"] += 1
        return True

    def lookup(self, camera_stamp_ns: int) -> tuple[Lookup, PoseNED | None]:
        """Pose at a camera stamp (camera clock), interpolated between the bracketing poses."""
        t = camera_stamp_ns + self.offset_ns
        if not self._stamps or t > self._stamps[-1]:
            newest = self.newest_stamp_ns
            if newest is not None and t - newest > self.max_gap_ns:
                return Lookup.DROPPED, None
            return Lookup.PENDING, None
        stamps = self._stamps
        i = bisect.bisect_left(stamps, t)
        if stamps[i] == t:
            return Lookup.OK, self._poses[i]
        if i == 0:
            return Lookup.DROPPED, None
        t0, t1 = stamps[i - 1], stamps[i]
        if t - t0 > self.max_gap_ns or t1 - t > self.max_gap_ns:
            return Lookup.DROPPED, None
        return Lookup.OK, interpolate(self._poses[i - 1], self._poses[i], (t - t0) / (t1 - t0))

    def pose_at(self, camera_stamp_ns: int) -> PoseNED | None:
        """Like lookup() but final: PENDING counts as dropped. Counts frames matched and dropped."""
        status, pose = self.lookup(camera_stamp_ns)
        self.counters["frames_posed" if status is Lookup.OK else "frames_dropped_no_pose"] += 1
        return pose


def interpolate(a: PoseNED, b: PoseNED, t: float) -> PoseNED:
    """Pose a fraction t in [0, 1] of the way from a to b: linear position, slerp attitude."""
    p = a.position + t * (b.position - a.position)
    q = quat_slerp(np.asarray(a.q_wxyz), np.asarray(b.q_wxyz), t)
    return PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
