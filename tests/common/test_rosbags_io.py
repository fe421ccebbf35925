"""ROS bags written by rosbags' own Writer (ROS 2 sqlite3 and MCAP, ROS 1), RealSense recordings told apart by
content, bounded decoding of hostile images and payloads."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from common.realsense import Intrinsics, write_recording
from common.rosbags_io import (
    IMAGE_TYPE,
    BagDepthReader,
    BagError,
    bag_path,
    chain,
    choose_depth_topics,
    choose_pose_topic,
    decode_depth_image,
    intrinsics_from_k,
    is_realsense,
    list_topics,
    read_bag_poses,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from rosbag_fixtures import DEPTH, INFO, enu_yaw_quat, image_msg, write_bag  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
INTR = Intrinsics(64, 48, 50.0, 51.0, 31.5, 23.5)
TYPES = get_typestore(Stores.ROS2_HUMBLE)


def frames(n: int = 4) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(n)
    return [(2_000_000_000 + k * 33_333_333, rng.integers(0, 8000, (48, 64), dtype=np.uint16)) for k in range(n)]


def poses(n: int = 12, yaw_enu: float = math.pi / 2) -> list[tuple[int, tuple[float, ...], tuple[float, ...]]]:
    return [(2_000_000_000 + k * 10_000_000, (0.1 * k, 2.0, 1.0), enu_yaw_quat(yaw_enu)) for k in range(n)]


@pytest.mark.parametrize(
    ("storage", "name", "encoding", "pose_type", "topic"),
    [
        ("sqlite3", "ros2", "16UC1", "nav_msgs/msg/Odometry", "/odom"),
        ("mcap", "ros2mcap", "32FC1", "geometry_msgs/msg/PoseStamped", "/vio/pose"),
        ("ros1", "ros1.bag", "16UC1", "tf2_msgs/msg/TFMessage", "/tf"),
    ],
)
def test_depth_and_poses_come_back_from_every_bag_format(
    tmp_path: Path, storage: str, name: str, encoding: str, pose_type: str, topic: str
) -> None:
    fr = frames()
    path = write_bag(
        tmp_path / name, fr, INTR, poses(), encoding=encoding, pose_type=pose_type, pose_topic=topic, storage=storage
    )
    topics = list_topics(path)
    assert {(t.name, t.count) for t in topics} == {(DEPTH, 4), (INFO, 4), (topic, 12)}
    assert not is_realsense(topics)
    reader = BagDepthReader(path)
    assert (reader.image_topic, reader.info_topic) == (DEPTH, INFO)
    got = list(reader)
    assert [s for s, _, _ in got] == [s for s, _ in fr]  # the image header stamps
    for (_, want), (_, depth, intr) in zip(fr, got, strict=True):
        assert intr == INTR
        assert np.array_equal(depth, want)  # 32FC1 metres round to the same millimetres
    world, body = ("odom", "base_link") if topic == "/tf" else ("", "")
    bp = read_bag_poses(path, topic, world, body)
    assert len(bp.poses) == 12 and bp.frame_id == "odom"
    stamp, pos, q = bp.poses[3]
    assert stamp == 2_030_000_000 and np.allclose(pos, [0.3, 2.0, 1.0])
    assert np.allclose(q, enu_yaw_quat(math.pi / 2))


def test_tf_with_several_edges_needs_the_frame_names(tmp_path: Path) -> None:
    path = write_bag(
        tmp_path / "b.bag",
        frames(2),
        INTR,
        poses(),
        pose_type="tf2_msgs/msg/TFMessage",
        pose_topic="/tf",
        storage="ros1",
    )
    with pytest.raises(BagError, match="base_link -> camera_link, odom -> base_link"):
        read_bag_poses(path, "/tf")
    with pytest.raises(BagError, match="no matching frame pair"):
        read_bag_poses(path, "/tf", "map", "base_link")
    assert read_bag_poses(path, "/tf", "/odom", "base_link").child_frame_id == "base_link"  # ROS 1 leading '/'


def test_realsense_recordings_are_recognised_by_their_topics(tmp_path: Path) -> None:
    write_recording(tmp_path / "rs.db3", frames(2), INTR)
    assert is_realsense(list_topics(tmp_path / "rs.db3"))
    assert is_realsense(list_topics(DATA / "realsense_v255.bag"))  # ROS 1, written by librealsense 2.55


def test_topic_choice_and_its_errors(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "b", frames(2), INTR, poses())
    topics = list_topics(path)
    assert choose_depth_topics(topics) == (DEPTH, INFO) and choose_pose_topic(topics) == "/odom"
    with pytest.raises(BagError, match="--depth-topic /nope: not a sensor_msgs/msg/Image topic"):
        choose_depth_topics(topics, image="/nope")
    with pytest.raises(BagError, match="not a pose topic"):
        choose_pose_topic(topics, DEPTH)
    no_poses = list_topics(write_bag(tmp_path / "c", frames(2), INTR, []))
    assert choose_pose_topic(no_poses) is None


def test_a_storage_file_inside_a_bag_folder_opens_the_folder(tmp_path: Path) -> None:
    path = write_bag(tmp_path / "b", frames(2), INTR, poses())
    db3 = next(path.glob("*.db3"))
    assert bag_path(db3) == path and bag_path(tmp_path) is None and bag_path(tmp_path / "x.txt") is None


def test_broken_files_are_one_bag_error(tmp_path: Path) -> None:
    (tmp_path / "zero.mcap").write_bytes(b"\0" * 1000)
    (tmp_path / "zero.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x01" * 100)
    for p in (tmp_path / "zero.mcap", tmp_path / "zero.bag"):
        with pytest.raises(BagError, match="not a readable ROS bag"):
            list_topics(p)


def test_undecodable_images_are_counted_and_skipped(tmp_path: Path) -> None:
    ts = TYPES
    fr = frames(3)
    good = bytes(ts.serialize_cdr(image_msg(ts, fr[0][0], fr[0][1], "16UC1"), IMAGE_TYPE))
    rgb = image_msg(ts, fr[1][0], fr[1][1], "16UC1")
    rgb.encoding = "rgb8"
    raws = [good, bytes(ts.serialize_cdr(rgb, IMAGE_TYPE)), good[: len(good) // 2]]
    reader = BagDepthReader(write_bag(tmp_path / "b", fr, INTR, poses(), raw_images=raws))
    got = list(reader)
    assert len(got) == 1 and np.array_equal(got[0][1], fr[0][1])
    assert reader.counters["frames_undecodable"] == 1 and reader.counters["messages_undecodable"] == 1
    assert "rgb8" in reader.first_error


def test_decoding_checks_sizes_and_converts_metres() -> None:
    metres = np.array([[1.0, np.nan, -1.0, 70.0]], dtype=">f4")
    depth = decode_depth_image(4, 1, "32FC1", 1, 16, metres.view(np.uint8).reshape(-1))
    assert depth.tolist() == [[1000, 0, 0, 0]]  # NaN, negative and beyond 65.535 m are no data
    padded = np.zeros((2, 10), np.uint8)  # 4 px of 16 bit plus 2 bytes of row padding
    padded[:, :8] = np.arange(8, dtype=np.uint16).astype("<u2").view(np.uint8).reshape(2, 8)
    assert decode_depth_image(4, 2, "16UC1", 0, 10, padded.reshape(-1)).tolist() == [[0, 1, 2, 3], [4, 5, 6, 7]]
    with pytest.raises(BagError, match="data bytes"):
        decode_depth_image(4, 2, "16UC1", 0, 8, b"\0" * 15)
    with pytest.raises(BagError, match="outside"):
        decode_depth_image(100_000, 100_000, "16UC1", 0, 200_000, b"")  # refused before any allocation
    with pytest.raises(BagError, match="camera info"):
        intrinsics_from_k(64, 48, [0.0] * 9)


@settings(max_examples=300, deadline=1000, suppress_health_check=[HealthCheck.too_slow])
@given(
    width=st.integers(-5, 5000),
    height=st.integers(-5, 5000),
    encoding=st.sampled_from(["16UC1", "mono16", "32FC1", "rgb8", ""]),
    big=st.integers(0, 1),
    step=st.integers(-10, 20000),
    data=st.binary(max_size=4096),
)
def test_fuzz_image_fields(width: int, height: int, encoding: str, big: int, step: int, data: bytes) -> None:
    try:
        depth = decode_depth_image(width, height, encoding, big, step, data)
    except BagError:
        return
    assert depth.dtype == np.uint16 and depth.shape == (height, width)


@settings(max_examples=300, deadline=1000)
@given(raw=st.binary(max_size=2048), cut=st.integers(0, 400), flip=st.integers(0, 255))
def test_fuzz_image_payloads(raw: bytes, cut: int, flip: int) -> None:
    """Random and mutated CDR payloads: rosbags' deserializer raises (what the reader counts) or gives a
    message whose decoding is bounded; nothing else escapes."""
    ts = TYPES
    good = bytearray(ts.serialize_cdr(image_msg(ts, 1, np.ones((4, 5), np.uint16), "16UC1"), IMAGE_TYPE))
    good[cut % len(good)] = flip
    for payload in (raw, bytes(good), bytes(good[: cut % len(good)])):
        try:
            msg = ts.deserialize_cdr(payload, IMAGE_TYPE)
        except Exception:  # counted as messages_undecodable by the reader
            continue
        try:
            depth = decode_depth_image(msg.width, msg.height, msg.encoding, msg.is_bigendian, msg.step, msg.data)
        except BagError:
            continue
        assert depth.shape == (msg.height, msg.width)


def test_static_chain_walks_the_tree_both_ways() -> None:
    a_b = np.eye(4)
    a_b[:3, 3] = [1.0, 0.0, 0.0]
    b_c = np.eye(4)
    b_c[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    tree = {("a", "b"): a_b, ("b", "c"): b_c, ("x", "y"): np.eye(4)}
    a_c = chain(tree, "a", "/c")
    assert a_c is not None and np.allclose(a_c, a_b @ b_c)
    c_a = chain(tree, "c", "a")
    assert c_a is not None and np.allclose(c_a @ a_c, np.eye(4))
    assert chain(tree, "a", "y") is None
