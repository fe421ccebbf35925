"""The mock autopilot's position estimate, after PX4's EKF2 with external vision (EV) and no GPS.

With GPS enabled (EKF2_GPS_CTRL bit 0, PX4's default) the estimate is the true state, as before.
With EKF2_GPS_CTRL 0 the horizontal position (and the height when EKF2_HGT_REF is 3, vision) comes
only from the EV samples the autopilot receives (ODOMETRY / VISION_POSITION_ESTIMATE):

- each sample is placed at its own time (`timestamp_sample` minus EKF2_EV_DELAY, like EKF2's delayed
  horizon) and compared with the estimate at that time, kept in a short history;
- EKF2_EV_CTRL picks what is fused: bit 0 horizontal position, bit 1 vertical position, bit 2
  velocity (accepted, counted; the mock's velocity is the IMU's), bit 3 yaw (else the magnetometer);
- the innovation is gated (EKF2_EVP_GATE standard deviations of EV variance, from the message's
  covariance lower-bounded by EKF2_EVP_NOISE, or the parameter alone with EKF2_EV_NOISE_MD 1) and
  fused as a per-axis Kalman update of the estimate's error; the first sample and every change of
  the sample's reset counter reset the estimate to the EV, as EKF2 does;
- between samples the error random-walks (SIM_EKF_RW, the inertial dead reckoning's drift);
- the horizontal position is valid while it was aided within EKF2_NOAID_TOUT (EKF2's inertial
  dead-reckoning limit); the commander's position-loss failsafe reads that.

The estimate is kept as an error on top of the true state (estimate = truth + error): pure, one
object per vehicle, driven by the autopilot loop thread.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, replace

import numpy as np

from common.frames import wrap_angle_rad
from sim.autopilot.dynamics import RigidState, Target
from sim.autopilot.params import Params

HISTORY_S = 0.6  # EKF2's observation buffer: samples older than this (after the delay) are dropped
FUTURE_TOLERANCE_S = 0.05  # samples stamped later than now by more than this are wrong clocks: dropped
EV_POS_H, EV_POS_V, EV_VEL, EV_YAW = 1, 2, 4, 8  # EKF2_EV_CTRL bits
HGT_REF_VISION = 3  # EKF2_HGT_REF
PROCESS_VAR_M2_S = 0.05**2  # growth of the estimate's position variance per second without aiding
# MAVLink ESTIMATOR_STATUS flags
ATTITUDE, VEL_HORIZ, VEL_VERT, POS_HORIZ_REL, POS_HORIZ_ABS, POS_VERT_ABS, POS_VERT_AGL, CONST_POS = (
    1,
    2,
    4,
    8,
    16,
    32,
    64,
    128,
)


@dataclass(frozen=True)
class EvSample:
    """One external-vision sample as PX4's mavlink receiver hands it to EKF2."""

    time_s: float  # autopilot boot time of the measurement (before EKF2_EV_DELAY)
    position_m: np.ndarray  # x, y, z in the EV's local frame (FRD or NED)
    yaw_rad: float  # NaN = no orientation
    position_var_m2: np.ndarray  # per axis; NaN = unknown
    yaw_var_rad2: float
    reset_counter: int
    quality: int  # -1 failed, 0 unknown, 1..100


class Estimator:
    """EKF2-like estimate of one vehicle: `update()` once per step, `fuse()` per EV sample."""

    def __init__(self, params: Params, seed: int = 0) -> None:
        self.params = params
        self.counters: Counter[str] = Counter()
        self._rng = np.random.default_rng([seed, 26])
        self.error_m = np.zeros(3)
        self.yaw_error_rad = 0.0
        self._var_m2 = np.full(3, 1e4)
        self._yaw_var = 1.0
        self._history: deque[tuple[float, np.ndarray, float]] = deque()
        self._reset_counter: int | None = None
        self.last_xy_fusion_s = -math.inf
        self.last_z_fusion_s = -math.inf
        self.last_ev_s = -math.inf  # any EV sample received (fused or not)
        self.xy_resets = 0
        self._now_s = 0.0

    # ------------------------------------------------------------------ configuration

    @property
    def gps(self) -> bool:
        """GPS position fusion on (EKF2_GPS_CTRL bit 0): the mock's GPS is perfect, so is the estimate."""
        return int(self.params["EKF2_GPS_CTRL"]) & 1 == 1

    @property
    def ev_ctrl(self) -> int:
        return int(self.params["EKF2_EV_CTRL"])

    @property
    def vision_height(self) -> bool:
        return int(self.params["EKF2_HGT_REF"]) == HGT_REF_VISION and bool(self.ev_ctrl & EV_POS_V)

    # ------------------------------------------------------------------ state

    def xy_valid(self, now_s: float | None = None) -> bool:
        if self.gps:
            return True
        now = self._now_s if now_s is None else now_s
        return now - self.last_xy_fusion_s <= self.params["EKF2_NOAID_TOUT"] * 1e-6

    def ev_fused(self, now_s: float | None = None, within_s: float = 0.5) -> bool:
        """Horizontal EV position fused within the last `within_s` seconds."""
        now = self._now_s if now_s is None else now_s
        return now - self.last_xy_fusion_s <= within_s

    def estimate(self, truth: RigidState) -> RigidState:
        """The vehicle as the autopilot believes it to be."""
        if self.gps:
            return truth
        return replace(
            truth,
            position_ned_m=truth.position_ned_m + self.error_m,
            yaw_rad=float(wrap_angle_rad(truth.yaw_rad + self.yaw_error_rad)),
            ground_down_m=truth.ground_down_m + float(self.error_m[2]),
        )

    def to_true_target(self, target: Target) -> Target:
        """A target in the estimate's frame as the true-frame target the same controller would fly.

        The controller acts on (target - estimate) = (target - error) - truth, so shifting the
        target by the error is exact for the position loops."""
        if self.gps or not target.motors_on:
            return target
        yaw = target.yaw_rad - self.yaw_error_rad if math.isfinite(target.yaw_rad) else target.yaw_rad
        return replace(target, position_ned_m=target.position_ned_m - self.error_m, yaw_rad=yaw)

    def status_flags(self, now_s: float | None = None) -> int:
        """MAVLink ESTIMATOR_STATUS flags for the current estimate."""
        flags = ATTITUDE | VEL_HORIZ | VEL_VERT | POS_VERT_ABS | POS_VERT_AGL
        if self.xy_valid(now_s):
            flags |= POS_HORIZ_REL
            if self.gps:
                flags |= POS_HORIZ_ABS
        else:
            flags |= CONST_POS
        return flags

    def position_std_m(self) -> tuple[float, float]:
        """(eph, epv) of the estimate: horizontal and vertical standard deviation."""
        if self.gps:
            return 0.5, 0.8
        return float(math.sqrt(min(self._var_m2[0], 1e4))), float(math.sqrt(min(self._var_m2[2], 1e4)))

    # ------------------------------------------------------------------ per step

    def update(self, now_s: float, truth: RigidState, dt_s: float) -> None:
        """Dead reckoning between samples: the error drifts, the variance grows; history kept."""
        self._now_s = now_s
        if self.gps:
            return
        rw = self.params["SIM_EKF_RW"]
        if rw > 0:  # horizontal always; the height too when vision is its reference (else the baro holds it)
            walk = self._rng.normal(0.0, rw * math.sqrt(dt_s), 3) * [1.0, 1.0, float(self.vision_height)]
            self.error_m = self.error_m + walk
        self._var_m2 = np.minimum(self._var_m2 + PROCESS_VAR_M2_S * dt_s, 1e4)
        self._yaw_var = min(self._yaw_var + 1e-4 * dt_s, 10.0)
        self._history.append((now_s, truth.position_ned_m.copy(), truth.yaw_rad))
        while self._history and self._history[0][0] < now_s - HISTORY_S - 0.1:
            self._history.popleft()

    def _truth_at(self, t_s: float) -> tuple[np.ndarray, float] | None:
        if not self._history or t_s < self._history[0][0]:
            return None
        for when, pos, yaw in reversed(self._history):
            if when <= t_s:
                return pos, yaw
        return self._history[0][1], self._history[0][2]

    def fuse(self, now_s: float, sample: EvSample) -> str:
        """One EV sample; returns what became of it ('' = fused), and counts it."""
        reason = self._fuse(now_s, sample)
        self.counters[f"ev_{reason or 'fused'}"] += 1
        return reason

    def _fuse(self, now_s: float, s: EvSample) -> str:
        self.last_ev_s = now_s
        if self.gps:
            return "ignored_gps"
        ctrl = self.ev_ctrl
        if not ctrl & (EV_POS_H | EV_POS_V | EV_YAW):
            return "not_enabled"
        if s.quality < 0 or (s.quality < self.params["EKF2_EV_QMIN"] and s.quality != 0):
            return "low_quality"
        if not np.all(np.isfinite(s.position_m)):
            return "no_position"
        t_m = s.time_s - self.params["EKF2_EV_DELAY"] * 1e-3
        if t_m > now_s + FUTURE_TOLERANCE_S:
            return "from_future"
        t_m = min(t_m, now_s)
        if t_m < now_s - HISTORY_S:
            return "too_old"
        past = self._truth_at(t_m)
        if past is None:
            return "too_old"
        true_pos, true_yaw = past
        noise = self.params["EKF2_EVP_NOISE"]
        reported = np.where(np.isfinite(s.position_var_m2), s.position_var_m2, noise**2)
        var_meas = np.full(3, noise**2) if int(self.params["EKF2_EV_NOISE_MD"]) == 1 else np.maximum(reported, noise**2)
        measured_error = s.position_m - true_pos  # what the EV says the error is at t_m
        axes = np.array([bool(ctrl & EV_POS_H)] * 2 + [self.vision_height])
        reset = self._reset_counter is None or s.reset_counter != self._reset_counter
        self._reset_counter = s.reset_counter
        if reset:
            # EKF2 starts EV fusion (and handles an EV reset) by resetting the fused states to the EV.
            self.error_m = np.where(axes, measured_error, self.error_m)
            self._var_m2 = np.where(axes, var_meas, self._var_m2)
            self.xy_resets += 1
        else:
            innovation = measured_error - self.error_m
            gate = self.params["EKF2_EVP_GATE"]
            ratio = innovation**2 / (gate**2 * (var_meas + self._var_m2))
            if np.any(axes & (ratio > 1.0)):
                return "rejected_gate"
            gain = self._var_m2 / (self._var_m2 + var_meas)
            self.error_m = np.where(axes, self.error_m + gain * innovation, self.error_m)
            self._var_m2 = np.where(axes, (1.0 - gain) * self._var_m2, self._var_m2)
        if ctrl & EV_YAW and math.isfinite(s.yaw_rad):
            yaw_noise = max(
                self.params["EKF2_EVA_NOISE"] ** 2, s.yaw_var_rad2 if math.isfinite(s.yaw_var_rad2) else 0.0
            )
            measured = float(wrap_angle_rad(s.yaw_rad - true_yaw))
            if reset:
                self.yaw_error_rad, self._yaw_var = measured, yaw_noise
            else:
                k = self._yaw_var / (self._yaw_var + yaw_noise)
                self.yaw_error_rad = float(
                    wrap_angle_rad(self.yaw_error_rad + k * wrap_angle_rad(measured - self.yaw_error_rad))
                )
                self._yaw_var *= 1.0 - k
        if axes[0]:
            self.last_xy_fusion_s = now_s
        if axes[2]:
            self.last_z_fusion_s = now_s
        return ""
