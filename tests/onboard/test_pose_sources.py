"""Pose sources: TUM files (the recorder's format), Zenoh VIO topic, and MAVSDK telemetry from a MAVLink autopilot."""

from __future__ import annotations

import math
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from common.frames import PoseNED, quat_from_euler
from common.messages import MAP, POSE, Header, VehicleState
from common.net import wait_until
from common.realsense import Intrinsics
from onboard.pose_buffer import PoseBuffer
from onboard.pose_sources import (
    BagPoseSource,
    FilePoseSource,
    MavsdkPoseSource,
    PoseSourceError,
    TumPoseSource,
    ZenohPoseSource,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from onboard_fixtures import FakeAutopilot, free_port, loopback_pair  # noqa: E402


def test_tum_round_trip_through_the_recorder_format(tmp_path: Path) -> None:
    from common.tum import write_tum

    stamps = [1_000_000_000 + 10_000_000 * k for k in range(5)]
    pos = np.array([[0.1 * k, -0.2 * k, -1.0] for k in range(5)])
    quats = np.array([quat_from_euler(0.0, 0.0, 0.3 * k) for k in range(5)])
    write_tum(tmp_path / "vio.tum", stamps, pos, quats)
    got: list[tuple[int, PoseNED]] = []
    TumPoseSource(tmp_path / "vio.tum").start(lambda t, p: got.append((t, p)))
    assert [t for t, _ in got] == stamps
    assert got[3][1].north_m == pytest.approx(0.3) and got[3][1].yaw_rad == pytest.approx(0.9)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1.0 0 0 0 0 0 0\n", "8 fields"),
        ("1.0 0 0 nan 0 0 0 1\n", "NaN"),
        ("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", "increase"),
        ("# only a comment\n", "no poses"),
    ],
)
def test_bad_tum_files_are_clear_errors(tmp_path: Path, text: str, match: str) -> None:
    (tmp_path / "bad.tum").write_text(text)
    with pytest.raises(PoseSourceError, match=match):
        TumPoseSource(tmp_path / "bad.tum")


def test_missing_tum_file(tmp_path: Path) -> None:
    with pytest.raises(PoseSourceError, match="not found"):
        TumPoseSource(tmp_path / "nope.tum")


def test_zenoh_vio_topic_feeds_the_buffer() -> None:
    with loopback_pair() as (a, b, _):
        buf = PoseBuffer()
        ZenohPoseSource(b, POSE).start(buf.add)
        k = iter(range(1, 10**6))

        def send() -> bool:
            n = next(k)
            a.publish(
                POSE,
                VehicleState(
                    Header("drone1", n, n * 10_000_000),
                    np.array([0.01 * n, 0.0, -1.0]),
                    np.zeros(3),
                    np.array([1.0, 0.0, 0.0, 0.0]),
                ),
            )
            return len(buf) >= 3

        assert wait_until(send)
        assert buf.newest is not None and buf.newest.down_m == -1.0


def test_zenoh_rejects_unknown_topic() -> None:
    with pytest.raises(PoseSourceError):
        ZenohPoseSource(object(), MAP)  # type: ignore[arg-type]


def test_mavsdk_telemetry_poses_from_a_mavlink_autopilot() -> None:
    port = free_port(socket.SOCK_DGRAM)
    got: list[tuple[int, PoseNED]] = []
    with FakeAutopilot(port):
        src = MavsdkPoseSource(f"udpin://127.0.0.1:{port}", connect_timeout_s=20.0)
        src.start(lambda t, p: got.append((t, p)))
        try:
            assert wait_until(lambda: len(got) >= 10, 30.0), src.error
        finally:
            src.close()
    stamp, pose = got[-1]
    assert pose.east_m == pytest.approx(2.0, abs=1e-5) and pose.down_m == pytest.approx(-1.0, abs=1e-5)
    assert abs(pose.yaw_rad - math.pi / 2) < 1e-3
    assert [t for t, _ in got] == sorted(t for t, _ in got)
    assert got[-1][1].north_m > got[0][1].north_m  # it is flying north


def test_mavsdk_no_autopilot_reports_an_error() -> None:
    src = MavsdkPoseSource(f"udpin://127.0.0.1:{free_port(socket.SOCK_DGRAM)}", connect_timeout_s=0.5)
    src.start(lambda t, p: None)
    assert wait_until(lambda: bool(src.error), 15.0)
    src.close()
    assert "no autopilot" in src.error and src.counters["pose_source_errors"] == 1


def test_file_and_bag_pose_sources_deliver_ned(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "common"))
    from rosbag_fixtures import enu_yaw_quat, write_bag

    # ROS odometry 1 m east, 2 m north, 3 m up, facing north, at 50 Hz
    poses = [(1_000_000_000 + k * 20_000_000, (1.0, 2.0, 3.0), enu_yaw_quat(math.pi / 2)) for k in range(5)]
    intr = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    bag = write_bag(tmp_path / "bag", [(1_000_000_000, np.full((6, 8), 1000, np.uint16))], intr, poses)
    src = BagPoseSource(bag, "/odom")
    got: list[tuple[int, PoseNED]] = []
    src.start(lambda t, p: got.append((t, p)))
    assert src.rate_hz == pytest.approx(50.0) and src.frame == "enu" and len(got) == 5
    assert got[0][1].position == pytest.approx([2.0, 1.0, -3.0]) and got[0][1].yaw_rad == pytest.approx(0.0, abs=1e-9)
    csv = tmp_path / "data.csv"
    csv.write_text("".join(f"{t},1.0,2.0,3.0,{q[0]},{q[1]},{q[2]},{q[3]}\n" for t, _, q in poses))
    f = FilePoseSource(csv, frame="enu")
    assert f.format == "euroc" and f.poses == got
    with pytest.raises(PoseSourceError, match="no topic /nope"):
        BagPoseSource(bag, "/nope")
