"""Telemetry the mock autopilot streams: what MAVSDK and QGroundControl read, at PX4's link rates.

`Snapshot` is the vehicle as the telemetry sees it at one instant; `build(msg_id, snap)` turns it
into a MAVLink message; `Streams` schedules each message at its rate and obeys
SET_MESSAGE_INTERVAL. Default rates are PX4's `mavlink` module rates for an onboard link
(`-m onboard`, PX4 SITL's 14540 link) and for a normal GCS link.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.autopilot.dynamics import RigidState
from sim.autopilot.link import mavlink
from sim.autopilot.modes import MAIN_AUTO, MAIN_OFFBOARD, FlightMode

EARTH_RADIUS_M = 6_371_000.0
PX4_VERSION = (1, 15, 0)  # reported in AUTOPILOT_VERSION
# AUTOPILOT_VERSION.flight_custom_version: PX4 puts the first 8 bytes of its git hash here; clients show it
# and some treat all zeros as "unknown firmware". This is the mock's own fixed, made-up hash.
FIRMWARE_GIT_HASH = bytes.fromhex("f0a4c9b1d2e3f405")

ID = {
    name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
    for name in (
        "HEARTBEAT",
        "SYS_STATUS",
        "SYSTEM_TIME",
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "GPS_RAW_INT",
        "HOME_POSITION",
        "EXTENDED_SYS_STATE",
        "BATTERY_STATUS",
        "ALTITUDE",
        "VFR_HUD",
        "ODOMETRY",
        "AUTOPILOT_VERSION",
        "MISSION_CURRENT",
        "ESTIMATOR_STATUS",
    )
}

# PX4 mavlink_main.cpp, MAVLINK_MODE_ONBOARD (GPS_RAW_INT there is "as fast as the GPS": 10 Hz here)
ONBOARD_RATES_HZ: dict[int, float] = {
    ID["HEARTBEAT"]: 1.0,
    ID["SYS_STATUS"]: 5.0,
    ID["SYSTEM_TIME"]: 1.0,
    ID["ATTITUDE"]: 100.0,
    ID["ATTITUDE_QUATERNION"]: 50.0,
    ID["LOCAL_POSITION_NED"]: 30.0,
    ID["GLOBAL_POSITION_INT"]: 50.0,
    ID["GPS_RAW_INT"]: 10.0,
    ID["HOME_POSITION"]: 0.5,
    ID["EXTENDED_SYS_STATE"]: 5.0,
    ID["BATTERY_STATUS"]: 0.5,
    ID["ALTITUDE"]: 10.0,
    ID["VFR_HUD"]: 10.0,
    ID["ODOMETRY"]: 30.0,
    ID["MISSION_CURRENT"]: 1.0,
    ID["ESTIMATOR_STATUS"]: 1.0,
}
# PX4 MAVLINK_MODE_NORMAL (what QGroundControl gets on 14550)
GCS_RATES_HZ: dict[int, float] = {
    ID["HEARTBEAT"]: 1.0,
    ID["SYS_STATUS"]: 1.0,
    ID["SYSTEM_TIME"]: 1.0,
    ID["ATTITUDE"]: 15.0,
    ID["ATTITUDE_QUATERNION"]: 0.0,
    ID["LOCAL_POSITION_NED"]: 1.0,
    ID["GLOBAL_POSITION_INT"]: 5.0,
    ID["GPS_RAW_INT"]: 1.0,
    ID["HOME_POSITION"]: 0.5,
    ID["EXTENDED_SYS_STATE"]: 1.0,
    ID["BATTERY_STATUS"]: 0.5,
    ID["ALTITUDE"]: 1.0,
    ID["VFR_HUD"]: 4.0,
    ID["ODOMETRY"]: 0.0,
    ID["MISSION_CURRENT"]: 1.0,
    ID["ESTIMATOR_STATUS"]: 1.0,
}

# SYS_STATUS sensor bits MAVSDK turns into health: gyro, accel, mag, baro, GPS; plus "pre-arm checks pass"
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
)
# MISSION_INT: MAVSDK refuses missions without it ("Int messages are not supported"); FENCE and RALLY:
# the plans mission_type 1 and 2 are accepted. Not FTP: the FTP server here only says "no such file",
# and advertising it would send MAVSDK's parameter and metadata downloads there first.
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)


@dataclass(frozen=True)
class Origin:
    """Geodetic point of the local NED origin (PX4 SITL's default: Zurich)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def to_global(self, ned_m: np.ndarray) -> tuple[float, float, float]:
        """Local NED -> (lat_deg, lon_deg, alt_amsl_m), flat-earth (fine over a few km)."""
        lat = self.lat_deg + math.degrees(float(ned_m[0]) / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(float(ned_m[1]) / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m - float(ned_m[2])

    def to_local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return np.array([north, east, self.alt_amsl_m - alt_amsl_m])


@dataclass(frozen=True)
class Snapshot:
    """The vehicle at one instant, as telemetry reports it."""

    time_boot_ms: int
    time_unix_us: int
    state: RigidState
    armed: bool
    mode: FlightMode
    landed_state: int
    home_ned_m: np.ndarray
    origin: Origin
    prearm_ok: bool
    battery_v: float
    battery_remaining_pct: int
    mission_seq: int = 0
    mission_total: int = 0
    fence_ok: bool = True
    position_valid: bool = True  # the estimator's horizontal position (EKF2 xy_valid)
    gps: bool = True  # GPS fused (EKF2_GPS_CTRL bit 0); indoors without it, no fix is reported
    estimator_flags: int = 0x7F  # ESTIMATOR_STATUS flags
    eph_epv_m: tuple[float, float] = (0.5, 0.8)


def heartbeat(s: Snapshot) -> Any:
    main = s.mode.value[0]
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if main in (MAIN_AUTO, MAIN_OFFBOARD):
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    else:
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if s.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, s.mode.custom_mode, status, 3
    )


def sys_status(s: Snapshot) -> Any:
    # The geofence is always present and enabled (PX4 checks GF_ACTION even without a fence plan);
    # its health bit clears only in a breach (MAVProxy shows "fence breach" when it is clear).
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    sensors = _SENSORS if s.gps else _SENSORS & ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
    health = sensors | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if s.prearm_ok else 0) | (fence if s.fence_ok else 0)
    present = sensors | mavlink.MAV_SYS_STATUS_PREARM_CHECK | fence
    return mavlink.MAVLink_sys_status_message(
        present, present, health, 250, int(s.battery_v * 1000), -1, s.battery_remaining_pct, 0, 0, 0, 0, 0, 0
    )


def system_time(s: Snapshot) -> Any:
    return mavlink.MAVLink_system_time_message(s.time_unix_us, s.time_boot_ms)


def attitude(s: Snapshot) -> Any:
    st = s.state
    r = st.rates_rad_s
    return mavlink.MAVLink_attitude_message(s.time_boot_ms, st.roll_rad, st.pitch_rad, st.yaw_rad, r[0], r[1], r[2])


def attitude_quaternion(s: Snapshot) -> Any:
    q = s.state.q_wxyz
    r = s.state.rates_rad_s
    return mavlink.MAVLink_attitude_quaternion_message(
        s.time_boot_ms, q[0], q[1], q[2], q[3], r[0], r[1], r[2], [0.0, 0.0, 0.0, 0.0]
    )


def local_position_ned(s: Snapshot) -> Any:
    p, v = s.state.position_ned_m, s.state.velocity_ned_m_s
    return mavlink.MAVLink_local_position_ned_message(s.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])


def _heading_cdeg(yaw_rad: float) -> int:
    return int(round(math.degrees(yaw_rad) % 360.0 * 100)) % 36000


def global_position_int(s: Snapshot) -> Any:
    lat, lon, alt = s.origin.to_global(s.state.position_ned_m)
    rel = float(s.home_ned_m[2] - s.state.position_ned_m[2])
    v = s.state.velocity_ned_m_s * 100.0
    return mavlink.MAVLink_global_position_int_message(
        s.time_boot_ms,
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        int(rel * 1000),
        int(v[0]),
        int(v[1]),
        int(v[2]),
        _heading_cdeg(s.state.yaw_rad),
    )


def gps_raw_int(s: Snapshot) -> Any:
    if not s.gps:  # no receiver fused (indoors): PX4 reports no fix
        return mavlink.MAVLink_gps_raw_int_message(
            s.time_unix_us, mavlink.GPS_FIX_TYPE_NO_GPS, 0, 0, 0, 65535, 65535, 65535, 65535, 0
        )
    lat, lon, alt = s.origin.to_global(s.state.position_ned_m)
    v = s.state.velocity_ned_m_s
    speed = float(np.linalg.norm(v[:2]))
    cog = _heading_cdeg(math.atan2(v[1], v[0])) if speed > 0.1 else 65535
    return mavlink.MAVLink_gps_raw_int_message(
        s.time_unix_us,
        mavlink.GPS_FIX_TYPE_3D_FIX,
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        80,
        120,
        int(speed * 100),
        cog,
        12,
        int(alt * 1000),
        500,
        800,
        200,
        0,
        0,
    )


def home_position(s: Snapshot) -> Any:
    lat, lon, alt = s.origin.to_global(s.home_ned_m)
    h = s.home_ned_m
    return mavlink.MAVLink_home_position_message(
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        h[0],
        h[1],
        h[2],
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        s.time_unix_us,
    )


def extended_sys_state(s: Snapshot) -> Any:
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, s.landed_state)


def battery_status(s: Snapshot) -> Any:
    cells = 4
    cell_mv = int(s.battery_v * 1000 / cells)
    voltages = [cell_mv] * cells + [65535] * (10 - cells)  # UINT16_MAX = no cell
    return mavlink.MAVLink_battery_status_message(
        0,
        mavlink.MAV_BATTERY_FUNCTION_ALL,
        mavlink.MAV_BATTERY_TYPE_LIPO,
        2500,
        voltages,
        800 if s.armed else 50,
        -1,
        -1,
        s.battery_remaining_pct,
        0,
        mavlink.MAV_BATTERY_CHARGE_STATE_OK,
        [0, 0, 0, 0],
        0,
        0,
    )


def altitude(s: Snapshot) -> Any:
    _, _, amsl = s.origin.to_global(s.state.position_ned_m)
    local = -float(s.state.position_ned_m[2])
    rel = float(s.home_ned_m[2] - s.state.position_ned_m[2])
    return mavlink.MAVLink_altitude_message(s.time_unix_us, amsl, amsl, local, rel, math.nan, s.state.height_m)


def vfr_hud(s: Snapshot) -> Any:
    v = s.state.velocity_ned_m_s
    _, _, amsl = s.origin.to_global(s.state.position_ned_m)
    throttle = 50 if s.armed and not s.state.on_ground else 0
    return mavlink.MAVLink_vfr_hud_message(
        0.0, float(np.linalg.norm(v[:2])), _heading_cdeg(s.state.yaw_rad) // 100, throttle, amsl, -float(v[2])
    )


def odometry(s: Snapshot) -> Any:
    """LOCAL_NED pose, body FRD velocity, as PX4 streams it."""
    st = s.state
    c, sn = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
    v = st.velocity_ned_m_s
    v_body = (c * v[0] + sn * v[1], -sn * v[0] + c * v[1], v[2])  # yaw-only rotation: small tilt
    p, q, r = st.position_ned_m, st.q_wxyz, st.rates_rad_s
    unknown = [math.nan] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        s.time_unix_us,
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        p[0],
        p[1],
        p[2],
        list(q),
        v_body[0],
        v_body[1],
        v_body[2],
        r[0],
        r[1],
        r[2],
        unknown,
        unknown,
        0,
        mavlink.MAV_ESTIMATOR_TYPE_NAIVE,
        100,
    )


def estimator_status(s: Snapshot) -> Any:
    """ESTIMATOR_STATUS: what the EKF trusts (flags), its accuracy (eph/epv) and test ratios."""
    eph, epv = s.eph_epv_m
    return mavlink.MAVLink_estimator_status_message(
        s.time_unix_us, s.estimator_flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, eph, epv
    )


def autopilot_version(s: Snapshot) -> Any:
    major, minor, patch = PX4_VERSION
    sw = major << 24 | minor << 16 | patch << 8 | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
    return mavlink.MAVLink_autopilot_version_message(
        _CAPABILITIES, sw, sw, 0, 0, list(FIRMWARE_GIT_HASH), [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x4650524B, [0] * 18
    )


def mission_current(s: Snapshot) -> Any:
    """MISSION_CURRENT with PX4's mission_state: 1 no mission, 2 not started, 3 active, 5 complete."""
    state = 1 if s.mission_total == 0 else (3 if s.mode == FlightMode.MISSION else 2)
    if s.mission_total and s.mission_seq >= s.mission_total:
        state = 5  # MISSION_STATE_COMPLETE
    return mavlink.MAVLink_mission_current_message(
        s.mission_seq, s.mission_total, state, 1 if s.mode == FlightMode.MISSION else 0
    )


PROTOCOL_VERSION_ID = 300  # PROTOCOL_VERSION is not in pymavlink's dialect: encoded by hand below


class _ProtocolVersion:
    """PROTOCOL_VERSION (300): MAVLink 2.0 supported, 1.0 minimum, like PX4's answer to
    MAV_CMD_REQUEST_PROTOCOL_VERSION. Hashes are the first 8 bytes of the spec's and library's git
    hashes; unknown here, so zeros (allowed by the spec: 'zero if unknown')."""

    msgname = "PROTOCOL_VERSION"
    _CRC_EXTRA = 217

    def get_type(self) -> str:
        return self.msgname

    def pack(self, mav: Any) -> bytes:
        payload = struct.pack("<HHH8B8B", 200, 100, 200, *([0] * 16))
        msg = mavlink.MAVLink_message(PROTOCOL_VERSION_ID, self.msgname)
        msg._payload = payload
        return bytes(msg._pack(mav, self._CRC_EXTRA, payload))


def protocol_version() -> Any:
    return _ProtocolVersion()


BUILDERS: dict[int, Callable[[Snapshot], Any]] = {
    ID["HEARTBEAT"]: heartbeat,
    ID["SYS_STATUS"]: sys_status,
    ID["SYSTEM_TIME"]: system_time,
    ID["ATTITUDE"]: attitude,
    ID["ATTITUDE_QUATERNION"]: attitude_quaternion,
    ID["LOCAL_POSITION_NED"]: local_position_ned,
    ID["GLOBAL_POSITION_INT"]: global_position_int,
    ID["GPS_RAW_INT"]: gps_raw_int,
    ID["HOME_POSITION"]: home_position,
    ID["EXTENDED_SYS_STATE"]: extended_sys_state,
    ID["BATTERY_STATUS"]: battery_status,
    ID["ALTITUDE"]: altitude,
    ID["VFR_HUD"]: vfr_hud,
    ID["ODOMETRY"]: odometry,
    ID["ESTIMATOR_STATUS"]: estimator_status,
    ID["AUTOPILOT_VERSION"]: autopilot_version,
    ID["MISSION_CURRENT"]: mission_current,
}


# Withheld while the horizontal position estimate is invalid, so a client sees no stale position as
# current (MAVSDK marks local position ok on every LOCAL_POSITION_NED).
NEEDS_POSITION = (ID["LOCAL_POSITION_NED"], ID["ODOMETRY"], ID["GLOBAL_POSITION_INT"])


def build(msg_id: int, snap: Snapshot) -> Any:
    """The message `msg_id` for this snapshot, None if withheld (KeyError if this autopilot cannot produce it)."""
    if msg_id in NEEDS_POSITION and not snap.position_valid:
        return None
    return BUILDERS[msg_id](snap)


class Streams:
    """Per-link message schedule. Intervals in seconds; 0 = not streamed."""

    def __init__(self, rates_hz: dict[int, float], max_rate_hz: float) -> None:
        self._defaults = {mid: (1.0 / hz if hz > 0 else 0.0) for mid, hz in rates_hz.items()}
        self._min_interval_s = 1.0 / max_rate_hz
        self._interval_s = dict(self._defaults)
        self._next_s: dict[int, float] = {}

    def interval_s(self, msg_id: int) -> float:
        return self._interval_s.get(msg_id, 0.0)

    def set_interval_us(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 stop, 0 default rate, >0 interval. False = unknown message."""
        if msg_id not in BUILDERS or msg_id == ID["AUTOPILOT_VERSION"]:
            return False
        if interval_us < 0:
            self._interval_s[msg_id] = 0.0
        elif interval_us == 0:
            self._interval_s[msg_id] = self._defaults.get(msg_id, 0.0)
        else:
            self._interval_s[msg_id] = max(interval_us * 1e-6, self._min_interval_s)
        self._next_s.pop(msg_id, None)
        return True

    def due(self, now_s: float) -> list[int]:
        """Messages to send now. Keeps the average rate exact; after a stall it resyncs, never bursts."""
        out = []
        for msg_id, interval in self._interval_s.items():
            if interval <= 0:
                continue
            next_s = self._next_s.get(msg_id, now_s)
            if now_s >= next_s:
                out.append(msg_id)
                next_s += interval
                self._next_s[msg_id] = next_s if next_s > now_s - interval else now_s + interval
        return out
