"""The one schema for every message between forkpath processes, and the topics that carry them (docs/architecture.md).

Wire format: a msgpack map {"schema": SCHEMA_VERSION, "type": <name>, "drone_id", "seq", "stamp_ns",
...fields}. Arrays travel as {"dtype", "shape", "data"} and are checked against the schema on decode. A map's
grid travels packed (`GRID_CODEC`): each cell's one-hot class in 2 bits and its track bit in 1, zlib-compressed,
a few hundred bytes for a 4 x 128 x 128 grid (64 KiB unpacked); the decoder inflates at most the bytes that
rows x cols need, so a decompression bomb is refused before it allocates.
`decode()` never trusts its input: anything wrong raises `MessageError` with a message that names
the field, so a node can log it, count it and keep running.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, Literal, TypeVar, get_args

import msgpack
import numpy as np
from numpy.typing import NDArray

SCHEMA_VERSION = 2  # 2: the map's grid is packed (GRID_CODEC)
MAX_GRID_CELLS = 1024
GOAL_DISTANCE_MAX_M = 1e4  # a heading command's goal distance: 0 (not known) up to this
GRID_CODEC = "class2-track1-zlib"
_ZLIB_LEVEL = 6  # docs/architecture.md: 4 x 128 x 128 maps from the simulator: ~200 B at ~1 ms


def _packed_grid_bytes(rows: int, cols: int) -> int:
    """Length of a packed grid before compression: 2 bits of class and 1 track bit per cell."""
    n = rows * cols
    return -(-n // 4) + -(-n // 8)


_MAX_PACKED_GRID = _packed_grid_bytes(MAX_GRID_CELLS, MAX_GRID_CELLS)
MAX_K = 32
MAX_WAYPOINTS = 256
MAX_DEPTH_PX = 1280 * 960  # every RealSense depth mode fits (1280 x 720 is the largest)
_KIB = 1024
# Payload size per message type, checked before anything is parsed: the largest valid message of the type
# plus room for its scalar fields. A payload of unknown type may be as large as the largest of them.
MAX_PAYLOAD_BYTES_BY_TYPE: dict[str, int] = {
    "map": _MAX_PACKED_GRID + _MAX_PACKED_GRID // 1000 + 4 * _KIB,  # zlib adds < 0.1 % to incompressible data
    "proposals": 2 * MAX_K * MAX_WAYPOINTS * 2 * 4 + MAX_K * 4 + 4 * _KIB,
    "command": 4 * _KIB,
    "status": 32 * _KIB,
    "state": 4 * _KIB,
    "depth": 2 * MAX_DEPTH_PX + 4 * _KIB,
}
MAX_PAYLOAD_BYTES = max(MAX_PAYLOAD_BYTES_BY_TYPE.values())
# Structure limits for the msgpack parser, so that a payload within its size cannot make it build millions of
# objects: no valid message has a list longer than a route, a map larger than the status counters, or more
# than a few nested containers.
_MAX_LIST_LEN = 64
_MAX_MAP_LEN = 256
_MAX_STR_LEN = 1024
_MAX_CONTAINERS = 64
_DRONE_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


class MessageError(ValueError):
    """A payload that does not decode to a valid message (wrong version, shape, NaN, truncated ...)."""


# --------------------------------------------------------------------------- helpers


def _pack_array(a: NDArray[Any]) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _unpack_array(obj: Any, name: str, dtype: str, ndim: int) -> NDArray[Any]:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise MessageError(f"{name}: not an array record")
    if obj["dtype"] != np.dtype(dtype).str:
        raise MessageError(f"{name}: dtype {obj['dtype']!r}, expected {np.dtype(dtype).str!r}")
    shape = obj["shape"]
    if not isinstance(shape, list) or len(shape) != ndim or not all(type(s) is int and 0 <= s for s in shape):
        raise MessageError(f"{name}: shape {shape!r} is not {ndim}-dimensional")
    data = obj["data"]
    if not isinstance(data, bytes):
        raise MessageError(f"{name}: data is not bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize  # Python ints: a huge shape cannot overflow to 0
    if len(data) != expected:
        raise MessageError(f"{name}: {len(data)} bytes for shape {shape} ({expected} expected)")
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise MessageError(f"{name}: contains NaN or inf")
    return arr


_CLASS_SHIFTS = np.array([6, 4, 2, 0], dtype=np.uint8)  # 4 cells per byte, first cell in the high bits


def _pack_grid(grid: NDArray[np.uint8]) -> dict[str, Any]:
    """A valid one-hot grid (4, rows, cols) -> {"codec", "rows", "cols", "data"}."""
    _, rows, cols = grid.shape
    n = rows * cols
    classes = np.zeros(-(-n // 4) * 4, dtype=np.uint8)
    classes[:n] = np.argmax(grid[MAP_CLASSES], axis=0).ravel()  # one-hot: argmax is the class
    packed_classes = np.bitwise_or.reduce(classes.reshape(-1, 4) << _CLASS_SHIFTS, axis=1).astype(np.uint8)
    track = np.packbits(grid[GridChannel.TRACK].ravel())
    data = zlib.compress(packed_classes.tobytes() + track.tobytes(), _ZLIB_LEVEL)
    return {"codec": GRID_CODEC, "rows": rows, "cols": cols, "data": data}


def _unpack_grid(obj: Any, name: str) -> NDArray[np.uint8]:
    """{"codec", "rows", "cols", "data"} -> the one-hot grid, inflating no more than rows x cols need."""
    if not isinstance(obj, dict) or set(obj) != {"codec", "rows", "cols", "data"}:
        raise MessageError(f"{name}: not a packed grid record")
    if obj["codec"] != GRID_CODEC:
        raise MessageError(f"{name}: codec {obj['codec']!r}, expected {GRID_CODEC!r}")
    rows = _int(obj["rows"], f"{name}.rows", 1, MAX_GRID_CELLS)
    cols = _int(obj["cols"], f"{name}.cols", 1, MAX_GRID_CELLS)
    data = obj["data"]
    if not isinstance(data, bytes):
        raise MessageError(f"{name}: data is not bytes")
    n = rows * cols
    expected = _packed_grid_bytes(rows, cols)
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(data, expected)  # max_length: a bomb stops here
    except zlib.error as exc:
        raise MessageError(f"{name}: not zlib data ({exc})") from None
    if len(raw) != expected or not inflater.eof or inflater.unconsumed_tail or inflater.unused_data:
        raise MessageError(f"{name}: data does not inflate to the {expected} bytes of a {rows} x {cols} grid")
    packed = np.frombuffer(raw, dtype=np.uint8)
    n_class_bytes = -(-n // 4)
    classes = ((packed[:n_class_bytes, None] >> _CLASS_SHIFTS) & 3).ravel()
    track = np.unpackbits(packed[n_class_bytes:])
    if np.any(classes[:n] > 2) or np.any(classes[n:]) or np.any(track[n:]):
        raise MessageError(f"{name}: a class code of 3, or bits set beyond the last cell")
    grid = np.zeros((4, rows, cols), dtype=np.uint8)
    cells = classes[:n].reshape(rows, cols)
    for channel in (GridChannel.OCCUPIED, GridChannel.FREE, GridChannel.UNKNOWN):
        grid[channel] = cells == channel
    grid[GridChannel.TRACK] = track[:n].reshape(rows, cols)
    return grid


def _finite(value: Any, name: str, lo: float = -1e9, hi: float = 1e9) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError(f"{name}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise MessageError(f"{name}: {value!r} out of range [{lo}, {hi}]")
    return float(value)


def _int(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise MessageError(f"{name}: expected an integer in [{lo}, {hi}], got {value!r}")
    return value


def _str(value: Any, name: str, choices: tuple[str, ...] | None = None, max_len: int = 256) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        raise MessageError(f"{name}: expected a string of at most {max_len} characters")
    if choices is not None and value not in choices:
        raise MessageError(f"{name}: {value!r} is not one of {choices}")
    return value


# --------------------------------------------------------------------------- messages


class SeqCounter:
    """Sequence numbers of one sender that increase even across its restarts (a receiver refuses a seq that is
    not above the last one it accepted: onboard.pilot.Sequences): the wall clock in ns, or one more than the
    last number if the clock has not moved on."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last = 0

    def next(self) -> int:
        with self._lock:
            self._last = max(self._last + 1, time.time_ns())
            return self._last


@dataclass
class Header:
    drone_id: str
    seq: int
    stamp_ns: int


class GridChannel(enum.IntEnum):
    """Channel order of `LocalMap.grid` and of the networks' input: one-hot occupied / free / unknown, then
    the past track (0/1). The schema owns it: everything that indexes a grid names the channel."""

    OCCUPIED = 0
    FREE = 1
    UNKNOWN = 2
    TRACK = 3


MAP_CLASSES = slice(GridChannel.OCCUPIED, GridChannel.UNKNOWN + 1)  # the three one-hot channels


@dataclass
class LocalMap:
    """Ego-centric fixed-height map: grid (4, rows, cols) uint8 one-hot occupied/free/unknown + track 0/1."""

    TYPE: ClassVar[str] = "map"
    header: Header
    grid: NDArray[np.uint8]
    resolution_m: float
    window_north_m: float
    window_east_m: float
    window_yaw_rad: float
    flight_down_m: float  # NED down of the slice (negative above the origin)

    def validate(self) -> None:
        g = self.grid
        if (
            g.ndim != 3
            or g.shape[0] != 4
            or not (1 <= g.shape[1] <= MAX_GRID_CELLS and 1 <= g.shape[2] <= MAX_GRID_CELLS)
        ):
            raise MessageError(f"grid: shape {g.shape}, expected (4, rows, cols)")
        if g.max(initial=0) > 1:
            raise MessageError("grid: values must be 0 or 1")
        if not np.array_equal(g[MAP_CLASSES].sum(axis=0), np.ones(g.shape[1:], dtype=np.uint64)):
            raise MessageError("grid: occupied/free/unknown channels must be one-hot in every cell")
        _finite(self.resolution_m, "resolution_m", 1e-3, 10.0)
        _finite(self.window_yaw_rad, "window_yaw_rad", -10.0, 10.0)


@dataclass
class Proposals:
    """k waypoint lists answering one map, in grid cells (row, col) and in NED (north, east)."""

    TYPE: ClassVar[str] = "proposals"
    header: Header
    map_seq: int
    waypoints_rc: NDArray[np.float32]  # (k, T, 2)
    waypoints_ne: NDArray[np.float32]  # (k, T, 2)
    scores: NDArray[np.float32]  # (k,) confidence in [0, 1]
    chosen: int  # index into k, -1 = none acceptable
    inference_ms: float
    flight_down_m: float
    map_stamp_ns: int = 0  # stamp of the map (and so of the depth frame) this answers

    def validate(self) -> None:
        k = self.waypoints_rc.shape[0]
        if self.waypoints_rc.ndim != 3 or self.waypoints_rc.shape[2] != 2 or not 1 <= k <= MAX_K:
            raise MessageError(f"waypoints_rc: shape {self.waypoints_rc.shape}, expected (k, T, 2)")
        if not 1 <= self.waypoints_rc.shape[1] <= MAX_WAYPOINTS:
            raise MessageError(f"waypoints_rc: T={self.waypoints_rc.shape[1]} out of range")
        if self.waypoints_ne.shape != self.waypoints_rc.shape:
            raise MessageError(f"waypoints_ne: shape {self.waypoints_ne.shape} != {self.waypoints_rc.shape}")
        if self.scores.shape != (k,) or np.any(self.scores < 0) or np.any(self.scores > 1):
            raise MessageError(f"scores: expected ({k},) in [0, 1]")
        _int(self.chosen, "chosen", -1, k - 1)
        _finite(self.inference_ms, "inference_ms", 0.0, 1e6)


CommandKind = Literal["takeoff", "land", "hold", "resume", "route", "heading"]
RouteChoice = Literal["left", "straight", "right"]
COMMANDS: tuple[CommandKind, ...] = get_args(CommandKind)
ROUTE_CHOICES: tuple[RouteChoice, ...] = get_args(RouteChoice)


@dataclass
class Command:
    """Operator command. `route` carries junction choices; `heading` a rough goal direction in NED and, where the
    operator knows it, how far the goal is that way from where the drone was (0: not known)."""

    TYPE: ClassVar[str] = "command"
    header: Header
    kind: CommandKind
    route: list[RouteChoice] = field(default_factory=list)
    goal_heading_rad: float = 0.0
    goal_distance_m: float = 0.0

    def validate(self) -> None:
        _str(self.kind, "kind", COMMANDS)
        if not isinstance(self.route, list) or len(self.route) > 64:
            raise MessageError("route: expected a list of at most 64 choices")
        for i, choice in enumerate(self.route):
            _str(choice, f"route[{i}]", ROUTE_CHOICES)
        _finite(self.goal_heading_rad, "goal_heading_rad", -10.0, 10.0)
        _finite(self.goal_distance_m, "goal_distance_m", 0.0, GOAL_DISTANCE_MAX_M)


@dataclass
class Status:
    """Node status/telemetry: who, what state, where, and counters (rejected payloads, drops ...)."""

    TYPE: ClassVar[str] = "status"
    header: Header
    node: str
    state: str
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    yaw_rad: float = 0.0
    armed: bool = False
    flight_mode: str = ""
    counters: dict[str, int] = field(default_factory=dict)
    text: str = ""

    def validate(self) -> None:
        _str(self.node, "node", max_len=64)
        _str(self.state, "state", max_len=64)
        _str(self.flight_mode, "flight_mode", max_len=64)
        _str(self.text, "text", max_len=1024)
        for name in ("north_m", "east_m", "down_m", "yaw_rad"):
            _finite(getattr(self, name), name)
        if not isinstance(self.armed, bool):
            raise MessageError("armed: expected a bool")
        if not isinstance(self.counters, dict) or len(self.counters) > 256:
            raise MessageError("counters: expected a map of at most 256 entries")
        for key, value in self.counters.items():
            _str(key, "counters key", max_len=64)
            _int(value, f"counters[{key}]", 0, 2**62)


@dataclass
class VehicleState:
    """A pose (plus velocity) in local NED: VIO output, or the simulator's true state."""

    TYPE: ClassVar[str] = "state"
    header: Header
    position_ned_m: NDArray[np.float64]  # (3,)
    velocity_ned_m_s: NDArray[np.float64]  # (3,)
    q_wxyz: NDArray[np.float64]  # (4,) body FRD -> NED

    def validate(self) -> None:
        for name, n in (("position_ned_m", 3), ("velocity_ned_m_s", 3), ("q_wxyz", 4)):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise MessageError(f"{name}: shape {arr.shape}, expected ({n},)")
            if np.any(np.abs(arr) > 1e6):
                raise MessageError(f"{name}: out of range")
        norm = float(np.linalg.norm(self.q_wxyz))
        if not 0.99 < norm < 1.01:
            raise MessageError(f"q_wxyz: norm {norm:.3f} is not a unit quaternion")


@dataclass
class DepthFrame:
    """One depth image in RealSense conventions (uint16 units of depth_scale_m, 0 = no data) with pinhole
    intrinsics; the simulator publishes these in place of a camera driver."""

    TYPE: ClassVar[str] = "depth"
    header: Header  # stamp_ns: exposure time in the camera clock
    depth: NDArray[np.uint16]  # (height, width)
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    depth_scale_m: float

    def validate(self) -> None:
        h, w = self.depth.shape if self.depth.ndim == 2 else (0, 0)
        if not (1 <= h <= 4096 and 1 <= w <= 4096 and h * w <= MAX_DEPTH_PX):
            raise MessageError(
                f"depth: shape {self.depth.shape}, expected (height, width) of at most {MAX_DEPTH_PX} px"
            )
        for name in ("fx_px", "fy_px"):
            _finite(getattr(self, name), name, 1.0, 1e5)
        _finite(self.cx_px, "cx_px", 0.0, float(w))
        _finite(self.cy_px, "cy_px", 0.0, float(h))
        _finite(self.depth_scale_m, "depth_scale_m", 1e-6, 1.0)


Message = LocalMap | Proposals | Command | Status | VehicleState | DepthFrame
M = TypeVar("M", LocalMap, Proposals, Command, Status, VehicleState, DepthFrame)


@dataclass(frozen=True)
class Topic(Generic[M]):
    """One topic: its key `forkpath/<drone_id>/<name>` and the one message type it carries (PX4 uORB's rule:
    declared once, here; a subscriber gets that type and nothing else)."""

    name: str
    message: type[M]
    # per_sender: the publisher's certificate name is the key's last segment, `forkpath/<drone_id>/<name>/<sender>`,
    # so access control can bind it to the certificate and a receiver knows who sent each message
    per_sender: bool = False

    def key(self, drone_id: str, sender: str = "*") -> str:
        """Key expression of this topic for one drone; drone_id (and sender) '*' match every one."""
        base = f"forkpath/{drone_id}/{self.name}"
        return f"{base}/{sender}" if self.per_sender else base


MAP = Topic("map", LocalMap)  # onboard -> ground station
PROPOSALS = Topic("proposals", Proposals)  # ground station -> onboard pilot, viewers
COMMAND = Topic("command", Command, per_sender=True)  # operator, ground station -> onboard, ground station
STATUS = Topic("status", Status)  # every node -> operator (the ground station's is the pilot's heartbeat)
HEARTBEAT_HZ = 10.0  # the ground station publishes its status at this rate: the pilot's heartbeat
POSE = Topic("pose", VehicleState)  # external VIO -> onboard
SIM_STATE = Topic("sim/state", VehicleState)  # mock autopilot's true state -> simulator
SIM_DEPTH = Topic("sim/depth", DepthFrame)  # simulated depth camera -> onboard
TOPICS: tuple[Topic[Any], ...] = (MAP, PROPOSALS, COMMAND, STATUS, POSE, SIM_STATE, SIM_DEPTH)
_TYPES: dict[str, type] = {cls.TYPE: cls for cls in (LocalMap, Proposals, Command, Status, VehicleState, DepthFrame)}
# dtype and ndim of every array field, per message type
_ARRAYS: dict[str, dict[str, tuple[str, int]]] = {
    "proposals": {"waypoints_rc": ("<f4", 3), "waypoints_ne": ("<f4", 3), "scores": ("<f4", 1)},
    "state": {"position_ned_m": ("<f8", 1), "velocity_ned_m_s": ("<f8", 1), "q_wxyz": ("<f8", 1)},
    "depth": {"depth": ("<u2", 2)},
}


def encode(msg: Message) -> bytes:
    """Validate and serialise a message. Raises MessageError if the message itself is invalid."""
    msg.validate()
    out: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "type": msg.TYPE,
        "drone_id": msg.header.drone_id,
        "seq": msg.header.seq,
        "stamp_ns": msg.header.stamp_ns,
    }
    arrays = _ARRAYS.get(msg.TYPE, {})
    for f in dataclasses.fields(msg):
        if f.name == "header":
            continue
        value = getattr(msg, f.name)
        if f.name in arrays:
            dtype, _ = arrays[f.name]
            value = _pack_array(np.asarray(value, dtype=dtype))
        elif msg.TYPE == LocalMap.TYPE and f.name == "grid":
            value = _pack_grid(value)
        out[f.name] = value
    return msgpack.packb(out, use_bin_type=True)


class _TooManyContainers(Exception):
    pass


def _unpack(payload: bytes, max_bytes: int) -> Any:
    """msgpack -> Python objects with every size bounded before it is allocated."""
    containers = 0

    def count(obj: Any) -> Any:
        nonlocal containers
        containers += 1
        if containers > _MAX_CONTAINERS:
            raise _TooManyContainers
        return obj

    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=max_bytes,
            max_str_len=_MAX_STR_LEN,
            max_array_len=_MAX_LIST_LEN,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=0,
            list_hook=count,
            object_hook=count,
        )
    except _TooManyContainers:
        raise MessageError(f"more than {_MAX_CONTAINERS} nested lists or maps") from None
    except Exception as exc:  # msgpack raises several unrelated types for truncation/garbage
        raise MessageError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None


def decode(payload: bytes, expected: type | None = None) -> Message:
    """Parse and validate a payload. Raises MessageError for anything malformed, and nothing else."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError(f"payload is {type(payload).__name__}, not bytes")
    type_of: str | None = getattr(expected, "TYPE", None)
    max_bytes = MAX_PAYLOAD_BYTES_BY_TYPE.get(type_of, MAX_PAYLOAD_BYTES) if type_of else MAX_PAYLOAD_BYTES
    if len(payload) > max_bytes:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {max_bytes} for {type_of or 'any message'}")
    obj = _unpack(bytes(payload), max_bytes)
    if not isinstance(obj, dict):
        raise MessageError("payload is not a map")
    schema = obj.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:  # 1.0 and True compare equal to 1
        raise MessageError(f"schema version {schema!r}, this node speaks {SCHEMA_VERSION}")
    type_name = obj.get("type")
    cls: Any = _TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise MessageError(f"unknown message type {type_name!r}")
    if len(payload) > MAX_PAYLOAD_BYTES_BY_TYPE[cls.TYPE]:
        raise MessageError(
            f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES_BY_TYPE[cls.TYPE]} for {type_name}"
        )
    if expected is not None and cls is not expected:
        raise MessageError(f"got a {type_name!r} message where {getattr(expected, 'TYPE', expected)!r} was expected")
    drone_id = obj.get("drone_id")
    if not isinstance(drone_id, str) or not _DRONE_ID.fullmatch(drone_id):
        raise MessageError(f"drone_id {drone_id!r} is not [A-Za-z0-9_-]{{1,64}}")
    header = Header(
        drone_id, _int(obj.get("seq"), "seq", 0, 2**63 - 1), _int(obj.get("stamp_ns"), "stamp_ns", 0, 2**63 - 1)
    )
    arrays = _ARRAYS.get(cls.TYPE, {})
    kwargs: dict[str, Any] = {"header": header}
    for f in dataclasses.fields(cls):
        if f.name == "header":
            continue
        if f.name not in obj:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise MessageError(f"missing field {f.name!r}")
        value = obj[f.name]
        if f.name in arrays:
            value = _unpack_array(value, f.name, *arrays[f.name])
        elif cls is LocalMap and f.name == "grid":
            value = _unpack_grid(value, f.name)
        elif f.type in ("float",):
            value = _finite(value, f.name)
        elif f.type in ("int",):
            value = _int(value, f.name, -(2**63), 2**63 - 1)
        kwargs[f.name] = value
    extra = set(obj) - {f.name for f in dataclasses.fields(cls)} - {"schema", "type", "drone_id", "seq", "stamp_ns"}
    if extra:
        raise MessageError(f"unexpected fields {sorted(extra)}")
    msg = cls(**kwargs)
    try:
        msg.validate()
    except MessageError:
        raise
    except Exception as exc:  # a field of the wrong kind that validate() trips over
        raise MessageError(f"invalid {type_name}: {exc}") from None
    return msg
