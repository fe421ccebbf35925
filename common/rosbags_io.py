"""ROS bag adapter: the only module in forkpath that imports `rosbags` (pure Python, no ROS install).

Reads what realsense-ros and a VIO node record: ROS 2 bags (a folder with metadata.yaml, or a bare
`.db3` / `.mcap` storage file) and ROS 1 `.bag` files.

- `list_topics(path)`: every topic with its message type and count (`forkpath replay LOG --list-topics`).
- `is_realsense(topics)`: a librealsense recording (its `/device_0/...` layout, ROS 1 `.bag` or ROS 2
  `.db3`): those are played by `common.realsense.Playback` instead, which knows their options and units.
- `BagDepthReader(path, image_topic, info_topic)`: `sensor_msgs/Image` depth (16UC1 / mono16 in mm,
  32FC1 in metres) with the intrinsics of the newest `sensor_msgs/CameraInfo`, as (stamp_ns, uint16 mm,
  Intrinsics), stamps from the image header.
- `static_transforms(path)` / `chain(...)`: the camera mounting from `/tf_static` (body -> depth optical frame).
- `read_bag_poses(path, topic, world_frame, body_frame)`: poses from `nav_msgs/Odometry`,
  `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped`, `TransformStamped` or `tf2_msgs/TFMessage`
  (one parent -> child edge), in the bag's own frame (ROS: ENU world, FLU body; see frames.pose_to_ned).

A ROS 2 bag whose `.db3` is cut short or damaged is read from a salvaged copy of its readable part
(`common.db3`; `damage(path)` says so); a cut `.mcap` or ROS 1 `.bag` is not salvaged.

Bounded: a message larger than `MAX_MESSAGE_BYTES` is skipped before it is decoded, an image's
width x height x step is checked against its data length and `MAX_IMAGE_SIDE_PX` before any array is
built, and a message that does not decode is counted, never raised mid-stream.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.frames import quat_to_matrix, se3_inverse, se3_matrix
from common.realsense import Intrinsics

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_IMAGE_SIDE_PX = 4096
DEPTH_ENCODINGS = {"16UC1": 2, "mono16": 2, "32FC1": 4}
IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "tf2_msgs/msg/TFMessage",
)


class BagError(ValueError):
    """A bag that cannot be read, or a topic / frame that is not in it (the message says which exist)."""


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str
    count: int


def bag_path(path: str | Path) -> Path | None:
    """What rosbags opens for LOG: a ROS 2 bag folder, a .db3 / .mcap / .bag file; None if LOG is none of them.

    A storage file inside a ROS 2 bag folder opens the folder (its metadata names every split file)."""
    p = Path(path)
    if p.is_dir():
        return p if (p / "metadata.yaml").is_file() else None
    if p.suffix not in BAG_SUFFIXES or not p.is_file():
        return None
    if p.suffix != ".bag" and (p.parent / "metadata.yaml").is_file():
        return p.parent
    return p


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = bag_path(path)
    if p is None:
        raise BagError(f"{path}: not a ROS bag (a folder with metadata.yaml, or a .db3, .mcap or .bag file)")
    # bags written without message definitions (ROS 2 before Iron) decode with the stock types
    store = get_typestore(Stores.ROS1_NOETIC if p.suffix == ".bag" else Stores.ROS2_HUMBLE)
    reader = AnyReader([p], default_typestore=store)
    try:
        reader.open()
    except Exception as exc:  # AnyReaderError, sqlite3 / mcap / struct errors of a corrupt file
        why = f"{path}: not a readable ROS bag ({type(exc).__name__}: {exc})"
        salvaged = _salvaged(p, why)
        if salvaged is None:
            raise BagError(why) from None
        reader = AnyReader([salvaged], default_typestore=store)
        try:
            reader.open()
        except Exception as exc2:
            raise BagError(f"{why}; its salvaged part neither ({type(exc2).__name__}: {exc2})") from None
    return reader


# a damaged ROS 2 bag -> (its salvaged copy, kept for the process's life, and what was lost)
_SALVAGED: dict[Path, tuple[tempfile.TemporaryDirectory[str], Path, str]] = {}


def _salvaged(p: Path, why: str) -> Path | None:
    """A ROS 2 bag whose SQLite storage is cut short or damaged, salvaged (common.db3) into a temporary copy
    (never next to the input; made once per bag); None for any other bag (mcap, ROS 1: not salvaged)."""
    from common.db3 import Db3Error, is_sqlite, salvage_db3

    key = p.resolve()
    if key in _SALVAGED:
        return _SALVAGED[key][1]
    storage = sorted(p.glob("*.db3")) if p.is_dir() else [p] if p.suffix == ".db3" else []
    if not storage or not all(is_sqlite(f) for f in storage):
        return None
    folder = tempfile.TemporaryDirectory(prefix="forkpath-salvage-")
    copy = Path(folder.name) / p.name
    try:
        if p.is_dir():
            copy.mkdir()
            shutil.copy(p / "metadata.yaml", copy / "metadata.yaml")
            for f in storage:
                salvage_db3(f, copy / f.name)
        else:
            copy = copy.with_suffix(".db3")
            salvage_db3(p, copy)
    except (Db3Error, OSError):
        folder.cleanup()
        return None
    _SALVAGED[key] = (folder, copy, f"{why}: read from its salvaged part, the rest is lost")
    return copy


def damage(path: str | Path) -> str:
    """What was lost of a bag that had to be salvaged ("" for a whole one)."""
    p = bag_path(path)
    entry = _SALVAGED.get(p.resolve()) if p is not None else None
    return entry[2] if entry is not None else ""


def list_topics(path: str | Path) -> list[TopicInfo]:
    """Every topic of the bag, sorted by name, with its type and message count."""
    reader = _reader(Path(path))
    try:
        counts: Counter[tuple[str, str]] = Counter()
        for c in reader.connections:
            counts[(c.topic, c.msgtype)] += int(c.msgcount)
    finally:
        reader.close()
    return [TopicInfo(t, m, n) for (t, m), n in sorted(counts.items())]


def is_realsense(topics: list[TopicInfo]) -> bool:
    """A librealsense recording: its devices' topics live under /device_<n>/, plus /file_version."""
    return any(t.name == "/file_version" or t.name.startswith("/device_0/") for t in topics)


def describe_topics(topics: list[TopicInfo]) -> str:
    return "\n".join(f"{t.name}  {t.msgtype}  ({t.count} messages)" for t in topics)


def _choose(topics: list[TopicInfo], types: tuple[str, ...], what: str, flag: str, prefer: str = "") -> str:
    """The one topic of these types (or the one whose name holds `prefer`); BagError naming the candidates."""
    found = [t.name for t in topics if t.msgtype in types and t.count > 0]
    if len(found) > 1 and prefer:
        preferred = [n for n in found if prefer in n.lower()]
        found = preferred or found
    if len(found) == 1:
        return found[0]
    if not found:
        raise BagError(f"no {what} topic in this bag ({' or '.join(types)}); give one with {flag}")
    raise BagError(f"several {what} topics ({', '.join(found)}): choose one with {flag}")


def choose_depth_topics(topics: list[TopicInfo], image: str = "", info: str = "") -> tuple[str, str]:
    """(depth image topic, camera info topic): the named ones (checked), else the only candidates."""
    names = {t.name: t.msgtype for t in topics}
    for topic, typ, flag in ((image, IMAGE_TYPE, "--depth-topic"), (info, INFO_TYPE, "--camera-info-topic")):
        if topic and names.get(topic) != typ:
            raise BagError(f"{flag} {topic}: not a {typ} topic of this bag (see --list-topics)")
    image = image or _choose(topics, (IMAGE_TYPE,), "depth image", "--depth-topic", prefer="depth")
    if not info:
        sibling = image.rsplit("/", 1)[0] + "/camera_info"
        info = sibling if names.get(sibling) == INFO_TYPE else ""
        info = info or _choose(topics, (INFO_TYPE,), "camera info", "--camera-info-topic", prefer="depth")
    return image, info


def choose_pose_topic(topics: list[TopicInfo], pose: str = "") -> str | None:
    """The named pose topic (checked), else the only odometry / pose topic, else /tf if present, else None."""
    names = {t.name: t.msgtype for t in topics}
    if pose:
        if names.get(pose) not in POSE_TYPES:
            raise BagError(f"--pose-topic {pose}: not a pose topic of this bag ({', '.join(POSE_TYPES)})")
        return pose
    direct = [t.name for t in topics if t.msgtype in POSE_TYPES[:4] and t.count > 0]
    if len(direct) == 1:
        return direct[0]
    if len(direct) > 1:
        raise BagError(f"several pose topics ({', '.join(direct)}): choose one with --pose-topic")
    return "/tf" if names.get("/tf") == POSE_TYPES[4] else None


# --------------------------------------------------------------------------- decoding (pure)


def decode_depth_image(
    width: int, height: int, encoding: str, is_bigendian: int, step: int, data: NDArray[np.uint8] | bytes
) -> NDArray[np.uint16]:
    """A sensor_msgs/Image's fields -> depth uint16 (height, width) in millimetres (0 = no data).

    16UC1 / mono16 are millimetres already (the REP 118 convention); 32FC1 metres are rounded to mm, with
    NaN, inf, <= 0 and > 65.535 m as no data. Raises BagError for anything inconsistent, before allocating."""
    bpp = DEPTH_ENCODINGS.get(encoding)
    if bpp is None:
        raise BagError(f"depth encoding {encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")
    if not (0 < width <= MAX_IMAGE_SIDE_PX and 0 < height <= MAX_IMAGE_SIDE_PX):
        raise BagError(f"image size {width} x {height} outside 1..{MAX_IMAGE_SIDE_PX}")
    if not width * bpp <= step <= width * bpp + 1024:
        raise BagError(f"row step {step} bytes does not fit {width} px of {bpp} bytes")
    n_bytes = len(data)
    if n_bytes != step * height:
        raise BagError(f"{n_bytes} data bytes, expected step x height = {step * height}")
    raw = np.frombuffer(data, dtype=np.uint8).reshape(height, step)[:, : width * bpp]
    order = ">" if is_bigendian else "<"
    if bpp == 2:
        return np.ascontiguousarray(raw).view(f"{order}u2").astype(np.uint16)
    metres = np.ascontiguousarray(raw).view(f"{order}f4").astype(np.float64)
    ok = np.isfinite(metres) & (metres > 0) & (metres <= 65.535)
    return np.where(ok, np.rint(np.where(ok, metres, 0.0) * 1000.0), 0).astype(np.uint16)


def intrinsics_from_k(width: int, height: int, k: NDArray[np.float64] | list[float]) -> Intrinsics:
    """Intrinsics (depth in mm) from CameraInfo's size and row-major 3x3 K; BagError if K is not a camera."""
    k_arr = np.asarray(k, dtype=np.float64).reshape(-1)
    if k_arr.shape != (9,) or not np.all(np.isfinite(k_arr)):
        raise BagError("camera info: K is not 9 finite numbers")
    fx, cx, fy, cy = float(k_arr[0]), float(k_arr[2]), float(k_arr[4]), float(k_arr[5])
    if not (fx > 0 and fy > 0 and 0 < width <= MAX_IMAGE_SIDE_PX and 0 < height <= MAX_IMAGE_SIDE_PX):
        raise BagError(f"camera info: no usable camera (size {width} x {height}, fx {fx}, fy {fy})")
    return Intrinsics(int(width), int(height), fx, fy, cx, cy, 0.001)


def stamp_ns_of(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _k_of(info: Any) -> Any:
    return info.k if hasattr(info, "k") else info.K  # ROS 2 names it k, ROS 1 K


# --------------------------------------------------------------------------- reading


class BagDepthReader:
    """Depth frames of one image topic with the newest camera info before each (the first one for frames
    that come before any); iterate for (stamp_ns, depth uint16 mm (H, W), Intrinsics).

    Undecodable or inconsistent messages are counted in `counters` and skipped; a file that breaks
    mid-way, or a topic without camera info, raises BagError."""

    def __init__(self, path: str | Path, image_topic: str = "", info_topic: str = "") -> None:
        self.path = Path(path)
        self.topics = list_topics(self.path)
        self.image_topic, self.info_topic = choose_depth_topics(self.topics, image_topic, info_topic)
        self.frames_expected = next(t.count for t in self.topics if t.name == self.image_topic)
        self.counters: Counter[str] = Counter()
        self.first_error = ""  # why the first undecodable frame was refused
        self._reader: Any = None

    def _first_info(self, reader: Any, conns: list[Any]) -> Intrinsics | None:
        for conn, _t, raw in reader.messages(connections=[c for c in conns if c.topic == self.info_topic]):
            info = self._decode(reader, conn, raw)
            if info is not None:
                try:
                    return intrinsics_from_k(int(info.width), int(info.height), _k_of(info))
                except BagError:
                    self.counters["camera_info_bad"] += 1
        return None

    def _decode(self, reader: Any, conn: Any, raw: bytes) -> Any:
        if len(raw) > MAX_MESSAGE_BYTES:
            self.counters["messages_oversize"] += 1
            return None
        try:
            return reader.deserialize(raw, conn.msgtype)
        except Exception:  # rosbags raises several types for a malformed payload; skip it, count it
            self.counters["messages_undecodable"] += 1
            return None

    def __iter__(self) -> Iterator[tuple[int, NDArray[np.uint16], Intrinsics]]:
        reader = _reader(self.path)
        self._reader = reader
        try:
            conns = [c for c in reader.connections if c.topic in (self.image_topic, self.info_topic)]
            intr = self._first_info(reader, conns)
            if intr is None:
                raise BagError(f"{self.path}: no usable camera info on {self.info_topic}")
            messages = reader.messages(connections=conns)
            while True:
                try:
                    conn, _t, raw = next(messages)
                except StopIteration:
                    return
                except Exception as exc:  # a truncated or corrupt storage file ends the stream
                    raise BagError(f"{self.path}: recording ends early ({type(exc).__name__}: {exc})") from None
                msg = self._decode(reader, conn, raw)
                if msg is None:
                    continue
                if conn.topic == self.info_topic:
                    try:
                        intr = intrinsics_from_k(int(msg.width), int(msg.height), _k_of(msg))
                    except BagError:
                        self.counters["camera_info_bad"] += 1
                    continue
                try:
                    depth = decode_depth_image(
                        int(msg.width),
                        int(msg.height),
                        str(msg.encoding),
                        int(msg.is_bigendian),
                        int(msg.step),
                        msg.data,
                    )
                except BagError as exc:
                    self.counters["frames_undecodable"] += 1
                    self.first_error = self.first_error or str(exc)
                    continue
                if (intr.width_px, intr.height_px) != (depth.shape[1], depth.shape[0]):
                    self.counters["frames_info_mismatch"] += 1  # info of another resolution: no intrinsics
                    continue
                yield stamp_ns_of(msg.header), depth, intr
        finally:
            self._reader = None
            reader.close()


@dataclass
class BagPoses:
    """Poses of a bag topic in the bag's frame: (stamp_ns, position (3,), quaternion w x y z (4,))."""

    topic: str
    frame_id: str
    child_frame_id: str
    poses: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]]
    counters: Counter[str]


_PoseRow = tuple[int, Any, Any, str, str]  # stamp_ns, position, orientation, frame_id, child_frame_id


def _pose_rows(msg: Any, msgtype: str) -> list[_PoseRow]:
    """The poses one message carries (a TFMessage carries several)."""
    if msgtype == "tf2_msgs/msg/TFMessage":
        return [row for tf in msg.transforms for row in _pose_rows(tf, "geometry_msgs/msg/TransformStamped")]
    stamp = stamp_ns_of(msg.header)
    if msgtype == "nav_msgs/msg/Odometry":
        return [(stamp, msg.pose.pose.position, msg.pose.pose.orientation, msg.header.frame_id, msg.child_frame_id)]
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return [(stamp, msg.pose.position, msg.pose.orientation, msg.header.frame_id, "")]
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return [(stamp, msg.pose.pose.position, msg.pose.pose.orientation, msg.header.frame_id, "")]
    if msgtype == "geometry_msgs/msg/TransformStamped":
        t = msg.transform
        return [(stamp, t.translation, t.rotation, msg.header.frame_id, msg.child_frame_id)]
    raise BagError(f"{msgtype} is not a pose message ({', '.join(POSE_TYPES)})")


def _frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 frame ids often start with '/', tf2 ids never do


def read_bag_poses(path: str | Path, topic: str, world_frame: str = "", body_frame: str = "") -> BagPoses:
    """Every pose on `topic`, in stamp order as recorded. For /tf (TFMessage) the transforms from world_frame
    to body_frame; without names, the only edge the topic carries. BagError when the frames are not there."""
    reader = _reader(Path(path))
    counters: Counter[str] = Counter()
    edges: Counter[tuple[str, str]] = Counter()
    out: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = []
    frames = ("", "")
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise BagError(f"{path}: no topic {topic} (see --list-topics)")
        rows: list[_PoseRow] = []
        for conn, _t, raw in reader.messages(connections=conns):
            if len(raw) > MAX_MESSAGE_BYTES:
                counters["messages_oversize"] += 1
                continue
            try:
                items = _pose_rows(reader.deserialize(raw, conn.msgtype), conn.msgtype)
            except Exception:  # a malformed payload: count it, keep the others
                counters["messages_undecodable"] += 1
                continue
            for stamp, pos, rot, parent, child in items:
                edges[(_frame(parent), _frame(child))] += 1
                rows.append((stamp, pos, rot, _frame(parent), _frame(child)))
    finally:
        reader.close()
    if world_frame or body_frame:
        want = [
            e
            for e in edges
            if (not world_frame or e[0] == _frame(world_frame)) and (not body_frame or e[1] == _frame(body_frame))
        ]
    else:
        want = list(edges)
    if len(want) != 1:
        listed = ", ".join(f"{a} -> {b}" for a, b in sorted(edges)) or "none"
        what = "no" if not want else "several"
        raise BagError(
            f"{topic}: {what} matching frame pair (the topic has {listed}); "
            "name them with --world-frame and --body-frame"
        )
    frames = want[0]
    for stamp, pos, rot, parent, child in rows:
        if (parent, child) != frames:
            continue
        p = np.array([float(pos.x), float(pos.y), float(pos.z)])
        q = np.array([float(rot.w), float(rot.x), float(rot.y), float(rot.z)])
        norm = float(np.linalg.norm(q))
        if not (np.all(np.isfinite(p)) and math.isfinite(norm) and 0.9 < norm < 1.1):
            counters["poses_invalid"] += 1
            continue
        out.append((stamp, p, q / norm))
    out.sort(key=lambda r: r[0])
    return BagPoses(topic, frames[0], frames[1], out, counters)


# --------------------------------------------------------------------------- static transforms (camera mounting)


def static_transforms(path: str | Path) -> dict[tuple[str, str], NDArray[np.float64]]:
    """(parent, child) -> 4x4 parent_from_child of every transform on /tf_static (the newest of each)."""
    reader = _reader(Path(path))
    out: dict[tuple[str, str], NDArray[np.float64]] = {}
    try:
        conns = [c for c in reader.connections if c.topic == "/tf_static" and c.msgtype == POSE_TYPES[4]]
        for conn, _t, raw in reader.messages(connections=conns):
            if len(raw) > MAX_MESSAGE_BYTES:
                continue
            try:
                rows = _pose_rows(reader.deserialize(raw, conn.msgtype), conn.msgtype)
                for _stamp, pos, rot, parent, child in rows:
                    p = np.array([float(pos.x), float(pos.y), float(pos.z)])
                    q = np.array([float(rot.w), float(rot.x), float(rot.y), float(rot.z)])
                    if np.all(np.isfinite(p)) and 0.9 < float(np.linalg.norm(q)) < 1.1:
                        out[(_frame(parent), _frame(child))] = se3_matrix(quat_to_matrix(q), p)
            except Exception:  # a malformed /tf_static message: the mounting falls back to the config
                continue
    finally:
        reader.close()
    return out


def chain(
    transforms: dict[tuple[str, str], NDArray[np.float64]], parent: str, child: str
) -> NDArray[np.float64] | None:
    """parent_from_child through the static tree (edges walked either way), or None if they are not connected."""
    parent, child = _frame(parent), _frame(child)
    edges: dict[str, list[tuple[str, NDArray[np.float64]]]] = {}
    for (a, b), t in transforms.items():
        edges.setdefault(a, []).append((b, t))
        edges.setdefault(b, []).append((a, se3_inverse(t)))
    best: dict[str, NDArray[np.float64]] = {parent: np.eye(4)}
    todo = [parent]
    while todo:
        frame = todo.pop()
        for nxt, t in edges.get(frame, []):
            if nxt not in best:
                best[nxt] = best[frame] @ t
                todo.append(nxt)
    return best.get(child)


def image_frame_id(path: str | Path, topic: str) -> str:
    """header.frame_id of the first decodable image on topic ('' if none)."""
    reader = _reader(Path(path))
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _t, raw in reader.messages(connections=conns):
            if len(raw) > MAX_MESSAGE_BYTES:
                continue
            try:
                return _frame(str(reader.deserialize(raw, conn.msgtype).header.frame_id))
            except Exception:
                continue
    finally:
        reader.close()
    return ""
