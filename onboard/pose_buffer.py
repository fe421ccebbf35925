"""Pose buffer: time-ordered poses interpolated (position lerp, attitude slerp) to depth-frame stamps.

Pure code. Poses arrive in the pose source's clock; camera stamps are moved into it by adding
`camera_clock_offset_s`. A frame gets a pose when poses bracket its stamp, each within
`pose_max_gap_s` of it (0: `AUTO_GAP_PERIODS` periods of the poses' own median rate, so a 15 Hz
trajectory bridges its 67 ms and a 200 Hz one does not bridge a 50 ms hole). A frame newer than the
newest pose by at most `pose_extrapolate_s` takes the pose extrapolated from the newest two (constant
velocity and turn rate: a frame one 30 Hz pose period past it at 5 m/s^2 is 5 mm off, where waiting for the
next pose costs the whole period in latency); newer than that it waits (`PENDING`), and one with no
close pose is dropped and counted.
Incoming poses that are non-finite, not newer than the previous one, or imply a jump faster than
`pose_max_speed_m_s` are rejected and counted; `RESET_AFTER_JUMPS` consecutive jumps are taken as a
VIO reset: the buffer restarts from the new pose and `resets` tells the owner to clear its map.
`diagnose` explains dropped frames from the stamps and names the setting that would map them.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

from common.config import MapConfig
from common.frames import PoseNED, quat_slerp

RESET_AFTER_JUMPS = 10
AUTO_GAP_PERIODS = 2.0  # interpolate across one missing pose, not across a hole
AUTO_GAP_FALLBACK_S = 0.05  # the automatic gap before two poses have arrived
END_HOLD_MAX_NS = 10_000_000  # a frame up to 10 ms (and 1/8 gap) beyond the first / last pose holds it
RATE_WINDOW = 64  # pose intervals the automatic gap's median rate is taken over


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
        extrapolate_s: float = 0.0,
    ) -> None:
        self.auto_gap = max_gap_s <= 0
        self.extrapolate_ns = int(round(max(0.0, extrapolate_s) * 1e9))
        self._fixed_gap_ns = int(max_gap_s * 1e9)
        self._periods_ns: deque[int] = deque(maxlen=RATE_WINDOW)
        self._auto_gap_ns: int | None = None
        self.offset_ns = int(round(camera_clock_offset_s * 1e9))
        self.max_speed_m_s = max_speed_m_s
        self._stamps: deque[int] = deque(maxlen=capacity)
        self._poses: deque[PoseNED] = deque(maxlen=capacity)
        self.counters: Counter[str] = Counter()
        self._jumps_in_a_row = 0
        self.resets = 0

    @staticmethod
    def from_config(cfg: MapConfig, capacity: int = 2000) -> PoseBuffer:
        return PoseBuffer(
            cfg.pose_max_gap_s, cfg.camera_clock_offset_s, cfg.pose_max_speed_m_s, capacity, cfg.pose_extrapolate_s
        )

    @property
    def max_gap_ns(self) -> int:
        """The gap in force: the configured one, or AUTO_GAP_PERIODS median pose periods."""
        if not self.auto_gap:
            return self._fixed_gap_ns
        if self._auto_gap_ns is None:
            if not self._periods_ns:
                return int(AUTO_GAP_FALLBACK_S * 1e9)
            self._auto_gap_ns = int(AUTO_GAP_PERIODS * float(np.median(np.asarray(self._periods_ns))))
        return self._auto_gap_ns

    @property
    def max_gap_s(self) -> float:
        return self.max_gap_ns * 1e-9

    @property
    def rate_hz(self) -> float:
        """Median rate of the accepted poses (0 before two)."""
        return 1e9 / float(np.median(np.asarray(self._periods_ns))) if self._periods_ns else 0.0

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
        if self._stamps:
            self._periods_ns.append(stamp_ns - self._stamps[-1])
            self._auto_gap_ns = None
        self._stamps.append(stamp_ns)
        self._poses.append(pose)
        self.counters["pose_accepted"] += 1
        return True

    def lookup(self, camera_stamp_ns: int) -> tuple[Lookup, PoseNED | None]:
        """Pose at a camera stamp (camera clock), interpolated between the bracketing poses (or extrapolated
        from the newest two, at most `extrapolate_ns` past the newest, when they are no more than a gap apart)."""
        t = camera_stamp_ns + self.offset_ns
        if not self._stamps or t > self._stamps[-1]:
            newest = self.newest_stamp_ns
            if newest is not None and t - newest > self.max_gap_ns:
                return Lookup.DROPPED, None
            if newest is not None and len(self._stamps) >= 2 and t - newest <= self.extrapolate_ns:
                t0 = self._stamps[-2]
                if newest - t0 <= self.max_gap_ns:
                    self.counters["frames_extrapolated"] += 1
                    return Lookup.OK, interpolate(self._poses[-2], self._poses[-1], (t - t0) / (newest - t0))
            return Lookup.PENDING, None
        stamps = self._stamps
        i = bisect.bisect_left(stamps, t)
        if stamps[i] == t:
            return Lookup.OK, self._poses[i]
        if i == 0:
            if stamps[0] - t <= self.end_hold_ns:
                return Lookup.OK, self._poses[0]
            return Lookup.DROPPED, None
        t0, t1 = stamps[i - 1], stamps[i]
        if t - t0 > self.max_gap_ns or t1 - t > self.max_gap_ns:
            return Lookup.DROPPED, None
        return Lookup.OK, interpolate(self._poses[i - 1], self._poses[i], (t - t0) / (t1 - t0))

    @property
    def end_hold_ns(self) -> int:
        """A frame this close before the first pose (or, when final, after the last) takes that pose."""
        return min(self.max_gap_ns // 8, END_HOLD_MAX_NS)

    def pose_at(self, camera_stamp_ns: int) -> PoseNED | None:
        """Like lookup() but final: PENDING counts as dropped, except within end_hold_ns of the newest pose.
        Counts frames matched and dropped."""
        status, pose = self.lookup(camera_stamp_ns)
        newest = self.newest_stamp_ns
        if status is Lookup.PENDING and newest is not None:
            if camera_stamp_ns + self.offset_ns - newest <= self.end_hold_ns:
                status, pose = Lookup.OK, self.newest
        self.counters["frames_posed" if status is Lookup.OK else "frames_dropped_no_pose"] += 1
        return pose


def interpolate(a: PoseNED, b: PoseNED, t: float) -> PoseNED:
    """Pose a fraction t of the way from a to b: linear position, slerp attitude (t > 1 goes on past b at the same
    velocity and turn rate)."""
    p = a.position + t * (b.position - a.position)
    q = quat_slerp(np.asarray(a.q_wxyz), np.asarray(b.q_wxyz), t)
    return PoseNED(float(p[0]), float(p[1]), float(p[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


# --------------------------------------------------------------------------- why frames found no pose

NICE_GAPS_S = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)


@dataclass
class PoseDiagnosis:
    """Why frames found no pose, from the stamps alone, and what setting would change it."""

    frames: int
    dropped: int
    gap_s: float
    pose_rate_hz: float
    offset_to_frames_s: float  # median (nearest pose stamp - frame stamp), after camera_clock_offset_s
    outside_span: int  # dropped frames before the first or after the last pose
    suggested_gap_s: float | None  # a map.pose_max_gap_s that bridges the dropped frames inside the span
    clock_offset_s: float | None  # a camera_clock_offset_s when the clocks clearly disagree (starts aligned)

    def message(self, pose_name: str = "poses") -> str:
        """One sentence: how many, why, and the --set that would map them."""
        text = (
            f"{self.dropped} of {self.frames} frames had no pose within {self.gap_s:.3g} s "
            f"({pose_name} {self.pose_rate_hz:.1f} Hz, {self.offset_to_frames_s:.3f} s offset to the frames)"
        )
        fixes = []
        if self.clock_offset_s is not None:
            fixes.append(
                f"the clocks disagree ({self.outside_span} frames outside the poses' time span): if camera and "
                f"poses started together use --set map.camera_clock_offset_s={self.clock_offset_s:.6g}"
            )
        elif self.outside_span:
            fixes.append(f"{self.outside_span} frames lie before the first or after the last pose")
        if self.suggested_gap_s is not None:
            fixes.append(f"use --set map.pose_max_gap_s={self.suggested_gap_s:g}")
        return text + (": " + "; ".join(fixes) if fixes else "")


def diagnose(
    frame_stamps_ns: list[int], dropped_stamps_ns: list[int], pose_stamps_ns: list[int], gap_s: float, offset_s: float
) -> PoseDiagnosis:
    """Explain the dropped frames (camera stamps) against the pose stamps (pose clock)."""
    poses = np.asarray(pose_stamps_ns, dtype=np.int64)
    offset_ns = int(round(offset_s * 1e9))
    frames = np.asarray(frame_stamps_ns, dtype=np.int64) + offset_ns
    dropped = np.asarray(dropped_stamps_ns, dtype=np.int64) + offset_ns
    rate_hz = 1e9 / float(np.median(np.diff(poses))) if len(poses) > 1 else 0.0
    if len(poses) == 0:
        return PoseDiagnosis(len(frames), len(dropped), gap_s, 0.0, 0.0, len(dropped), None, None)
    nearest = _nearest(poses, frames)
    offset_to_frames_s = float(np.median(nearest - frames)) * 1e-9 if len(frames) else 0.0
    hold_ns = min(int(gap_s * 1e9) // 8, END_HOLD_MAX_NS)  # as PoseBuffer.end_hold_ns
    outside = (dropped < poses[0] - hold_ns) | (dropped > poses[-1] + hold_ns)
    inside = dropped[~outside]
    suggested = None
    if len(inside):
        i = np.clip(np.searchsorted(poses, inside), 1, len(poses) - 1)
        needed_s = float(np.max(np.maximum(inside - poses[i - 1], poses[i] - inside))) * 1e-9
        suggested = next((g for g in NICE_GAPS_S if g >= needed_s * 1.05 and g > gap_s), None)
    clock = None
    all_outside = (frames < poses[0]) | (frames > poses[-1])
    if len(frames) and np.mean(all_outside) > 0.5:
        clock = offset_s + float(poses[0] - frames[0]) * 1e-9
    return PoseDiagnosis(
        len(frames), len(dropped), gap_s, rate_hz, offset_to_frames_s, int(np.sum(outside)), suggested, clock
    )


def _nearest(sorted_stamps: np.ndarray, t: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(sorted_stamps, t), 1, max(len(sorted_stamps) - 1, 1))
    lo = sorted_stamps[np.minimum(i - 1, len(sorted_stamps) - 1)]
    hi = sorted_stamps[np.minimum(i, len(sorted_stamps) - 1)]
    return np.where(np.abs(t - lo) <= np.abs(hi - t), lo, hi)
