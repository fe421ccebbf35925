import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.frames import (
    FrameError,
    GridSpec,
    PoseNED,
    WindowPose,
    body_from_camera,
    cell_centres,
    grid_to_ned,
    matrix_to_quat,
    ned_to_grid,
    pose_to_ned,
    quat_from_euler,
    quat_multiply,
    quat_slerp,
    quat_to_euler,
    quat_to_matrix,
    se2_apply,
    se2_matrix,
    se3_inverse,
    se3_matrix,
    transform_points,
    turn_class,
    wrap_angle_rad,
)

angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)


class TestWrapAngle:
    def test_known(self):
        assert wrap_angle_rad(3 * math.pi) == pytest.approx(-math.pi)
        assert wrap_angle_rad(0.5) == pytest.approx(0.5)

    def test_array(self):
        out = wrap_angle_rad(np.array([2 * math.pi, -3 * math.pi / 2]))
        np.testing.assert_allclose(out, [0.0, math.pi / 2])


class TestQuaternions:
    def test_yaw_rotates_north_to_east(self):
        r = quat_to_matrix(quat_from_euler(0, 0, math.pi / 2))
        np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)

    @given(angles, st.floats(-1.5, 1.5), angles)
    def test_euler_round_trip(self, roll, pitch, yaw):
        out = quat_to_euler(quat_from_euler(roll, pitch, yaw))
        np.testing.assert_allclose(out, (roll, pitch, yaw), atol=1e-9)

    def test_multiply_composes_rotations(self):
        a, b = quat_from_euler(0.1, 0.2, 0.3), quat_from_euler(-0.4, 0.1, 1.0)
        np.testing.assert_allclose(
            quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12
        )

    def test_slerp_midpoint(self):
        mid = quat_slerp(quat_from_euler(0, 0, 0), quat_from_euler(0, 0, 1.0), 0.5)
        assert quat_to_euler(mid)[2] == pytest.approx(0.5)

    def test_slerp_shortest_arc(self):
        mid = quat_slerp(quat_from_euler(0, 0, 3.0), quat_from_euler(0, 0, -3.0), 0.5)
        assert abs(quat_to_euler(mid)[2]) == pytest.approx(math.pi, abs=1e-9)

    def test_nan_rejected(self):
        with pytest.raises(FrameError):
            quat_to_matrix(np.array([np.nan, 0, 0, 0]))

    def test_zero_rejected(self):
        with pytest.raises(FrameError):
            quat_to_matrix(np.zeros(4))


class TestSE3:
    def test_inverse(self):
        t = se3_matrix(quat_to_matrix(quat_from_euler(0.1, -0.2, 0.7)), np.array([1.0, 2.0, -3.0]))
        np.testing.assert_allclose(se3_inverse(t) @ t, np.eye(4), atol=1e-12)

    def test_pose_matrix_transforms_body_forward(self):
        pose = PoseNED.from_yaw(1.0, 2.0, -1.5, math.pi / 2)
        out = transform_points(pose.matrix(), np.array([[1.0, 0.0, 0.0]]))
        np.testing.assert_allclose(out, [[1.0, 3.0, -1.5]], atol=1e-12)
        assert pose.yaw_rad == pytest.approx(math.pi / 2)

    def test_shape_checked(self):
        with pytest.raises(FrameError):
            transform_points(np.eye(3), np.zeros((2, 3)))

    def test_camera_optical_axis_is_body_forward(self):
        t = body_from_camera(0.0)
        np.testing.assert_allclose(transform_points(t, np.array([[0, 0, 1.0]])), [[1, 0, 0]], atol=1e-12)
        np.testing.assert_allclose(transform_points(t, np.array([[1.0, 0, 0]])), [[0, 1, 0]], atol=1e-12)

    def test_camera_pitch_up_looks_up(self):
        out = transform_points(body_from_camera(0.3), np.array([[0, 0, 1.0]]))[0]
        assert out[2] == pytest.approx(-math.sin(0.3))  # up is -down


class TestSE2:
    def test_known(self):
        out = se2_apply(se2_matrix(1.0, 0.0, math.pi / 2), np.array([[1.0, 0.0]]))
        np.testing.assert_allclose(out, [[1.0, 1.0]], atol=1e-12)


class TestGrid:
    spec = GridSpec(128, 128, 0.05)

    def test_centre_is_vehicle(self):
        w = WindowPose(3.0, -2.0, 0.4)
        np.testing.assert_allclose(grid_to_ned(np.array([[64.0, 64.0]]), w, self.spec), [[3.0, -2.0]])

    def test_row_zero_is_forward(self):
        w = WindowPose(0.0, 0.0, math.pi / 2)  # facing east
        ne = grid_to_ned(np.array([[0.0, 64.0]]), w, self.spec)
        np.testing.assert_allclose(ne, [[0.0, 3.2]], atol=1e-12)

    def test_col_increases_to_the_right(self):
        w = WindowPose(0.0, 0.0, 0.0)  # facing north: right is east
        ne = grid_to_ned(np.array([[64.0, 128.0]]), w, self.spec)
        np.testing.assert_allclose(ne, [[0.0, 3.2]], atol=1e-12)

    @given(st.floats(-50, 50), st.floats(-50, 50), angles)
    def test_round_trip(self, n, e, yaw):
        w = WindowPose(n, e, yaw)
        rc = np.array([[0.5, 0.5], [10.25, 99.0], [127.5, 64.0]])
        np.testing.assert_allclose(ned_to_grid(grid_to_ned(rc, w, self.spec), w, self.spec), rc, atol=1e-9)

    def test_cell_centres(self):
        c = cell_centres(GridSpec(2, 3, 1.0))
        assert c.shape == (6, 2)
        np.testing.assert_allclose(c[4], [1.5, 1.5])


def test_turn_class():
    assert turn_class(0.1) == "straight"
    assert turn_class(1.5) == "right"
    assert turn_class(-1.5) == "left"
    assert turn_class(3.0) == "back"
    assert turn_class(2 * math.pi + 1.5) == "right"


class TestOtherConventions:
    """pose_to_ned with poses whose NED meaning is known by construction."""

    def test_ros_enu_flu(self) -> None:
        # ROS: 1 m east, 2 m north, 3 m up, facing north (yaw +90 deg about ENU up, from east)
        q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
        p = pose_to_ned(np.array([1.0, 2.0, 3.0]), q, "enu")
        assert p.position == pytest.approx([2.0, 1.0, -3.0])
        assert p.yaw_rad == pytest.approx(0.0, abs=1e-12)  # north
        east = pose_to_ned(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), "enu")
        assert east.yaw_rad == pytest.approx(math.pi / 2)  # ROS yaw 0 faces east: NED yaw +90 deg
        # FLU left (+y) is FRD -right; ENU up is NED -down
        r = quat_to_matrix(np.asarray(east.q_wxyz))
        assert r @ np.array([0.0, -1.0, 0.0]) == pytest.approx([1.0, 0.0, 0.0])  # body left -> north
        assert r @ np.array([0.0, 0.0, -1.0]) == pytest.approx([0.0, 0.0, -1.0])  # body up -> up
        # a positive turn about FLU +y (left) takes the nose down: NED pitch (positive nose up) is negative
        nose_down = pose_to_ned(np.zeros(3), quat_from_axis(np.array([0.0, 1.0, 0.0]), 0.3), "enu")
        assert quat_to_euler(np.asarray(nose_down.q_wxyz))[1] == pytest.approx(-0.3)

    def test_ned_is_unchanged(self) -> None:
        q = quat_from_euler(0.1, 0.2, 0.3)
        p = pose_to_ned(np.array([1.0, 2.0, 3.0]), q, "ned")
        assert p.position == pytest.approx([1.0, 2.0, 3.0]) and np.allclose(p.q_wxyz, q)

    def test_optical_camera_poses(self) -> None:
        b_c = body_from_camera(0.2, (0.1, 0.0, 0.05))
        first = pose_to_ned(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), "optical", b_c)
        # the first camera pose is the level, north-facing body at the origin (less the mounting offset)
        assert first.yaw_rad == pytest.approx(0.0, abs=1e-12)
        assert quat_to_euler(np.asarray(first.q_wxyz)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
        # camera moved 1 m along its optical z and turned to look along its old +x (right): the mapper's
        # camera (pose * body_from_camera) is exactly where the file put it
        r_cam = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # optical z -> old optical x
        q_cam = matrix_to_quat(r_cam)
        level = pose_to_ned(np.array([0.0, 0.0, 1.0]), q_cam, "optical", body_from_camera(0.0))
        assert level.yaw_rad == pytest.approx(math.pi / 2) and level.position == pytest.approx([1.0, 0.0, 0.0])
        p = pose_to_ned(np.array([0.0, 0.0, 1.0]), q_cam, "optical", b_c)  # pitched and offset camera
        world_cam = p.matrix() @ b_c
        ned_from_world = se3_matrix(b_c[:3, :3], np.zeros(3))
        assert world_cam == pytest.approx(ned_from_world @ se3_matrix(r_cam, np.array([0.0, 0.0, 1.0])), abs=1e-12)

    def test_unknown_frame_is_refused(self) -> None:
        with pytest.raises(FrameError, match="unknown pose frame"):
            pose_to_ned(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), "ecef")


def quat_from_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return np.concatenate([[math.cos(angle_rad / 2)], math.sin(angle_rad / 2) * axis / np.linalg.norm(axis)])
