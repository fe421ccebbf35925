"""PX4 parameters the mock autopilot obeys, with PX4's names, types, defaults and ranges.

Values travel over MAVLink as PARAM_VALUE/PARAM_SET. Like PX4, INT32 parameters are encoded
bytewise into the float field (MAVSDK and QGroundControl expect this from a PX4 autopilot).
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass
from typing import Literal

ParamType = Literal["f", "i"]  # REAL32 or INT32


class ParamError(ValueError):
    """Unknown parameter, value of the wrong type, or out of range."""


@dataclass(frozen=True)
class ParamSpec:
    default: float
    kind: ParamType
    min_value: float
    max_value: float
    why: str


# Defaults are PX4 v1.14/1.15 multicopter defaults unless the comment says otherwise.
PARAM_SPECS: dict[str, ParamSpec] = {
    "MIS_TAKEOFF_ALT": ParamSpec(2.5, "f", 0.0, 80.0, "takeoff altitude above home, m"),
    "RTL_RETURN_ALT": ParamSpec(60.0, "f", 0.0, 150.0, "return: climb to at least this height above home, m"),
    "MPC_XY_CRUISE": ParamSpec(5.0, "f", 0.5, 20.0, "horizontal speed in auto modes (takeoff, return), m/s"),
    "MPC_XY_VEL_MAX": ParamSpec(12.0, "f", 0.5, 20.0, "horizontal velocity limit in every mode, m/s"),
    "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, "f", 0.5, 8.0, "climb rate limit, m/s"),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, "f", 0.5, 4.0, "descent rate limit, m/s"),
    "MPC_ACC_HOR_MAX": ParamSpec(5.0, "f", 2.0, 15.0, "horizontal acceleration limit, m/s^2"),
    "MPC_ACC_UP_MAX": ParamSpec(4.0, "f", 1.0, 15.0, "upward acceleration limit, m/s^2"),
    "MPC_ACC_DOWN_MAX": ParamSpec(3.0, "f", 1.0, 15.0, "downward acceleration limit, m/s^2"),
    "MPC_XY_P": ParamSpec(0.95, "f", 0.0, 2.0, "horizontal position gain, 1/s"),
    "MPC_Z_P": ParamSpec(1.0, "f", 0.0, 1.5, "vertical position gain, 1/s"),
    "MPC_XY_VEL_P_ACC": ParamSpec(1.8, "f", 1.2, 5.0, "horizontal velocity gain, 1/s"),
    "MPC_Z_VEL_P_ACC": ParamSpec(4.0, "f", 2.0, 15.0, "vertical velocity gain, 1/s"),
    "MPC_TKO_SPEED": ParamSpec(1.5, "f", 1.0, 5.0, "takeoff climb rate, m/s"),
    "MPC_LAND_SPEED": ParamSpec(0.7, "f", 0.6, 3.0, "landing descent rate, m/s"),
    "MPC_YAWRAUTO_MAX": ParamSpec(45.0, "f", 5.0, 360.0, "yaw rate limit in auto and offboard modes, deg/s"),
    "MC_YAWRATE_MAX": ParamSpec(200.0, "f", 0.0, 1800.0, "yaw rate limit for yaw-rate setpoints, deg/s"),
    "MC_YAW_P": ParamSpec(2.8, "f", 0.0, 5.0, "yaw angle gain, 1/s"),
    "COM_OF_LOSS_T": ParamSpec(1.0, "f", 0.0, 60.0, "offboard setpoints older than this = offboard lost, s"),
    "COM_OBL_RC_ACT": ParamSpec(
        0,
        "i",
        0,
        7,
        "offboard loss action: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold, 6 terminate, 7 disarm",
    ),
    "COM_DISARM_LAND": ParamSpec(2.0, "f", -1.0, 20.0, "auto-disarm this long after landing, s (<0 off)"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, "f", -1.0, 20.0, "auto-disarm if armed this long without takeoff, s (<0 off)"),
    "LNDMC_TRIG_TIME": ParamSpec(1.0, "f", 0.1, 10.0, "land detector: on ground and still this long = landed, s"),
    "MPC_VEL_MANUAL": ParamSpec(10.0, "f", 3.0, 20.0, "position mode: horizontal speed at full stick, m/s"),
    "MPC_THR_HOVER": ParamSpec(0.5, "f", 0.1, 0.8, "hover thrust (offboard attitude thrust that holds altitude)"),
    "NAV_ACC_RAD": ParamSpec(2.0, "f", 0.05, 200.0, "mission: horizontal acceptance radius of waypoints, m"),
    "GF_ACTION": ParamSpec(
        2, "i", 0, 5, "geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land"
    ),
    "GF_MAX_HOR_DIST": ParamSpec(0.0, "f", 0.0, 10000.0, "geofence: max horizontal distance from home, m (0 off)"),
    "GF_MAX_VER_DIST": ParamSpec(0.0, "f", 0.0, 10000.0, "geofence: max height above home, m (0 off)"),
    "COM_RC_LOSS_T": ParamSpec(
        0.5, "f", 0.0, 35.0, "manual control (RC / MANUAL_CONTROL) older than this = RC lost, s"
    ),
    "NAV_RCL_ACT": ParamSpec(2, "i", 0, 6, "RC loss action: 0 none, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm"),
    "COM_RCL_EXCEPT": ParamSpec(0, "i", 0, 7, "RC loss ignored in: bit 0 mission, bit 1 hold, bit 2 offboard"),
    # EKF2 (PX4 ekf2 module): GPS and external-vision (EV) aiding, see estimator.py
    "EKF2_GPS_CTRL": ParamSpec(
        7, "i", 0, 15, "GNSS aiding: bit 0 lon/lat, 1 altitude, 2 3D velocity, 3 dual antenna heading; 0 = no GPS"
    ),
    "EKF2_EV_CTRL": ParamSpec(
        0, "i", 0, 15, "EV aiding: bit 0 horizontal position, 1 vertical position, 2 velocity, 3 yaw"
    ),
    "EKF2_HGT_REF": ParamSpec(1, "i", 0, 3, "height reference: 0 baro, 1 GNSS, 2 range sensor, 3 vision"),
    "EKF2_EV_DELAY": ParamSpec(0.0, "f", 0.0, 300.0, "EV measurement delay relative to the IMU, ms"),
    "EKF2_EV_NOISE_MD": ParamSpec(
        0, "i", 0, 1, "EV noise: 0 message variance, parameters as lower bound; 1 parameters"
    ),
    "EKF2_EV_QMIN": ParamSpec(0, "i", 0, 100, "EV samples with a quality below this are not fused"),
    "EKF2_EVP_NOISE": ParamSpec(0.1, "f", 0.01, 10.0, "EV position noise (lower bound), m"),
    "EKF2_EVP_GATE": ParamSpec(5.0, "f", 1.0, 100.0, "EV position innovation gate, standard deviations"),
    "EKF2_EVA_NOISE": ParamSpec(0.1, "f", 0.05, 10.0, "EV angle noise (lower bound), rad"),
    "EKF2_NOAID_TOUT": ParamSpec(
        5000000, "i", 500000, 50000000, "inertial dead reckoning this long without aiding = position invalid, us"
    ),
    "COM_POSCTL_NAVL": ParamSpec(
        0, "i", 0, 1, "position loss in Position mode with RC: 0 Altitude/Manual, 1 Land/Descend"
    ),
    "COM_ARM_WO_GPS": ParamSpec(1, "i", 0, 1, "arming without GPS: 1 allowed (indoors), 0 refused"),
    "MAV_SYS_ID": ParamSpec(1, "i", 1, 1, "MAVLink system id (fixed at 1 here)"),
    "SYS_AUTOSTART": ParamSpec(4001, "i", 0, 9999999, "airframe: 4001 = generic quadrotor x"),
    # Not in PX4: the mock's own model parameters.
    "SIM_LAG_T": ParamSpec(0.15, "f", 0.0, 1.0, "mock only: first-order lag of the acceleration response, s"),
    "SIM_EKF_RW": ParamSpec(0.01, "f", 0.0, 1.0, "mock only: random walk of the EV-aided estimate's error, m/sqrt(s)"),
    "SIM_BAT_V": ParamSpec(16.2, "f", 0.0, 60.0, "mock only: battery voltage reported, V"),
}


def encode_value(value: float, kind: ParamType) -> float:
    """The float that goes into PARAM_VALUE.param_value (INT32 bytewise, like PX4)."""
    if kind == "i":
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_value(wire: float, kind: ParamType) -> float:
    """Inverse of encode_value for a PARAM_SET.param_value."""
    if kind == "i":
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


class Params:
    """Thread-safe parameter store: the defaults above plus overrides."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, float] = {name: spec.default for name, spec in PARAM_SPECS.items()}
        self.version = 0  # bumps on every change, so users can cache derived values
        for name, value in (overrides or {}).items():
            self.set(name, value)

    @staticmethod
    def names() -> list[str]:
        """Parameter names in index order (the PARAM_VALUE param_index)."""
        return list(PARAM_SPECS)

    def spec(self, name: str) -> ParamSpec:
        try:
            return PARAM_SPECS[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def get(self, name: str) -> float:
        self.spec(name)
        with self._lock:
            return self._values[name]

    def __getitem__(self, name: str) -> float:
        return self.get(name)

    def set(self, name: str, value: float) -> float:
        """Set a value after checking type and range; returns the stored value."""
        spec = self.spec(name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ParamError(f"{name}: {value!r} is not a finite number")
        if spec.kind == "i" and float(value) != int(value):
            raise ParamError(f"{name} is an integer parameter, got {value!r}")
        if not spec.min_value <= value <= spec.max_value:
            raise ParamError(f"{name}: {value!r} outside [{spec.min_value}, {spec.max_value}]")
        stored = float(int(value)) if spec.kind == "i" else float(value)
        with self._lock:
            self._values[name] = stored
            self.version += 1
        return stored

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self._values)
