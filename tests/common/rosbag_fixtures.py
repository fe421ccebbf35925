"""ROS bags written in the test with rosbags' own Writer and its typestore serializer, as realsense-ros and
a VIO node would record them: depth images (16UC1 mm or 32FC1 m), camera info, and poses as Odometry,
PoseStamped or /tf in ROS's ENU / FLU convention."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from common.realsense import Intrinsics

DEPTH = "/camera/depth/image_rect_raw"
INFO = "/camera/depth/camera_info"


def _types(ros1: bool) -> Any:
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # the noetic store leaves tf2_msgs out
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def _header(ts: Any, stamp_ns: int, frame: str, ros1: bool) -> Any:
    time = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    h = ts.types["std_msgs/msg/Header"]
    return h(seq=0, stamp=time, frame_id=frame) if ros1 else h(stamp=time, frame_id=frame)


def image_msg(ts: Any, stamp_ns: int, depth_mm: np.ndarray, encoding: str, ros1: bool = False) -> Any:
    h, w = depth_mm.shape
    if encoding == "32FC1":
        data = (depth_mm.astype(np.float32) / 1000.0).astype("<f4").view(np.uint8).reshape(-1)
        step = 4 * w
    else:
        data = depth_mm.astype("<u2").view(np.uint8).reshape(-1)
        step = 2 * w
    return ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, stamp_ns, "camera_depth_optical_frame", ros1),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=data,
    )


def info_msg(ts: Any, stamp_ns: int, k: Intrinsics, ros1: bool = False) -> Any:
    kk = np.array([k.fx_px, 0.0, k.cx_px, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 1.0])
    pp = np.array([k.fx_px, 0.0, k.cx_px, 0.0, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0])
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    fields: dict[str, Any] = {
        "header": _header(ts, stamp_ns, "camera_depth_optical_frame", ros1),
        "height": k.height_px,
        "width": k.width_px,
        "distortion_model": "plumb_bob",
        "binning_x": 0,
        "binning_y": 0,
        "roi": roi,
    }
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
    fields.update(zip(names, (np.zeros(5), kk, np.eye(3).reshape(-1), pp), strict=True))
    return ts.types["sensor_msgs/msg/CameraInfo"](**fields)


def enu_yaw_quat(yaw_enu_rad: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a FLU body yawed by yaw_enu_rad about ENU up (0 = facing east, pi/2 = north)."""
    return (math.cos(yaw_enu_rad / 2), 0.0, 0.0, math.sin(yaw_enu_rad / 2))


def pose_msgs(ts: Any, msgtype: str, stamp_ns: int, xyz: Sequence[float], q_wxyz: Sequence[float], ros1: bool) -> Any:
    t = ts.types
    point = t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2])
    quat = t["geometry_msgs/msg/Quaternion"](x=q_wxyz[1], y=q_wxyz[2], z=q_wxyz[3], w=q_wxyz[0])
    pose = t["geometry_msgs/msg/Pose"](position=point, orientation=quat)
    header = _header(ts, stamp_ns, "odom", ros1)
    if msgtype == "nav_msgs/msg/Odometry":
        cov = np.zeros(36)
        twist = t["geometry_msgs/msg/Twist"](
            linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        )
        return t[msgtype](
            header=header,
            child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return t[msgtype](header=header, pose=pose)
    if msgtype == "tf2_msgs/msg/TFMessage":
        tr = t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]), rotation=quat
        )
        body = t["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id="base_link", transform=tr)
        cam = t["geometry_msgs/msg/TransformStamped"](
            header=_header(ts, stamp_ns, "base_link", ros1), child_frame_id="camera_link", transform=tr
        )
        return t[msgtype](transforms=[body, cam])
    raise ValueError(msgtype)


def write_bag(
    path: Path,
    frames: list[tuple[int, np.ndarray]],
    intr: Intrinsics,
    poses: list[tuple[int, Sequence[float], Sequence[float]]],
    *,
    encoding: str = "16UC1",
    pose_type: str = "nav_msgs/msg/Odometry",
    pose_topic: str = "/odom",
    storage: str = "sqlite3",
    raw_images: list[bytes] | None = None,
    static_tf: list[tuple[str, str, Sequence[float], Sequence[float]]] | None = None,
) -> Path:
    """A bag at `path`: a ROS 2 folder (storage 'sqlite3' or 'mcap') or a ROS 1 file (storage 'ros1').

    Messages go in by stamp, as a recorder writes them; raw_images replace the images' serialized bytes."""
    ros1 = storage == "ros1"
    ts = _types(ros1)
    items: list[tuple[int, str, Any]] = []
    for k, (stamp, depth) in enumerate(frames):
        items.append((stamp, "info", info_msg(ts, stamp, intr, ros1)))
        items.append((stamp + 1, "image", raw_images[k] if raw_images else image_msg(ts, stamp, depth, encoding, ros1)))
    for stamp, xyz, q in poses:
        items.append((stamp, "pose", pose_msgs(ts, pose_type, stamp, xyz, q, ros1)))
    types = {"info": "sensor_msgs/msg/CameraInfo", "image": "sensor_msgs/msg/Image", "pose": pose_type}
    topics = {"info": INFO, "image": DEPTH, "pose": pose_topic}
    if static_tf:  # the camera mounting, latched once at the start as realsense-ros publishes it
        t = ts.types
        tfs = [
            t["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, frames[0][0], parent, ros1),
                child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
                ),
            )
            for parent, child, xyz, q in static_tf
        ]
        items.append((0, "static", t["tf2_msgs/msg/TFMessage"](transforms=tfs)))
        types["static"], topics["static"] = "tf2_msgs/msg/TFMessage", "/tf_static"
    items.sort(key=lambda i: i[0])
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as w1:
            conns = {k: w1.add_connection(topics[k], types[k], typestore=ts) for k in types if poses or k != "pose"}
            for stamp, kind, msg in items:
                raw = msg if isinstance(msg, bytes) else ts.serialize_ros1(msg, types[kind])
                w1.write(conns[kind], stamp, raw)
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {k: w.add_connection(topics[k], types[k], typestore=ts) for k in types if poses or k != "pose"}
        for stamp, kind, msg in items:
            raw = msg if isinstance(msg, bytes) else ts.serialize_cdr(msg, types[kind])
            w.write(conns[kind], stamp, raw)
    return path
