"""PX4 custom_mode encoding, as MAVSDK decodes it."""

import pytest

from sim.autopilot.modes import FlightMode, ModeError, mode_from_custom, mode_from_main_sub


class TestCustomMode:
    def test_known_values(self) -> None:
        assert FlightMode.OFFBOARD.custom_mode == 6 << 16
        assert FlightMode.HOLD.custom_mode == 4 << 16 | 3 << 24
        assert FlightMode.LAND.custom_mode == 4 << 16 | 6 << 24

    @pytest.mark.parametrize("mode", list(FlightMode))
    def test_round_trip(self, mode: FlightMode) -> None:
        assert mode_from_custom(mode.custom_mode) == mode
        assert mode_from_main_sub(*mode.value) == mode

    def test_auto_without_sub_is_hold(self) -> None:
        assert mode_from_main_sub(4, 0) == FlightMode.HOLD

    def test_mission_and_orbit(self) -> None:
        assert mode_from_main_sub(4, 4) == FlightMode.MISSION
        assert FlightMode.ORBIT.custom_mode == 3 << 16 | 1 << 24  # PX4: POSCTL main, ORBIT sub

    @pytest.mark.parametrize("main,sub", [(4, 9), (0, 0), (5, 0), (99, 0)])
    def test_unsupported(self, main: int, sub: int) -> None:
        with pytest.raises(ModeError):
            mode_from_main_sub(main, sub)
