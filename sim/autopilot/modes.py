"""PX4 flight modes and their MAVLink encoding (HEARTBEAT.custom_mode, DO_SET_MODE params).

PX4 packs its mode into custom_mode as main_mode << 16 | sub_mode << 24 (px4_custom_mode.h);
MAVSDK decodes the heartbeat with the same table to report flight_mode.
"""

from __future__ import annotations

from enum import Enum

# PX4 main modes
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
# PX4 POSCTL sub modes
SUB_POSCTL_ORBIT = 1
# PX4 AUTO sub modes
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6


class FlightMode(Enum):
    """Modes the mock flies; value = (main, sub)."""

    MANUAL = (MAIN_MANUAL, 0)
    ALTCTL = (MAIN_ALTCTL, 0)
    POSCTL = (MAIN_POSCTL, 0)
    ORBIT = (MAIN_POSCTL, SUB_POSCTL_ORBIT)  # PX4 reports NAVIGATION_STATE_ORBIT as POSCTL/ORBIT
    MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)
    TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
    LAND = (MAIN_AUTO, SUB_AUTO_LAND)
    RETURN = (MAIN_AUTO, SUB_AUTO_RTL)
    OFFBOARD = (MAIN_OFFBOARD, 0)
    STABILIZED = (MAIN_STABILIZED, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return main << 16 | sub << 24


class ModeError(ValueError):
    """A mode request that does not name a mode this autopilot flies."""


def mode_from_custom(custom_mode: int) -> FlightMode:
    """HEARTBEAT.custom_mode -> FlightMode."""
    return mode_from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def mode_from_main_sub(main: int, sub: int) -> FlightMode:
    """DO_SET_MODE param2/param3 -> FlightMode. AUTO without a sub mode means HOLD, as in PX4."""
    if main == MAIN_AUTO:
        if sub in (0, SUB_AUTO_LOITER):
            return FlightMode.HOLD
        for mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RETURN, FlightMode.MISSION):
            if mode.value[1] == sub:
                return mode
        raise ModeError(f"AUTO sub mode {sub} is not supported")
    if main == MAIN_POSCTL and sub == SUB_POSCTL_ORBIT:
        return FlightMode.ORBIT
    for mode in FlightMode:
        if mode.value == (main, 0):
            return mode
    raise ModeError(f"PX4 main mode {main} is not supported")
