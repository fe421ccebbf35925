"""Parameters: PX4 defaults, checked sets, bytewise INT32 encoding, the --param parser."""

import math

import pytest

from common.cli import UserError
from sim.autopilot.params import PARAM_SPECS, ParamError, Params, decode_value, encode_value
from sim.autopilot_node import parse_params


class TestParams:
    def test_px4_defaults(self) -> None:
        p = Params()
        assert p["MIS_TAKEOFF_ALT"] == 2.5
        assert p["COM_OF_LOSS_T"] == 1.0
        assert p["COM_OBL_RC_ACT"] == 0
        assert p["COM_DISARM_LAND"] == 2.0 and p["COM_DISARM_PRFLT"] == 10.0

    def test_overrides_and_set(self) -> None:
        p = Params({"MIS_TAKEOFF_ALT": 1.5})
        assert p["MIS_TAKEOFF_ALT"] == 1.5
        version = p.version
        assert p.set("COM_OBL_RC_ACT", 4) == 4.0
        assert p.version == version + 1

    @pytest.mark.parametrize(
        "name,value",
        [
            ("NOPE", 1.0),
            ("MIS_TAKEOFF_ALT", math.nan),
            ("MIS_TAKEOFF_ALT", -1.0),
            ("COM_OBL_RC_ACT", 2.5),
            ("COM_OBL_RC_ACT", 8),
            ("MIS_TAKEOFF_ALT", True),
            ("MIS_TAKEOFF_ALT", "2"),
        ],
    )
    def test_bad_values_raise_and_keep_the_old_value(self, name: str, value: object) -> None:
        p = Params()
        with pytest.raises(ParamError):
            p.set(name, value)  # type: ignore[arg-type]
        if name in PARAM_SPECS:
            assert p[name] == PARAM_SPECS[name].default

    def test_index_order_is_stable(self) -> None:
        assert Params.names() == list(PARAM_SPECS)


class TestEncoding:
    @pytest.mark.parametrize("value", [0, 1, 4, 7, 4001, -1])
    def test_int32_bytewise_round_trip(self, value: int) -> None:
        wire = encode_value(value, "i")
        assert decode_value(wire, "i") == value
        if value > 0:  # bytewise: the float is NOT the number itself (a tiny denormal)
            assert wire != float(value)

    def test_float_is_plain(self) -> None:
        assert encode_value(2.5, "f") == 2.5 and decode_value(2.5, "f") == 2.5


class TestParseParams:
    def test_parses_numbers(self) -> None:
        assert parse_params(["MIS_TAKEOFF_ALT=1.5", "COM_OBL_RC_ACT=4"]) == {
            "MIS_TAKEOFF_ALT": 1.5,
            "COM_OBL_RC_ACT": 4,
        }

    @pytest.mark.parametrize("item", ["MIS_TAKEOFF_ALT", "MIS_TAKEOFF_ALT=high", "FOO=1", "COM_OBL_RC_ACT=9"])
    def test_user_errors(self, item: str) -> None:
        with pytest.raises(UserError):
            parse_params([item])
