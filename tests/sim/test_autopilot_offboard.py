"""SET_POSITION_TARGET_LOCAL_NED decoding: MAVSDK's masks, frames, and malformed setpoints."""

import math

import numpy as np
import pytest

from sim.autopilot.dynamics import RigidState
from sim.autopilot.offboard import (
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    FRAME_LOCAL_OFFSET_NED,
    LocalSetpoint,
    SetpointError,
    to_target,
)

STATE = RigidState(np.array([1.0, 2.0, -3.0]), np.zeros(3), np.zeros(3), 0.0, 0.0, math.pi / 2, np.zeros(3), 0.0, False)


def sp(mask: int, frame: int = FRAME_LOCAL_NED, pos=(5.0, 6.0, -2.0), vel=(0.5, 0.0, 0.0), yaw=0.3, rate=0.0):
    return LocalSetpoint(frame, mask, pos, vel, (0.0, 0.0, 0.0), yaw, rate)


class TestToTarget:
    def test_mavsdk_position_yaw(self) -> None:
        t = to_target(sp(0x09F8), STATE)
        assert np.allclose(t.position_ned_m, [5, 6, -2]) and np.all(np.isnan(t.velocity_ned_m_s))
        assert t.yaw_rad == 0.3 and math.isnan(t.yaw_rate_rad_s)

    def test_mavsdk_velocity_yaw(self) -> None:
        t = to_target(sp(0x09C7), STATE)
        assert np.all(np.isnan(t.position_ned_m)) and np.allclose(t.velocity_ned_m_s, [0.5, 0, 0])

    def test_mavsdk_position_velocity(self) -> None:
        t = to_target(sp(0x09C0), STATE)
        assert np.allclose(t.position_ned_m, [5, 6, -2]) and np.allclose(t.velocity_ned_m_s, [0.5, 0, 0])

    def test_body_frame_rotates_by_yaw(self) -> None:
        # facing east: body forward velocity is NED east; body position offset is relative to the vehicle
        t = to_target(sp(0x05C0 | 0x400, FRAME_BODY_NED, pos=(1.0, 0.0, 0.0), vel=(0.5, 0.0, 0.0)), STATE)
        assert np.allclose(t.velocity_ned_m_s, [0.0, 0.5, 0.0], atol=1e-12)
        assert np.allclose(t.position_ned_m, [1.0, 3.0, -3.0])

    def test_local_offset(self) -> None:
        t = to_target(sp(0x09F8, FRAME_LOCAL_OFFSET_NED, pos=(1.0, 0.0, 0.0)), STATE)
        assert np.allclose(t.position_ned_m, [2.0, 2.0, -3.0])

    def test_yaw_rate(self) -> None:
        t = to_target(sp(0x05C7, rate=0.4), STATE)
        assert t.yaw_rate_rad_s == 0.4 and math.isnan(t.yaw_rad)

    def test_ignored_fields_may_be_nan(self) -> None:
        t = to_target(sp(0x09F8, vel=(math.nan, math.nan, math.nan)), STATE)
        assert np.allclose(t.position_ned_m, [5, 6, -2])

    @pytest.mark.parametrize(
        "setpoint",
        [
            sp(0x09F8, frame=6),  # GLOBAL_RELATIVE_ALT_INT: not for this message
            sp(0x09F8 | 0x200),  # force
            sp(0x09F8 | 0x1000),  # takeoff setpoint type
            sp(0x0DFF),  # everything ignored
            sp(0x09F8, pos=(math.nan, 0.0, 0.0)),
            sp(0x09F8, pos=(1e7, 0.0, 0.0)),
            sp(0x09C7, vel=(math.inf, 0.0, 0.0)),
            sp(0x09F8, yaw=math.nan),
            sp(0x05C7, rate=1e9),
        ],
    )
    def test_malformed(self, setpoint: LocalSetpoint) -> None:
        with pytest.raises(SetpointError):
            to_target(setpoint, STATE)
