import math
import zlib
from collections import Counter

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import (
    GRID_CODEC,
    MAP,
    MAP_CLASSES,
    MAX_PAYLOAD_BYTES,
    MAX_PAYLOAD_BYTES_BY_TYPE,
    SIM_DEPTH,
    SIM_STATE,
    STATUS,
    TOPICS,
    Command,
    DepthFrame,
    GridChannel,
    Header,
    LocalMap,
    MessageError,
    Proposals,
    Status,
    VehicleState,
    decode,
    encode,
)


def one_hot_grid(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, size=(rows, cols))
    grid = np.zeros((4, rows, cols), np.uint8)
    for c in range(3):
        grid[c] = labels == c
    grid[3] = rng.integers(0, 2, size=(rows, cols))
    return grid


def a_map(rows: int = 16, cols: int = 16, seq: int = 1) -> LocalMap:
    return LocalMap(Header("drone1", seq, 123), one_hot_grid(rows, cols), 0.05, 1.0, -2.0, 0.3, -1.0)


def a_proposals(k: int = 4, t: int = 16) -> Proposals:
    rng = np.random.default_rng(1)
    wp = rng.uniform(0, 128, size=(k, t, 2)).astype(np.float32)
    return Proposals(Header("drone1", 7, 456), 3, wp, wp + 1, np.linspace(0, 1, k, dtype=np.float32), 1, 12.5, -1.0, 99)


def examples():
    return [
        a_map(),
        a_proposals(),
        Command(Header("drone1", 1, 2), "route", ["left", "straight"], 0.0),
        Command(Header("drone1", 2, 3), "heading", [], 1.2),
        Command(Header("drone1", 2, 3), "heading", [], -0.4, 7.5),
        Status(Header("drone1", 3, 4), "onboard", "flying", 1.0, 2.0, -1.0, 0.1, True, "OFFBOARD", {"rejected": 2}),
        VehicleState(Header("drone1", 4, 5), np.array([1.0, 2, -1]), np.zeros(3), np.array([1.0, 0, 0, 0])),
        DepthFrame(
            Header("drone1", 5, 6), np.arange(48 * 64, dtype=np.uint16).reshape(48, 64), 60.0, 60.0, 32.0, 24.0, 0.001
        ),
    ]


def assert_same(a, b):
    assert type(a) is type(b)
    for name, value in vars(a).items():
        other = getattr(b, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, other)
            assert value.dtype == other.dtype or value.dtype.kind == other.dtype.kind
        else:
            assert value == other, name


class TestRoundTrip:
    @pytest.mark.parametrize("msg", examples(), ids=lambda m: m.TYPE)
    def test_examples(self, msg):
        assert_same(msg, decode(encode(msg)))

    @settings(max_examples=40, deadline=None)
    @given(st.integers(1, 64), st.integers(1, 64), st.integers(0, 2**40), st.floats(-3, 3), st.floats(-100, 100))
    def test_map_property(self, rows, cols, seq, yaw, north):
        msg = LocalMap(Header("d-1", seq, seq * 10), one_hot_grid(rows, cols, seq % 7), 0.05, north, 0.0, yaw, -1.0)
        assert_same(msg, decode(encode(msg), LocalMap))

    @settings(max_examples=40, deadline=None)
    @given(st.integers(1, 8), st.integers(1, 32), st.integers(-1, 0))
    def test_proposals_property(self, k, t, chosen):
        msg = a_proposals(k, t)
        msg.chosen = chosen
        assert_same(msg, decode(encode(msg), Proposals))


class TestRejects:
    def test_wrong_version(self):
        obj = msgpack.unpackb(encode(a_map()))
        obj["schema"] = 999
        with pytest.raises(MessageError, match="schema version"):
            decode(msgpack.packb(obj))

    def test_wrong_type_expected(self):
        with pytest.raises(MessageError, match="expected"):
            decode(encode(a_map()), Proposals)

    def test_wrong_dtype(self):
        obj = msgpack.unpackb(encode(a_proposals()))
        obj["scores"]["dtype"] = "<f8"
        with pytest.raises(MessageError, match="scores: dtype"):
            decode(msgpack.packb(obj))

    def test_wrong_shape(self):
        obj = msgpack.unpackb(encode(a_proposals()))
        obj["scores"]["shape"] = [5]
        with pytest.raises(MessageError, match="bytes for shape"):
            decode(msgpack.packb(obj))
        obj = msgpack.unpackb(encode(a_map()))
        obj["grid"]["cols"] = 17
        with pytest.raises(MessageError, match="inflate"):
            decode(msgpack.packb(obj))

    def test_not_one_hot(self):
        msg = a_map()
        msg.grid[0, 0, 0] = msg.grid[1, 0, 0] = 1
        msg.grid[2, 0, 0] = 0
        with pytest.raises(MessageError, match="one-hot"):
            encode(msg)

    def test_nan_array(self):
        msg = a_proposals()
        obj = msgpack.unpackb(encode(msg))
        wp = msg.waypoints_ne.copy()
        wp[0, 0, 0] = np.nan
        obj["waypoints_ne"]["data"] = wp.tobytes()
        with pytest.raises(MessageError, match="NaN"):
            decode(msgpack.packb(obj))

    @pytest.mark.parametrize("value", [math.nan, math.inf, "1.0", None])
    def test_bad_scalar(self, value):
        obj = msgpack.unpackb(encode(a_map()))
        obj["resolution_m"] = value
        with pytest.raises(MessageError, match="resolution_m"):
            decode(msgpack.packb(obj))

    def test_out_of_range(self):
        msg = a_proposals()
        msg.scores[0] = 2.0
        with pytest.raises(MessageError, match="scores"):
            encode(msg)
        msg = a_proposals()
        msg.chosen = 4
        with pytest.raises(MessageError, match="chosen"):
            decode(msgpack.packb({**msgpack.unpackb(encode(a_proposals())), "chosen": 4}))

    def test_bad_command(self):
        with pytest.raises(MessageError, match="kind"):
            encode(Command(Header("drone1", 1, 1), "selfdestruct"))
        with pytest.raises(MessageError, match="route"):
            encode(Command(Header("drone1", 1, 1), "route", ["up"]))
        for distance in (-1.0, 2e4, float("nan")):  # a goal behind the drone, past any map, or no number at all
            with pytest.raises(MessageError, match="goal_distance_m"):
                encode(Command(Header("drone1", 1, 1), "heading", [], 0.5, distance))
        old = msgpack.unpackb(encode(Command(Header("drone1", 1, 1), "heading", [], 0.5)))
        del old["goal_distance_m"]  # a sender from before the field: the distance is not known
        assert decode(msgpack.packb(old)).goal_distance_m == 0.0

    def test_bad_quaternion(self):
        with pytest.raises(MessageError, match="unit quaternion"):
            encode(VehicleState(Header("drone1", 1, 1), np.zeros(3), np.zeros(3), np.array([2.0, 0, 0, 0])))

    def test_bad_drone_id(self):
        obj = msgpack.unpackb(encode(a_map()))
        obj["drone_id"] = "a/b"
        with pytest.raises(MessageError, match="drone_id"):
            decode(msgpack.packb(obj))

    def test_extra_and_missing_fields(self):
        obj = msgpack.unpackb(encode(a_map()))
        with pytest.raises(MessageError, match="unexpected"):
            decode(msgpack.packb({**obj, "evil": 1}))
        del obj["grid"]
        with pytest.raises(MessageError, match="missing field 'grid'"):
            decode(msgpack.packb(obj))

    def test_oversize(self):
        with pytest.raises(MessageError, match="exceeds"):
            decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1))

    @pytest.mark.parametrize("msg", examples(), ids=lambda m: m.TYPE)
    def test_every_truncation_rejected(self, msg):
        payload = encode(msg)
        step = max(1, len(payload) // 200)
        for cut in range(0, len(payload), step):
            with pytest.raises(MessageError):
                decode(payload[:cut])

    @settings(max_examples=200, deadline=None)
    @given(st.binary(max_size=512))
    def test_garbage_never_crashes(self, data):
        with pytest.raises(MessageError):
            decode(data)

    @settings(max_examples=100, deadline=None)
    @given(
        st.dictionaries(
            st.sampled_from(["schema", "type", "drone_id", "seq", "stamp_ns", "grid", "x"]),
            st.one_of(st.integers(-(2**63), 2**63 - 1), st.text(max_size=5), st.none(), st.binary(max_size=8)),
        )
    )
    def test_garbage_maps_never_crash(self, obj):
        with pytest.raises(MessageError):
            decode(msgpack.packb(obj))


# Values a hostile peer can put in any field: every msgpack type, nested, including the shapes and sizes that
# used to get through (huge shapes, long lists, floats and bools where ints belong).
_ANY = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**63), 2**64 - 1),  # all msgpack can carry
        st.floats(allow_nan=True),
        st.text(max_size=20),
        st.binary(max_size=64),
    ),
    lambda inner: st.one_of(st.lists(inner, max_size=8), st.dictionaries(st.text(max_size=8), inner, max_size=8)),
    max_leaves=24,
)


def _mutated(msg_index: int, field: str, value: object) -> bytes:
    obj = msgpack.unpackb(encode(examples()[msg_index]))
    keys = sorted(obj)
    obj[keys[hash(field) % len(keys)] if field not in obj else field] = value
    return msgpack.packb(obj, use_bin_type=True)


def _decode_or_message_error(payload: bytes) -> str:
    """'valid' or 'refused'; anything but MessageError propagates and fails the test."""
    try:
        decode(payload)
    except MessageError:
        return "refused"
    return "valid"


class TestHostilePayloads:
    """Each case once got through as another exception, or cost seconds and hundreds of MB."""

    def test_huge_shape_with_no_data(self):
        obj = msgpack.unpackb(encode(a_proposals()))
        obj["waypoints_rc"] = {"dtype": "<f4", "shape": [4, 2**32, 2**32], "data": b""}
        with pytest.raises(MessageError, match="waypoints_rc"):
            decode(msgpack.packb(obj))
        obj = msgpack.unpackb(encode(a_map()))
        obj["grid"] = {**obj["grid"], "rows": 2**32, "cols": 2**32, "data": b""}
        with pytest.raises(MessageError, match="grid.rows"):
            decode(msgpack.packb(obj))

    def test_megabytes_of_empty_lists_are_refused_fast_and_small(self):
        import time
        import tracemalloc

        obj = msgpack.unpackb(encode(examples()[4]))  # a status
        obj["text"] = [[]] * (1024 * 1024)
        payload = msgpack.packb(obj)
        tracemalloc.start()
        t0 = time.perf_counter()
        with pytest.raises(MessageError):
            decode(payload)
        with pytest.raises(MessageError):
            decode(payload, Status)
        seconds, peak = time.perf_counter() - t0, tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert seconds < 0.5 and peak < 20e6, (seconds, peak)

    @pytest.mark.parametrize("schema", [1.0, True, "1", None])
    def test_schema_must_be_the_integer(self, schema):
        obj = msgpack.unpackb(encode(a_map()))
        obj["schema"] = schema
        with pytest.raises(MessageError, match="schema"):
            decode(msgpack.packb(obj))

    @pytest.mark.parametrize("drone_id", ["d\n", "d\x00", "", "x" * 65, "d/1"])
    def test_drone_id_is_matched_whole(self, drone_id):
        obj = msgpack.unpackb(encode(a_map()))
        obj["drone_id"] = drone_id
        with pytest.raises(MessageError, match="drone_id"):
            decode(msgpack.packb(obj))

    def test_size_limit_per_message_type(self):
        obj = msgpack.unpackb(encode(examples()[4]))
        obj["text"] = b"x" * 40_000  # a status beyond the largest valid one
        payload = msgpack.packb(obj)
        assert len(payload) > MAX_PAYLOAD_BYTES_BY_TYPE["status"]
        with pytest.raises(MessageError, match="exceeds"):
            decode(payload, Status)
        with pytest.raises(MessageError, match="exceeds"):
            decode(payload)

    @settings(max_examples=2000, deadline=None)
    @given(st.integers(0, 6), st.text(max_size=12), _ANY)
    def test_any_field_any_value_gives_a_message_or_message_error(self, i, field, value):
        _decode_or_message_error(_mutated(i, field, value))


@pytest.mark.bench
@pytest.mark.timeout(3600)
def test_fuzz_100k_only_message_error(pytestconfig: pytest.Config) -> None:
    """The long run: `pytest -m bench tests/common/test_messages.py -k fuzz_100k -s` (counts in docs/results.md)."""
    if "bench" not in (pytestconfig.getoption("markexpr") or ""):
        pytest.skip("100,000 cases run with -m bench; the suite runs the 2,000-case test of TestHostilePayloads")
    outcomes: Counter[str] = Counter()

    @settings(max_examples=100_000, deadline=None, database=None)
    @given(st.integers(0, 6), st.text(max_size=12), _ANY)
    def case(i: int, field: str, value: object) -> None:
        outcomes[_decode_or_message_error(_mutated(i, field, value))] += 1

    case()
    print(f"fuzzed decode: {sum(outcomes.values())} payloads, {dict(outcomes)}, no other exception")
    assert sum(outcomes.values()) >= 100_000


def _with_grid(**grid: object) -> bytes:
    obj = msgpack.unpackb(encode(a_map()))
    obj["grid"] = {**obj["grid"], **grid}
    return msgpack.packb(obj, use_bin_type=True)


def _packed(classes: list[int], track: list[int]) -> bytes:
    """Raw packed grid bytes, built by hand from the format's description (not by the encoder)."""
    n = len(classes)
    cls = classes + [0] * (-n % 4)
    class_bytes = bytes((cls[i] << 6) | (cls[i + 1] << 4) | (cls[i + 2] << 2) | cls[i + 3] for i in range(0, n, 4))
    return class_bytes + np.packbits(np.array(track, np.uint8)).tobytes()


class TestPackedGrid:
    """The map's grid on the wire: 2-bit class + track bit per cell, zlib (common.messages.GRID_CODEC)."""

    def test_layout_matches_the_description(self):
        grid = np.zeros((4, 1, 5), np.uint8)
        labels = [0, 1, 2, 2, 1]
        for j, c in enumerate(labels):
            grid[c, 0, j] = 1
        grid[3, 0, 1] = 1
        msg = LocalMap(Header("drone1", 1, 1), grid, 0.05, 0.0, 0.0, 0.0, -1.0)
        wire = msgpack.unpackb(encode(msg))["grid"]
        assert wire["codec"] == GRID_CODEC and (wire["rows"], wire["cols"]) == (1, 5)
        assert zlib.decompress(wire["data"]) == _packed(labels, [0, 1, 0, 0, 0])
        assert_same(msg, decode(encode(msg)))

    def test_a_128_map_is_small(self):
        grid = np.zeros((4, 128, 128), np.uint8)
        grid[GridChannel.UNKNOWN] = 1
        grid[GridChannel.UNKNOWN, 40:90, 50:80] = 0
        grid[GridChannel.FREE, 40:90, 50:80] = 1
        grid[GridChannel.TRACK, 60:64, 60:64] = 1
        payload = encode(LocalMap(Header("drone1", 1, 1), grid, 0.05, 0.0, 0.0, 0.0, -1.0))
        assert len(payload) < 1024, len(payload)  # 64 KiB as one byte per cell and channel

    def test_decompression_bomb_is_refused_without_inflating_it(self):
        import tracemalloc

        bomb = zlib.compress(b"\x00" * (256 * 1024 * 1024), 9)  # 256 MiB of zeros in ~250 KiB
        payload = _with_grid(rows=16, cols=16, data=bomb)
        tracemalloc.start()
        with pytest.raises(MessageError, match="inflate"):
            decode(payload, LocalMap)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 5e6, peak

    @pytest.mark.parametrize(
        "grid, match",
        [
            ({"codec": "raw"}, "codec"),
            ({"data": b"not zlib"}, "zlib"),
            ({"data": zlib.compress(_packed([0] * 256, [0] * 256)[:-1])}, "inflate"),  # one byte short
            ({"data": zlib.compress(_packed([0] * 256, [0] * 256)) + b"x"}, "inflate"),  # trailing bytes
            ({"data": zlib.compress(_packed([3] + [0] * 255, [0] * 256))}, "class code"),
            ({"rows": 1, "cols": 3, "data": zlib.compress(_packed([0, 0, 0, 1], [0, 0, 0, 0]))}, "beyond"),
            ({"rows": 1, "cols": 3, "data": zlib.compress(_packed([0, 0, 0], [0, 0, 0, 1]))}, "beyond"),
            ({"rows": 0}, "rows"),
            ({"cols": True}, "cols"),
            ({"data": "text"}, "bytes"),
        ],
    )
    def test_rejects(self, grid, match):
        with pytest.raises(MessageError, match=match):
            decode(_with_grid(**grid), LocalMap)

    @settings(max_examples=300, deadline=None)
    @given(st.integers(1, 40), st.integers(1, 40), st.binary(max_size=600))
    def test_any_packed_bytes_give_a_map_or_message_error(self, rows, cols, raw):
        """Well-formed zlib of any content and length, so the fuzzer reaches the unpacking after inflation."""
        for data in (zlib.compress(raw), raw):
            _decode_or_message_error(_with_grid(rows=rows, cols=cols, data=data))

    @settings(max_examples=100, deadline=None)
    @given(st.integers(1, 40), st.integers(1, 40), st.data())
    def test_any_valid_packing_decodes_to_that_grid(self, rows, cols, data):
        n = rows * cols
        classes = data.draw(st.lists(st.integers(0, 2), min_size=n, max_size=n))
        track = data.draw(st.lists(st.integers(0, 1), min_size=n, max_size=n))
        msg = decode(_with_grid(rows=rows, cols=cols, data=zlib.compress(_packed(classes, track))), LocalMap)
        assert isinstance(msg, LocalMap)
        expected = np.zeros((4, rows, cols), np.uint8)
        for c in range(3):
            expected[c] = (np.array(classes) == c).reshape(rows, cols)
        expected[3] = np.array(track).reshape(rows, cols)
        np.testing.assert_array_equal(msg.grid, expected)


class TestTopics:
    def test_each_topic_once_with_one_type(self) -> None:
        names = [t.name for t in TOPICS]
        assert len(set(names)) == len(names)
        assert MAP.message is LocalMap and STATUS.message is Status and SIM_DEPTH.message is DepthFrame

    def test_keys(self) -> None:
        assert MAP.key("drone1") == "forkpath/drone1/map"
        assert SIM_STATE.key("*") == "forkpath/*/sim/state"


class TestGridChannel:
    def test_order_is_the_wire_order(self) -> None:
        assert [c.name for c in GridChannel] == ["OCCUPIED", "FREE", "UNKNOWN", "TRACK"]
        assert [int(c) for c in GridChannel] == [0, 1, 2, 3]
        assert list(range(4))[MAP_CLASSES] == [0, 1, 2]
