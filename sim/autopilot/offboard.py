"""SET_POSITION_TARGET_LOCAL_NED -> controller Target, following PX4's reading of type_mask and frame.

type_mask bits set = field ignored (MAVLink POSITION_TARGET_TYPEMASK). MAVSDK sends 0x09F8 for
position + yaw, 0x09C7 for velocity + yaw and 0x09C0 for position + velocity + yaw.
Frames: LOCAL_NED (absolute), LOCAL_OFFSET_NED (position relative to the vehicle), BODY_NED and
BODY_OFFSET_NED (position offset and velocity/acceleration rotated by the vehicle's yaw). Yaw is
always absolute (radians, 0 = north).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.autopilot.dynamics import RigidState, Target

FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9

IGNORE_X, IGNORE_Y, IGNORE_Z = 0x1, 0x2, 0x4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 0x8, 0x10, 0x20
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 0x40, 0x80, 0x100
FORCE_SET = 0x200
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
SETPOINT_TYPE_BITS = 0xF000  # takeoff/land/loiter/idle setpoint types (not MAVLink standard)
IGNORE_ALL = 0x1FF | IGNORE_YAW | IGNORE_YAW_RATE
MAX_ABS_M = 1.0e4  # anything farther is a malformed message, not a destination


class SetpointError(ValueError):
    """A setpoint that PX4 would not fly: unknown frame, unsupported bits, NaN or absurd values."""


@dataclass(frozen=True)
class LocalSetpoint:
    """The fields of SET_POSITION_TARGET_LOCAL_NED that matter, as received."""

    frame: int
    type_mask: int
    position_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]
    yaw_rad: float
    yaw_rate_rad_s: float


def _used(values: tuple[float, float, float], mask: int, bits: tuple[int, int, int], name: str) -> np.ndarray:
    out = np.full(3, np.nan)
    for i, bit in enumerate(bits):
        if not mask & bit:
            v = float(values[i])
            if not math.isfinite(v) or abs(v) > MAX_ABS_M:
                raise SetpointError(f"{name}[{i}] = {v!r} is used by type_mask but not a sane number")
            out[i] = v
    return out


def _rotate_yaw(v: np.ndarray, yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out = v.copy()
    out[0] = c * v[0] - s * v[1]
    out[1] = s * v[0] + c * v[1]
    return out


def to_target(sp: LocalSetpoint, state: RigidState) -> Target:
    """Convert a received setpoint into a Target, given the vehicle's state when it arrived."""
    mask = sp.type_mask
    if sp.frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        raise SetpointError(f"coordinate frame {sp.frame} is not supported (use LOCAL_NED=1 or BODY_NED=8)")
    if mask & FORCE_SET:
        raise SetpointError("force setpoints (type_mask bit 0x200) are not supported")
    if mask & SETPOINT_TYPE_BITS:
        raise SetpointError(f"setpoint type bits 0x{mask & SETPOINT_TYPE_BITS:04X} are not supported")
    if mask & IGNORE_ALL == IGNORE_ALL:
        raise SetpointError("type_mask ignores every field")
    pos = _used(sp.position_m, mask, (IGNORE_X, IGNORE_Y, IGNORE_Z), "position")
    vel = _used(sp.velocity_m_s, mask, (IGNORE_VX, IGNORE_VY, IGNORE_VZ), "velocity")
    acc = _used(sp.accel_m_s2, mask, (IGNORE_AX, IGNORE_AY, IGNORE_AZ), "acceleration")
    yaw = math.nan
    if not mask & IGNORE_YAW:
        if not math.isfinite(sp.yaw_rad) or abs(sp.yaw_rad) > 4 * math.pi:
            raise SetpointError(f"yaw {sp.yaw_rad!r} is not an angle in radians")
        yaw = float(sp.yaw_rad)
    yaw_rate = math.nan
    if not mask & IGNORE_YAW_RATE:
        if not math.isfinite(sp.yaw_rate_rad_s) or abs(sp.yaw_rate_rad_s) > 100.0:
            raise SetpointError(f"yaw rate {sp.yaw_rate_rad_s!r} rad/s is not sane")
        yaw_rate = float(sp.yaw_rate_rad_s)
    if sp.frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        pos = state.position_ned_m + _rotate_yaw(pos, state.yaw_rad)
        vel = _rotate_yaw(vel, state.yaw_rad)
        acc = _rotate_yaw(acc, state.yaw_rad)
    elif sp.frame == FRAME_LOCAL_OFFSET_NED:
        pos = state.position_ned_m + pos
    return Target(position_ned_m=pos, velocity_ned_m_s=vel, accel_ned_m_s2=acc, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate)


# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK): set = ignore
ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE = 0x01, 0x02, 0x04
ATT_THRUST_BODY_SET = 0x20
ATT_IGNORE_THROTTLE = 0x40
ATT_IGNORE_ATTITUDE = 0x80
GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class AttitudeSetpoint:
    """The fields of SET_ATTITUDE_TARGET that matter, as received."""

    type_mask: int
    q_wxyz: tuple[float, float, float, float]
    body_rates_rad_s: tuple[float, float, float]
    thrust: float  # normalised 0..1 (collective, upwards)


def attitude_to_target(sp: AttitudeSetpoint, hover_thrust: float) -> Target:
    """SET_ATTITUDE_TARGET (attitude quaternion + thrust, MAVSDK's set_attitude) -> Target.

    PX4 flies the attitude with its attitude controller and the thrust as collective thrust; here the
    thrust scales so that `hover_thrust` (MPC_THR_HOVER) holds altitude when level. Body-rate-only
    setpoints (attitude ignored) are not flown: SetpointError.
    """
    mask = sp.type_mask
    if mask & ATT_IGNORE_ATTITUDE:
        raise SetpointError("body-rate setpoints (attitude ignored) are not emulated")
    if mask & ATT_IGNORE_THROTTLE or mask & ATT_THRUST_BODY_SET:
        raise SetpointError("attitude setpoints need the thrust field (throttle ignored / thrust_body)")
    q = np.array(sp.q_wxyz, dtype=np.float64)
    if not np.all(np.isfinite(q)) or not 0.9 < float(np.linalg.norm(q)) < 1.1:
        raise SetpointError(f"attitude {sp.q_wxyz!r} is not a unit quaternion")
    if not math.isfinite(sp.thrust) or not 0.0 <= sp.thrust <= 1.0:
        raise SetpointError(f"thrust {sp.thrust!r} outside [0, 1]")
    q /= np.linalg.norm(q)
    w, x, y, z = q
    # body z axis (down) in NED: third column of the rotation matrix body FRD -> NED
    body_down = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    thrust_m_s2 = sp.thrust / hover_thrust * GRAVITY_M_S2
    accel = -body_down * thrust_m_s2 + np.array([0.0, 0.0, GRAVITY_M_S2])
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    yaw_rate = math.nan
    if not mask & ATT_IGNORE_YAW_RATE and math.isfinite(sp.body_rates_rad_s[2]) and sp.body_rates_rad_s[2] != 0.0:
        yaw_rate = float(sp.body_rates_rad_s[2])
    return Target(accel_ned_m_s2=accel, yaw_rad=yaw, yaw_rate_rad_s=yaw_rate, attitude_control=True)
