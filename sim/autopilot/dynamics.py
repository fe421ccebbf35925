"""Quadrotor model for the mock autopilot: a PX4-style cascaded position controller on a point mass.

Position error -> velocity setpoint (MPC_*_P gains, velocity limits) -> acceleration setpoint
(MPC_*_VEL_P_ACC gains, acceleration limits) -> first-order lag (SIM_LAG_T, the attitude loop's
response) -> integration at a fixed step. Roll and pitch follow from the acceleration the thrust
must produce; yaw tracks an angle (MC_YAW_P, MPC_YAWRAUTO_MAX) or a rate (MC_YAWRATE_MAX).
The ground is the plane down = ground_down_m: it stops descent and holds a landed vehicle still.

Everything here is pure and deterministic: `step(state, target, limits, dt_s)` returns a new state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from common.frames import quat_from_euler, wrap_angle_rad
from sim.autopilot.params import Params

GRAVITY_M_S2 = 9.80665
# Closer than this to the ground while not climbing = touching it (landing-gear give); without it a
# P controller with its setpoint on the ground would approach it forever and never land.
GROUND_CONTACT_M = 0.02
Vec3 = NDArray[np.float64]


def _nan3() -> Vec3:
    return np.full(3, np.nan)


@dataclass(frozen=True)
class Limits:
    """Controller gains and limits, read from PX4 parameters (see params.py)."""

    xy_vel_max_m_s: float
    z_vel_up_max_m_s: float
    z_vel_down_max_m_s: float
    acc_hor_max_m_s2: float
    acc_up_max_m_s2: float
    acc_down_max_m_s2: float
    xy_p: float
    z_p: float
    xy_vel_p: float
    z_vel_p: float
    yaw_p: float
    yaw_rate_auto_max_rad_s: float
    yaw_rate_max_rad_s: float
    lag_s: float

    @staticmethod
    def from_params(p: Params) -> Limits:
        return Limits(
            xy_vel_max_m_s=p["MPC_XY_VEL_MAX"],
            z_vel_up_max_m_s=p["MPC_Z_VEL_MAX_UP"],
            z_vel_down_max_m_s=p["MPC_Z_VEL_MAX_DN"],
            acc_hor_max_m_s2=p["MPC_ACC_HOR_MAX"],
            acc_up_max_m_s2=p["MPC_ACC_UP_MAX"],
            acc_down_max_m_s2=p["MPC_ACC_DOWN_MAX"],
            xy_p=p["MPC_XY_P"],
            z_p=p["MPC_Z_P"],
            xy_vel_p=p["MPC_XY_VEL_P_ACC"],
            z_vel_p=p["MPC_Z_VEL_P_ACC"],
            yaw_p=p["MC_YAW_P"],
            yaw_rate_auto_max_rad_s=math.radians(p["MPC_YAWRAUTO_MAX"]),
            yaw_rate_max_rad_s=math.radians(p["MC_YAWRATE_MAX"]),
            lag_s=p["SIM_LAG_T"],
        )


@dataclass(frozen=True)
class Target:
    """What the controller tracks this step. NaN in an axis = that axis is not commanded.

    Per axis: position (with velocity as feed-forward) if the position is finite, else velocity,
    else brake to zero velocity. `motors_on=False` is a disarmed vehicle: no thrust at all.
    """

    position_ned_m: Vec3 = field(default_factory=_nan3)
    velocity_ned_m_s: Vec3 = field(default_factory=_nan3)
    accel_ned_m_s2: Vec3 = field(default_factory=_nan3)
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    max_xy_speed_m_s: float = math.inf  # mode-specific caps (cruise, takeoff and land speeds)
    max_up_speed_m_s: float = math.inf
    max_down_speed_m_s: float = math.inf
    motors_on: bool = True
    # Offboard attitude (SET_ATTITUDE_TARGET): accel_ned_m_s2 is the thrust vector plus gravity, flown
    # as is, without the position and velocity loops or their limits (PX4 bypasses them the same way).
    attitude_control: bool = False


IDLE = Target(motors_on=False)


@dataclass(frozen=True)
class RigidState:
    """True vehicle state in local NED. Roll/pitch/yaw describe body FRD -> NED (ZYX)."""

    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    accel_ned_m_s2: Vec3
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_rad_s: Vec3  # roll, pitch, yaw rates (Euler-angle rates; small-angle body rates)
    ground_down_m: float
    on_ground: bool

    @staticmethod
    def at_rest(position_ned_m: Vec3, yaw_rad: float) -> RigidState:
        """A vehicle standing on the ground at `position_ned_m` (its down is the ground)."""
        pos = np.asarray(position_ned_m, dtype=np.float64).copy()
        return RigidState(
            pos, np.zeros(3), np.zeros(3), 0.0, 0.0, float(wrap_angle_rad(yaw_rad)), np.zeros(3), float(pos[2]), True
        )

    @property
    def height_m(self) -> float:
        """Height above the ground plane."""
        return self.ground_down_m - float(self.position_ned_m[2])

    @property
    def q_wxyz(self) -> Vec3:
        return quat_from_euler(self.roll_rad, self.pitch_rad, self.yaw_rad)


def _clip_norm(v: Vec3, max_norm: float) -> Vec3:
    n = float(np.linalg.norm(v))
    return v * (max_norm / n) if n > max_norm else v


def _velocity_setpoint(state: RigidState, t: Target, lim: Limits) -> Vec3:
    gains = np.array([lim.xy_p, lim.xy_p, lim.z_p])
    pos_err = t.position_ned_m - state.position_ned_m
    ff = np.where(np.isfinite(t.velocity_ned_m_s), t.velocity_ned_m_s, 0.0)
    vel = np.where(
        np.isfinite(t.position_ned_m),
        ff + gains * pos_err,
        np.where(np.isfinite(t.velocity_ned_m_s), t.velocity_ned_m_s, 0.0),
    )
    vel[:2] = _clip_norm(vel[:2], min(lim.xy_vel_max_m_s, t.max_xy_speed_m_s))
    up = min(lim.z_vel_up_max_m_s, t.max_up_speed_m_s)
    down = min(lim.z_vel_down_max_m_s, t.max_down_speed_m_s)
    vel[2] = min(max(vel[2], -up), down)
    return vel


def _accel_setpoint(state: RigidState, vel_sp: Vec3, t: Target, lim: Limits) -> Vec3:
    gains = np.array([lim.xy_vel_p, lim.xy_vel_p, lim.z_vel_p])
    ff = np.where(np.isfinite(t.accel_ned_m_s2), t.accel_ned_m_s2, 0.0)
    acc = ff + gains * (vel_sp - state.velocity_ned_m_s)
    acc[:2] = _clip_norm(acc[:2], lim.acc_hor_max_m_s2)
    acc[2] = min(max(acc[2], -lim.acc_up_max_m_s2), lim.acc_down_max_m_s2)
    return acc


def _yaw_rate_setpoint(state: RigidState, t: Target, lim: Limits) -> float:
    if math.isfinite(t.yaw_rate_rad_s):
        return min(max(t.yaw_rate_rad_s, -lim.yaw_rate_max_rad_s), lim.yaw_rate_max_rad_s)
    if math.isfinite(t.yaw_rad):
        rate = lim.yaw_p * float(wrap_angle_rad(t.yaw_rad - state.yaw_rad))
        return min(max(rate, -lim.yaw_rate_auto_max_rad_s), lim.yaw_rate_auto_max_rad_s)
    return 0.0


def _tilt_from_accel(accel_ned: Vec3, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch that point the thrust along (accel - gravity)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a_fwd = c * accel_ned[0] + s * accel_ned[1]
    a_right = -s * accel_ned[0] + c * accel_ned[1]
    thrust_up = max(GRAVITY_M_S2 - float(accel_ned[2]), 0.1)
    pitch = math.atan2(-a_fwd, thrust_up)
    roll = math.atan2(a_right * math.cos(pitch), thrust_up)
    return roll, pitch


def step(state: RigidState, target: Target, lim: Limits, dt_s: float) -> RigidState:
    """Advance the model by dt_s (the fixed internal step)."""
    if target.motors_on and target.attitude_control:
        acc_sp = np.where(np.isfinite(target.accel_ned_m_s2), target.accel_ned_m_s2, [0.0, 0.0, 0.0])
        yaw_rate_sp = _yaw_rate_setpoint(state, target, lim)
        alpha = 1.0 - math.exp(-dt_s / lim.lag_s) if lim.lag_s > 0 else 1.0
        acc = state.accel_ned_m_s2 + alpha * (acc_sp - state.accel_ned_m_s2)
        yaw_rate = state.rates_rad_s[2] + alpha * (yaw_rate_sp - state.rates_rad_s[2])
    elif target.motors_on:
        acc_sp = _accel_setpoint(state, _velocity_setpoint(state, target, lim), target, lim)
        yaw_rate_sp = _yaw_rate_setpoint(state, target, lim)
        alpha = 1.0 - math.exp(-dt_s / lim.lag_s) if lim.lag_s > 0 else 1.0
        acc = state.accel_ned_m_s2 + alpha * (acc_sp - state.accel_ned_m_s2)
        yaw_rate = state.rates_rad_s[2] + alpha * (yaw_rate_sp - state.rates_rad_s[2])
    else:
        acc = np.array([0.0, 0.0, GRAVITY_M_S2])  # no thrust: free fall
        yaw_rate = 0.0
    vel = state.velocity_ned_m_s + acc * dt_s
    pos = state.position_ned_m + vel * dt_s
    on_ground = False
    if pos[2] >= state.ground_down_m - GROUND_CONTACT_M and vel[2] >= 0.0:
        # Ground contact: no penetration, friction stops sliding, yaw stays.
        pos = np.array([state.position_ned_m[0], state.position_ned_m[1], state.ground_down_m])
        vel = np.zeros(3)
        acc = np.zeros(3)
        yaw_rate = 0.0
        on_ground = True
    yaw = float(wrap_angle_rad(state.yaw_rad + yaw_rate * dt_s))
    roll, pitch = _tilt_from_accel(acc, yaw) if not on_ground else (0.0, 0.0)
    rates = np.array([(roll - state.roll_rad) / dt_s, (pitch - state.pitch_rad) / dt_s, yaw_rate])
    return replace(
        state,
        position_ned_m=pos,
        velocity_ned_m_s=vel,
        accel_ned_m_s2=acc,
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw,
        rates_rad_s=rates,
        on_ground=on_ground,
    )
