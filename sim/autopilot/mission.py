"""MAVLink mission protocol of the mock autopilot: plans, upload and download, after PX4's mavlink_mission.

Rules obeyed here (https://mavlink.io/en/services/mission.html, PX4 src/modules/mavlink/mavlink_mission.cpp):
- Three plans, by mission_type: 0 mission, 1 geofence, 2 rally points. Each is replaced only when an
  upload completes (MISSION_ACK ACCEPTED after the last item); a failed upload leaves the old plan.
- Upload: MISSION_COUNT(n) -> MISSION_REQUEST_INT(0) ... each MISSION_ITEM_INT(seq) answered with the
  next request, the last one with MISSION_ACK. n = 0 clears the plan (ACK at once). An item with the
  wrong seq is answered by requesting the expected one again (the sender missed a request).
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT(seq).
  MISSION_REQUEST (float items) is answered the same way: PX4 answers it with MISSION_ITEM_INT too
  when the client speaks MISSION_INT.
- Items are checked when they arrive; a bad item ends the upload with MISSION_ACK and the reason
  (UNSUPPORTED for commands PX4 would not fly, UNSUPPORTED_FRAME, INVALID_PARAMn, INVALID_SEQUENCE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum

MAX_ITEMS = 2000  # per plan; PX4's dataman holds a few thousand mission items
INT32_MAX = 2**31 - 1


class MissionType(IntEnum):
    MISSION = 0
    FENCE = 1
    RALLY = 2


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT values."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


# MAV_CMD numbers used in plans
NAV_WAYPOINT = 16
NAV_LOITER_UNLIM = 17
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
NAV_DELAY = 93
DO_CHANGE_SPEED = 178
DO_SET_ROI_LOCATION = 195
DO_SET_ROI_NONE = 197
DO_MOUNT_CONTROL = 205
DO_SET_CAM_TRIGG_DIST = 206
DO_GIMBAL_MANAGER_PITCHYAW = 1000
IMAGE_START_CAPTURE = 2000
IMAGE_STOP_CAPTURE = 2001
VIDEO_START_CAPTURE = 2500
VIDEO_STOP_CAPTURE = 2501
NAV_FENCE_RETURN_POINT = 5000
NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
NAV_FENCE_CIRCLE_INCLUSION = 5003
NAV_FENCE_CIRCLE_EXCLUSION = 5004
NAV_RALLY_POINT = 5100

# Flown by the mission executor (navigator.py)
FLOWN = frozenset(
    {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED}
)
# Accepted and stepped over (camera and gimbal items MAVSDK's Mission plugin can add; no payload here)
SKIPPED = frozenset(
    {
        NAV_DELAY,
        DO_SET_ROI_LOCATION,
        DO_SET_ROI_NONE,
        DO_MOUNT_CONTROL,
        DO_SET_CAM_TRIGG_DIST,
        DO_GIMBAL_MANAGER_PITCHYAW,
        IMAGE_START_CAPTURE,
        IMAGE_STOP_CAPTURE,
        VIDEO_START_CAPTURE,
        VIDEO_STOP_CAPTURE,
    }
)
FENCE_COMMANDS = frozenset(
    {
        NAV_FENCE_RETURN_POINT,
        NAV_FENCE_POLYGON_VERTEX_INCLUSION,
        NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
        NAV_FENCE_CIRCLE_INCLUSION,
        NAV_FENCE_CIRCLE_EXCLUSION,
    }
)
ALLOWED: dict[MissionType, frozenset[int]] = {
    MissionType.MISSION: FLOWN | SKIPPED,
    MissionType.FENCE: FENCE_COMMANDS,
    MissionType.RALLY: frozenset({NAV_RALLY_POINT}),
}
# Commands whose x/y are a position (lat/lon * 1e7 in MISSION_ITEM_INT)
POSITIONAL = (
    frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})
    | FENCE_COMMANDS
    | {NAV_RALLY_POINT, DO_SET_ROI_LOCATION}
)

# MAV_FRAME values PX4 accepts for positions (global, AMSL or relative to home); MISSION for DO_ items
FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
GLOBAL_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})
RELATIVE_FRAMES = frozenset({FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})


class MissionError(ValueError):
    """An item or request the autopilot refuses; `result` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, result: MissionResult, text: str) -> None:
        super().__init__(text)
        self.result = result


@dataclass(frozen=True)
class Item:
    """One MISSION_ITEM_INT as stored (x, y: degrees * 1e7 for positional commands). The fields are the message's
    own, in its order after target system and component, so an Item packs into the message as it is."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def relative_alt(self) -> bool:
        return self.frame in RELATIVE_FRAMES


def check_item(item: Item, mission_type: MissionType) -> None:
    """Raise MissionError if PX4 would refuse this item in this plan."""
    if item.command not in ALLOWED[mission_type]:
        raise MissionError(
            MissionResult.UNSUPPORTED, f"command {item.command} is not supported in plan {mission_type.name}"
        )
    for i, value in enumerate((item.param1, item.param2, item.param3, item.param4)):
        if math.isinf(value):  # NaN means "default" in MAVLink; infinity is never a value
            raise MissionError(MissionResult(MissionResult.INVALID_PARAM1 + i), f"param{i + 1} is infinite")
    # NaN altitude: "keep the current one" for land/takeoff; fence altitudes are not used (PX4 2D fences)
    needs_alt = POSITIONAL - {NAV_LAND, NAV_TAKEOFF} - FENCE_COMMANDS
    if math.isinf(item.z) or (math.isnan(item.z) and item.command in needs_alt):
        raise MissionError(MissionResult.INVALID_PARAM7, f"altitude {item.z!r} is not a number")
    if item.command in POSITIONAL:
        if item.frame not in GLOBAL_FRAMES:
            raise MissionError(
                MissionResult.UNSUPPORTED_FRAME, f"frame {item.frame} (use GLOBAL or GLOBAL_RELATIVE_ALT)"
            )
        if abs(item.x) > 900_000_000:
            raise MissionError(MissionResult.INVALID_PARAM5_X, f"latitude {item.lat_deg} outside [-90, 90]")
        if abs(item.y) > 1_800_000_000:
            raise MissionError(MissionResult.INVALID_PARAM6_Y, f"longitude {item.lon_deg} outside [-180, 180]")
    if item.command in (NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
        if not (math.isfinite(item.param1) and item.param1 >= 3 and item.param1 == int(item.param1)):
            raise MissionError(MissionResult.INVALID_PARAM1, "a polygon vertex needs the vertex count (>= 3) in param1")
    if item.command in (NAV_FENCE_CIRCLE_INCLUSION, NAV_FENCE_CIRCLE_EXCLUSION):
        if not (math.isfinite(item.param1) and item.param1 >= 0):
            raise MissionError(MissionResult.INVALID_PARAM1, "a fence circle needs a radius >= 0 m in param1")
    if item.command == NAV_LOITER_TIME and not (math.isfinite(item.param1) and item.param1 >= 0):
        raise MissionError(MissionResult.INVALID_PARAM1, "loiter time must be >= 0 s")


def check_polygons(items: list[Item]) -> None:
    """A polygon is `count` consecutive vertices of one kind, each carrying the same count (MAVLink rule)."""
    i = 0
    while i < len(items):
        item = items[i]
        if item.command in (NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            count = int(item.param1)
            group = items[i : i + count]
            if len(group) != count or any(g.command != item.command or int(g.param1) != count for g in group):
                raise MissionError(MissionResult.INVALID_PARAM1, f"polygon at item {i} does not have {count} vertices")
            i += count
        else:
            i += 1


@dataclass
class Upload:
    """An upload in progress for one plan."""

    mission_type: MissionType
    count: int
    items: list[Item] = field(default_factory=list)
    partner: tuple[int, int] = (0, 0)  # (system, component) of the uploader
    last_request_s: float = 0.0

    @property
    def next_seq(self) -> int:
        return len(self.items)


class Plans:
    """The three stored plans, the upload in progress and the mission's current item."""

    def __init__(self) -> None:
        self.plans: dict[MissionType, list[Item]] = {t: [] for t in MissionType}
        self.upload: Upload | None = None
        self.current_seq = 0
        self.version = 0  # bumps when a plan changes (the mission executor restarts its item)

    @staticmethod
    def mission_type(value: int) -> MissionType:
        try:
            return MissionType(value)
        except ValueError:
            raise MissionError(MissionResult.UNSUPPORTED, f"mission_type {value} is not supported") from None

    def begin_upload(self, mission_type: MissionType, count: int, partner: tuple[int, int], now_s: float) -> bool:
        """MISSION_COUNT. True: request item 0 next; False: the plan was cleared (count 0), ACK now."""
        if count < 0 or count > MAX_ITEMS:
            raise MissionError(MissionResult.NO_SPACE, f"{count} items do not fit (at most {MAX_ITEMS})")
        if count == 0:
            self.upload = None
            self._store(mission_type, [])
            return False
        # A new MISSION_COUNT restarts any transfer in progress (PX4 does the same).
        self.upload = Upload(mission_type, count, partner=partner, last_request_s=now_s)
        return True

    def receive_item(self, item: Item, now_s: float) -> int | None:
        """MISSION_ITEM_INT during an upload. Returns the next seq to request, or None when complete."""
        up = self.upload
        if up is None or item.mission_type != up.mission_type:
            raise MissionError(MissionResult.DENIED, "no upload in progress for this plan")
        if item.seq != up.next_seq:
            return up.next_seq  # out of order or a duplicate: ask again for the one we need
        try:
            check_item(item, up.mission_type)
        except MissionError:
            self.upload = None
            raise
        up.items.append(item)
        up.last_request_s = now_s
        if len(up.items) < up.count:
            return up.next_seq
        self.upload = None
        if up.mission_type == MissionType.FENCE:
            check_polygons(up.items)
        self._store(up.mission_type, up.items)
        return None

    def clear(self, mission_type: MissionType) -> None:
        self._store(mission_type, [])

    def get(self, mission_type: MissionType, seq: int) -> Item:
        plan = self.plans[mission_type]
        if not 0 <= seq < len(plan):
            raise MissionError(MissionResult.INVALID_SEQUENCE, f"item {seq} of {len(plan)}")
        item = plan[seq]
        current = int(mission_type == MissionType.MISSION and seq == self.current_seq)
        return Item(
            seq,
            item.frame,
            item.command,
            current,
            item.autocontinue,
            item.param1,
            item.param2,
            item.param3,
            item.param4,
            item.x,
            item.y,
            item.z,
            int(mission_type),
        )

    def set_current(self, seq: int) -> None:
        if not 0 <= seq < max(len(self.plans[MissionType.MISSION]), 1):
            raise MissionError(MissionResult.INVALID_SEQUENCE, f"item {seq} of {len(self.plans[MissionType.MISSION])}")
        self.current_seq = seq
        self.version += 1
        self.on_change()

    def on_change(self) -> None:
        """Hook for the owner (the commander clears its 'mission finished' flag)."""

    def _store(self, mission_type: MissionType, items: list[Item]) -> None:
        self.plans[mission_type] = [replace(it, seq=i, mission_type=int(mission_type)) for i, it in enumerate(items)]
        if mission_type == MissionType.MISSION:
            # PX4 starts a new mission at the item marked current, or at 0
            self.current_seq = next((i for i, it in enumerate(items) if it.current), 0)
        self.version += 1
