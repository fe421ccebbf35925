"""Frames and transforms: local NED poses, yaw, SE(2)/SE(3), quaternions, ego-window grid <-> NED.

Conventions (docs/architecture.md, "Frames and units"):
- World frame is MAVLink local NED: x north, y east, z down, metres. Yaw in radians, 0 = north,
  positive clockwise seen from above (rotation about +down).
- Quaternions are (w, x, y, z), Hamilton, rotating body vectors into the world frame.
- Body frame is FRD (forward, right, down). Camera optical frame is (x right, y down, z forward).
- The ego window is an H x W grid aligned with the vehicle heading: row 0 is the far *forward*
  edge, column 0 the far *left* edge, the vehicle sits at the window centre (H/2, W/2) in
  continuous cell coordinates; cell (r, c) has its centre at (r + 0.5, c + 0.5).
  A `WindowPose` (centre north/east and yaw) travels with every map so cells map back to NED exactly.

Everything is pure numpy. Functions take and return float64 arrays with the shapes in their docstrings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class FrameError(ValueError):
    """Raised for malformed inputs to frame functions (wrong shape, non-finite values)."""


def _check(a: NDArray[np.floating] | list[float], shape_tail: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape[arr.ndim - len(shape_tail) :] != shape_tail:
        raise FrameError(f"{name}: expected shape (..., {', '.join(map(str, shape_tail))}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FrameError(f"{name}: contains NaN or inf")
    return arr


def wrap_angle_rad(angle_rad: float | FloatArray) -> FloatArray | float:
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    wrapped = (np.asarray(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def turn_class(relative_rad: float, half_width_rad: float = math.pi / 4) -> str:
    """'straight', 'right', 'left' or 'back' for a bearing relative to a heading (clockwise positive)."""
    rel = float(wrap_angle_rad(relative_rad))
    if abs(rel) <= half_width_rad:
        return "straight"
    if abs(rel) >= math.pi - half_width_rad:
        return "back"
    return "right" if rel > 0 else "left"


# --------------------------------------------------------------------------- quaternions


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """ZYX (yaw, pitch, roll) Euler angles -> unit quaternion (w, x, y, z), shape (4,)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler(q: FloatArray) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z) -> (roll, pitch, yaw) in radians (ZYX)."""
    w, x, y, z = _check(q, (4,), "q") / np.linalg.norm(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_to_matrix(q: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z), shape (4,) -> rotation matrix (3, 3)."""
    q = _check(q, (4,), "q")
    n = np.linalg.norm(q)
    if n < 1e-9:
        raise FrameError("q: zero-norm quaternion")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a * b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = _check(a, (4,), "a")
    bw, bx, by, bz = _check(b, (4,), "b")
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_slerp(a: FloatArray, b: FloatArray, t: float) -> FloatArray:
    """Spherical linear interpolation between unit quaternions a (t=0) and b (t=1), shortest arc."""
    a = _check(a, (4,), "a")
    b = _check(b, (4,), "b")
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids division by ~0
        out = a + t * (b - a)
        return out / np.linalg.norm(out)
    theta = math.acos(dot)
    return (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / math.sin(theta)


# --------------------------------------------------------------------------- SE(3) / SE(2)


@dataclass(frozen=True)
class PoseNED:
    """Vehicle pose in local NED: position (m) and attitude quaternion (w, x, y, z) body FRD -> NED."""

    north_m: float
    east_m: float
    down_m: float
    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @property
    def position(self) -> FloatArray:
        return np.array([self.north_m, self.east_m, self.down_m])

    @property
    def yaw_rad(self) -> float:
        return quat_to_euler(np.asarray(self.q_wxyz))[2]

    def matrix(self) -> FloatArray:
        """4x4 homogeneous transform body -> NED."""
        return se3_matrix(quat_to_matrix(np.asarray(self.q_wxyz)), self.position)

    @staticmethod
    def from_yaw(north_m: float, east_m: float, down_m: float, yaw_rad: float) -> PoseNED:
        q = quat_from_euler(0.0, 0.0, yaw_rad)
        return PoseNED(north_m, east_m, down_m, (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def se3_matrix(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """Rotation (3, 3) and translation (3,) -> homogeneous transform (4, 4)."""
    rotation = _check(rotation, (3, 3), "rotation")
    translation = _check(translation, (3,), "translation")
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def se3_inverse(t: FloatArray) -> FloatArray:
    """Inverse of a rigid transform (4, 4)."""
    t = _check(t, (4, 4), "t")
    r = t[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def transform_points(t: FloatArray, points: FloatArray) -> FloatArray:
    """Apply a transform (4, 4) to points (N, 3) -> (N, 3)."""
    t = _check(t, (4, 4), "t")
    points = _check(points, (3,), "points").reshape(-1, 3)
    return points @ t[:3, :3].T + t[:3, 3]


def se2_matrix(x_m: float, y_m: float, theta_rad: float) -> FloatArray:
    """SE(2) transform (3, 3) for a planar pose; angle measured from +x towards +y."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s, x_m], [s, c, y_m], [0.0, 0.0, 1.0]])


def se2_apply(t: FloatArray, points: FloatArray) -> FloatArray:
    """Apply an SE(2) transform (3, 3) to points (N, 2) -> (N, 2)."""
    t = _check(t, (3, 3), "t")
    points = _check(points, (2,), "points").reshape(-1, 2)
    return points @ t[:2, :2].T + t[:2, 2]


# Fixed rotation from the camera optical frame (x right, y down, z forward) to body FRD.
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def body_from_camera(pitch_rad: float = 0.0, offset_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> FloatArray:
    """Camera optical frame -> body FRD transform (4, 4) for a forward camera pitched up by `pitch_rad`."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    # Pitch up about body +y (right): forward axis tilts towards -down.
    r_pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return se3_matrix(r_pitch @ R_BODY_FROM_OPTICAL, np.asarray(offset_frd_m, dtype=np.float64))


# --------------------------------------------------------------------------- ego window


@dataclass(frozen=True)
class WindowPose:
    """Pose of an ego window in NED: the window centre (the vehicle) and the heading its rows face."""

    north_m: float
    east_m: float
    yaw_rad: float


@dataclass(frozen=True)
class GridSpec:
    """Ego-window geometry: `rows` x `cols` cells of `resolution_m`."""

    rows: int = 128
    cols: int = 128
    resolution_m: float = 0.05


def grid_to_ned(cells_rc: FloatArray, window: WindowPose, spec: GridSpec) -> FloatArray:
    """Continuous grid coordinates (N, 2) as (row, col) -> NED (N, 2) as (north, east)."""
    rc = _check(cells_rc, (2,), "cells_rc").reshape(-1, 2)
    forward = (spec.rows / 2.0 - rc[:, 0]) * spec.resolution_m
    right = (rc[:, 1] - spec.cols / 2.0) * spec.resolution_m
    c, s = math.cos(window.yaw_rad), math.sin(window.yaw_rad)
    north = window.north_m + c * forward - s * right
    east = window.east_m + s * forward + c * right
    return np.stack([north, east], axis=1)


def ned_to_grid(points_ne: FloatArray, window: WindowPose, spec: GridSpec) -> FloatArray:
    """NED (N, 2) as (north, east) -> continuous grid coordinates (N, 2) as (row, col)."""
    ne = _check(points_ne, (2,), "points_ne").reshape(-1, 2)
    dn = ne[:, 0] - window.north_m
    de = ne[:, 1] - window.east_m
    c, s = math.cos(window.yaw_rad), math.sin(window.yaw_rad)
    forward = c * dn + s * de
    right = -s * dn + c * de
    row = spec.rows / 2.0 - forward / spec.resolution_m
    col = spec.cols / 2.0 + right / spec.resolution_m
    return np.stack([row, col], axis=1)


def cell_centres(spec: GridSpec) -> FloatArray:
    """Centres of all cells as (rows * cols, 2) (row, col) in row-major order."""
    r, c = np.meshgrid(np.arange(spec.rows) + 0.5, np.arange(spec.cols) + 0.5, indexing="ij")
    return np.stack([r.ravel(), c.ravel()], axis=1)


# --------------------------------------------------------------------------- other tools' conventions

# ROS (REP 103 / 105): world ENU (x east, y north, z up), body FLU (x forward, y left, z up).
R_NED_FROM_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FROM_FRD = np.diag([1.0, -1.0, -1.0])
POSE_FRAMES = ("ned", "enu", "optical")


def matrix_to_quat(r: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (scipy, which orthonormalises)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(_check(r, (3, 3), "r")).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


def pose_to_ned(
    position: FloatArray, q_wxyz: FloatArray, frame: str, body_from_cam: FloatArray | None = None
) -> PoseNED:
    """A pose written in another tool's convention as this project's body FRD -> local NED pose.

    frame:
    - "ned": already body FRD in local NED (forkpath's own TUM files, PX4).
    - "enu": body FLU in a world ENU frame (ROS odometry / tf, EuRoC-style z-up worlds): x east, y north, z up.
    - "optical": the camera's optical frame (x right, y down, z forward) in the optical frame of the first
      camera pose (visual odometry, KITTI, ORB-SLAM). The first camera's body is taken as level and facing
      north, and the body pose is the camera pose less the camera mounting `body_from_cam` (4, 4), so the
      mapper, which applies body_from_cam again, sees the camera exactly where the file put it.
    """
    p = _check(position, (3,), "position")
    r = quat_to_matrix(_check(q_wxyz, (4,), "q_wxyz"))
    if frame == "ned":
        r_out, p_out = r, p
    elif frame == "enu":
        r_out, p_out = R_NED_FROM_ENU @ r @ R_FLU_FROM_FRD, R_NED_FROM_ENU @ p
    elif frame == "optical":
        b_c = body_from_camera() if body_from_cam is None else _check(body_from_cam, (4, 4), "body_from_cam")
        ned_from_world = se3_matrix(b_c[:3, :3], np.zeros(3))
        t = ned_from_world @ se3_matrix(r, p) @ se3_inverse(b_c)
        r_out, p_out = t[:3, :3], t[:3, 3]
    else:
        raise FrameError(f"unknown pose frame {frame!r} (known: {', '.join(POSE_FRAMES)})")
    q = matrix_to_quat(r_out)
    return PoseNED(
        float(p_out[0]), float(p_out[1]), float(p_out[2]), (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    )
