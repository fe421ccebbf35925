"""`forkpath replay`: a simulated recording (real .db3 + TUM) mapped, written out, and sent over real Zenoh."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.cli import main
from common.config import TransportConfig
from common.messages import MAP, PROPOSALS, STATUS, Header, LocalMap, Message, Proposals, Status
from common.net import wait_until
from common.realsense import Intrinsics, write_recording
from common.transport import Transport
from common.tum import write_tum

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from onboard_fixtures import free_port, record_corridor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "common"))
from rosbag_fixtures import DEPTH, INFO, enu_yaw_quat, image_msg, write_bag  # noqa: E402


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "corridor"
    meta = record_corridor(out, duration_s=1.0, fps=15)
    assert meta["frames"] >= 15
    return out


def n_frames(log_dir: Path) -> int:
    return int(json.loads((log_dir / "meta.json").read_text())["frames"])


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_map_only_writes_maps_pictures_summary_and_leaves_inputs_alone(
    log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = digest(log_dir)
    out = tmp_path / "out"
    n = n_frames(log_dir)
    assert main(["replay", str(log_dir), "--out", str(out), "--no-send", "--every", "5"]) == 0
    assert digest(log_dir) == before  # never writes to its inputs
    summary = json.loads((out / "summary.json").read_text())
    c = summary["counters"]
    assert c["frames_read"] == n and c["frames_mapped"] == n and summary["mode"] == "map-only"
    maps = sorted((out / "maps").glob("*.npz"))
    assert len(maps) == n and len(list((out / "pictures").glob("*.png"))) == n // 5
    last = np.load(maps[-1])
    grid = last["grid"]
    assert grid.shape == (4, 128, 128) and np.array_equal(grid[:3].sum(axis=0), np.ones((128, 128)))
    assert grid[0].sum() > 50 and grid[1].sum() > 500 and grid[3].sum() >= 10  # walls, free space, the track
    stamps = [int(np.load(m)["stamp_ns"]) for m in maps]
    assert stamps == sorted(stamps) and stamps[0] == 1_000_000_000  # the log's own stamps are kept
    assert f"{n} of {n} frames mapped" in capsys.readouterr().out


def test_full_path_through_zenoh_to_a_ground_station(log_dir: Path, tmp_path: Path) -> None:
    """Recording -> replay -> real Zenoh on loopback -> a subscriber that answers each map with proposals."""
    port = free_port()
    gs = Transport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], drone_id="groundstation"))
    maps: list[LocalMap] = []

    def answer(msg: Message) -> None:
        assert isinstance(msg, LocalMap)
        maps.append(msg)
        wp = np.tile(np.array([[64.0, 64.0], [32.0, 64.0]], np.float32), (4, 1, 1))
        gs.publish(
            PROPOSALS,
            Proposals(
                Header("drone1", len(maps), time.time_ns()),
                msg.header.seq,
                wp,
                wp,
                np.full(4, 0.5, np.float32),
                0,
                1.0,
                msg.flight_down_m,
                msg.header.stamp_ns,
            ),
        )

    gs.subscribe(MAP, answer, drone_id="drone1")
    stop = False

    def heartbeat() -> None:
        seq = 0
        while not stop:
            seq += 1
            gs.publish(STATUS, Status(Header("groundstation", seq, time.time_ns()), "groundstation", "planning"))
            time.sleep(0.1)

    beat = threading.Thread(target=heartbeat, daemon=True)
    beat.start()
    out = tmp_path / "out"
    n = n_frames(log_dir)
    try:
        rc = main(
            [
                "replay",
                str(log_dir),
                "--out",
                str(out),
                "--every",
                "0",
                "--connect-s",
                "10",
                "--wait-s",
                "5",
                "--set",
                f'transport.connect=["tcp/127.0.0.1:{port}"]',
            ]
        )
        assert rc == 0
        assert wait_until(lambda: len(maps) == n, 5.0)
    finally:
        stop = True
        beat.join()
        gs.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["groundstation_seen"] and summary["counters"]["maps_sent"] == n
    assert [m.header.seq for m in maps] == list(range(1, n + 1))  # every map, in order
    saved = np.load(out / "maps" / f"{n:06d}.npz")
    assert np.array_equal(saved["grid"], maps[-1].grid)
    assert float(saved["window_north_m"]) == pytest.approx(maps[-1].window_north_m)
    assert summary["proposals_written"] == n and len(list((out / "proposals").glob("*.npz"))) == n


def test_output_inside_the_input_folder_is_refused(log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(log_dir), "--out", str(log_dir / "out"), "--no-send"]) == 2
    assert "never writes next to its inputs" in capsys.readouterr().err
    assert not (log_dir / "out").exists()


def test_bad_inputs_are_one_line_errors(log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    garbage = inputs / "bad.db3"
    garbage.write_bytes(b"\0" * 4096)
    (inputs / "bad.tum").write_text((log_dir / "vio.tum").read_text())
    (inputs / "broken.tum").write_text("1.0 0 0 0 0 0 0 nan\n")
    cases = [
        (["replay", str(garbage), "--out", str(tmp_path / "o1")], "bad.db3"),
        (["replay", str(inputs / "missing.db3")], "recording not found"),
        (["replay", str(log_dir / "depth.db3"), "--poses", str(inputs / "none.tum")], "pose file not found"),
        (
            ["replay", str(log_dir), "--poses", str(inputs / "broken.tum"), "--out", str(tmp_path / "o2")],
            "broken.tum:1",
        ),
    ]
    for argv, expected in cases:
        assert main([*argv, "--no-send"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("forkpath replay: error:") and expected in err[0], err


def test_poses_on_another_clock_exit_non_zero_with_the_offset_to_set(
    log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a trajectory 10 s later: no frame has a pose near it, none is mapped, all are counted, the run fails
    # with the estimated clock offset; applied, it maps every frame
    lines = [ln.split() for ln in (log_dir / "vio.tum").read_text().splitlines() if not ln.startswith("#")]
    (tmp_path / "poses").mkdir()
    late = tmp_path / "poses" / "late.tum"
    late.write_text("".join(f"{float(f[0]) + 10:.9f} {' '.join(f[1:])}\n" for f in lines))
    out = tmp_path / "out"
    assert main(["replay", str(log_dir), "--poses", str(late), "--out", str(out), "--no-send"]) == 2
    summary = json.loads((out / "summary.json").read_text())
    c = summary["counters"]
    n = n_frames(log_dir)
    assert c["frames_read"] == n and c["frames_no_pose"] == n and "frames_mapped" not in c
    assert summary["clock_offset_estimate_s"] == pytest.approx(10.0, abs=1e-6)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"0 of {n} frames mapped" in err[0] and "map.camera_clock_offset_s=10" in err[0], err
    out2 = tmp_path / "out2"
    argv = ["replay", str(log_dir), "--poses", str(late), "--out", str(out2), "--no-send"]
    assert main([*argv, "--set", "map.camera_clock_offset_s=10"]) == 0
    assert json.loads((out2 / "summary.json").read_text())["counters"]["frames_mapped"] == n


def test_local_runs_the_networks_in_process(log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from groundstation.flight.planner import WEIGHTS_DIR

    out = tmp_path / "out"
    rc = main(["replay", str(log_dir), "--out", str(out), "--local", "--every", "8"])
    if not (WEIGHTS_DIR / "tpnet.pt").is_file():  # a checkout without the trained weights: a clear error
        assert rc == 2 and "weights" in capsys.readouterr().err
        return
    assert rc == 0
    n = n_frames(log_dir)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "local" and summary["proposals_written"] == n
    p = np.load(out / "proposals" / f"{n:06d}.npz")
    assert p["waypoints_rc"].shape[0] == p["scores"].shape[0] >= 1 and int(p["map_seq"]) == n
    assert len(list((out / "pictures").glob("*.png"))) == n // 8


# --------------------------------------------------------------------------- recordings as people record them

WALL_NORTH_M = 2.3  # a wall across the corridor, 2.3 m north of the start
SPEED_M_S = 0.5  # flying north towards it, level, 1 m up (the flight height)


def wall_intrinsics(width: int, height: int) -> Intrinsics:
    f = width / 2 / math.tan(math.radians(43.5))  # ~87 deg horizontal, as a D435 in every mode
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2, 0.001)


def wall_frames(
    intr: Intrinsics, fps: float, n: int, t0_ns: int = 5_000_000_000, camera_ahead_m: float = 0.0
) -> list[tuple[int, np.ndarray]]:
    """Depth of the wall seen by a level camera camera_ahead_m in front of the flying body."""
    out = []
    for k in range(n):
        stamp = t0_ns + int(round(k * 1e9 / fps))
        north = SPEED_M_S * (stamp - t0_ns) * 1e-9 + camera_ahead_m
        out.append((stamp, np.full((intr.height_px, intr.width_px), round((WALL_NORTH_M - north) * 1000), np.uint16)))
    return out


def pose_stamps(first_ns: int, last_ns: int, rate_hz: float, offset_s: float) -> np.ndarray:
    """Poses at rate_hz covering the frames from first to last, their clock offset_s from the frames'."""
    period = 1e9 / rate_hz
    k = np.arange(-1, int((last_ns - first_ns) / period) + 3)
    return (first_ns + int(offset_s * 1e9) + k * period).astype(np.int64)


def north_at(stamps_ns: np.ndarray, t0_ns: int) -> np.ndarray:
    return SPEED_M_S * (stamps_ns - t0_ns) * 1e-9


def write_wall_tum(path: Path, stamps: np.ndarray, t0_ns: int) -> None:
    n = north_at(stamps, t0_ns)
    write_tum(
        path, stamps, np.stack([n, np.zeros_like(n), np.full_like(n, -1.0)], 1), np.tile([1.0, 0, 0, 0], (len(n), 1))
    )


def check_wall(out: Path, wall_north_m: float = WALL_NORTH_M) -> None:
    """The mosaic holds the wall once, where it is: every occupied cell within a cell of 2.3 m north."""
    m = np.load(out / "mosaic.npz")
    rows, _ = np.nonzero(m["occupied"])
    north = float(m["origin_ne_m"][0]) + (rows + 0.5) * float(m["resolution_m"])
    assert len(rows) > 40, len(rows)
    assert np.all(np.abs(north - wall_north_m) <= 0.05 + 1e-9), (north.min(), north.max())
    assert (out / "mosaic.png").stat().st_size > 1000


def replay_summary(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, Any], str]:
    rc = main(argv)
    out = Path(argv[argv.index("--out") + 1])
    text = capsys.readouterr()
    return rc, json.loads((out / "summary.json").read_text()), text.out + text.err


@pytest.mark.parametrize(("width", "height"), [(424, 240), (640, 480), (848, 480), (1280, 720)])
def test_any_realsense_resolution_maps_every_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], width: int, height: int
) -> None:
    intr = wall_intrinsics(width, height)
    fr = wall_frames(intr, 30, 8)
    (tmp_path / "rec").mkdir()
    write_recording(tmp_path / "rec" / "log.db3", fr, intr)  # the camera size config stays 848 x 480
    write_wall_tum(tmp_path / "rec" / "log.tum", pose_stamps(fr[0][0], fr[-1][0], 30, 0.002), fr[0][0])
    out = tmp_path / "out"
    rc, s, text = replay_summary(["replay", str(tmp_path / "rec" / "log.db3"), "--out", str(out), "--no-send"], capsys)
    assert rc == 0 and s["counters"]["frames_mapped"] == 8 and "frames_wrong_size" not in s["counters"]
    assert s["resolutions"] == {f"{width}x{height}": 8} and s["notes"] == [] and "note" not in text
    check_wall(out)


@pytest.mark.parametrize(("rate_hz", "offset_s"), [(10.0, 0.004), (15.0, 0.001), (30.0, -0.003), (200.0, 0.0007)])
def test_pose_files_at_any_rate_map_every_frame_with_at_most_a_rate_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rate_hz: float, offset_s: float
) -> None:
    intr = wall_intrinsics(640, 480)
    fr = wall_frames(intr, 15, 12)
    for d in ("rec", "poses"):
        (tmp_path / d).mkdir()
    write_recording(tmp_path / "rec" / "log.db3", fr, intr)
    write_wall_tum(tmp_path / "poses" / "p.tum", pose_stamps(fr[0][0], fr[-1][0], rate_hz, offset_s), fr[0][0])
    out = tmp_path / "out"
    argv = [
        "replay",
        str(tmp_path / "rec" / "log.db3"),
        "--poses",
        str(tmp_path / "poses" / "p.tum"),
        "--out",
        str(out),
    ]
    rc, s, text = replay_summary([*argv, "--no-send"], capsys)
    assert rc == 0 and s["counters"]["frames_mapped"] == 12, s
    assert s["pose_rate_hz"] == pytest.approx(rate_hz, rel=1e-3)
    assert s["pose_max_gap_s"] == pytest.approx(2 / rate_hz, rel=1e-3) and s["pose_gap_from"] == "pose rate"
    if rate_hz < 15:
        assert len(s["notes"]) == 1 and s["notes"][0].startswith(f"poses ({rate_hz:.1f} Hz) are slower")
    else:
        assert s["notes"] == []
    check_wall(out)


def test_a_gap_set_too_small_names_the_gap_that_maps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    intr = wall_intrinsics(640, 480)
    fr = wall_frames(intr, 15, 12)
    for d in ("rec", "poses"):
        (tmp_path / d).mkdir()
    write_recording(tmp_path / "rec" / "log.db3", fr, intr)
    write_wall_tum(tmp_path / "poses" / "p.tum", np.asarray([s + 3_000_000 for s, _ in fr]), fr[0][0])  # per frame
    argv = ["replay", str(tmp_path / "rec" / "log.db3"), "--poses", str(tmp_path / "poses" / "p.tum"), "--no-send"]
    rc, s, text = replay_summary([*argv, "--out", str(tmp_path / "o"), "--set", "map.pose_max_gap_s=0.02"], capsys)
    assert rc == 2 and "frames_mapped" not in s["counters"]
    err = [ln for ln in text.splitlines() if ln.startswith("forkpath replay: error:")]
    assert len(err) == 1
    assert (
        "0 of 12 frames mapped: 12 of 12 frames had no pose within 0.02 s (tum:p.tum 15.0 Hz, 0.003 s offset" in err[0]
    )
    assert err[0].endswith("use --set map.pose_max_gap_s=0.1"), err
    rc, s, _ = replay_summary([*argv, "--out", str(tmp_path / "o2"), "--set", "map.pose_max_gap_s=0.1"], capsys)
    assert rc == 0 and s["counters"]["frames_mapped"] == 12


def enu_odometry(stamps: np.ndarray, t0_ns: int) -> list[tuple[int, tuple[float, ...], tuple[float, ...]]]:
    """The same flight as ROS odometry: x east, y north, z up, FLU body facing north (ENU yaw +90 deg)."""
    q = enu_yaw_quat(math.pi / 2)
    return [(int(s), (0.0, float(n), 1.0), q) for s, n in zip(stamps, north_at(stamps, t0_ns), strict=True)]


@pytest.mark.parametrize(
    ("storage", "name", "encoding", "pose_type", "topic", "extra"),
    [
        ("sqlite3", "ros2", "16UC1", "nav_msgs/msg/Odometry", "/odom", []),
        ("mcap", "ros2mcap", "32FC1", "geometry_msgs/msg/PoseStamped", "/vio/pose", []),
        (
            "ros1",
            "ros1.bag",
            "16UC1",
            "tf2_msgs/msg/TFMessage",
            "/tf",
            ["--world-frame", "odom", "--body-frame", "base_link"],
        ),
    ],
)
def test_ros_bags_with_depth_and_poses_replay(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    storage: str,
    name: str,
    encoding: str,
    pose_type: str,
    topic: str,
    extra: list[str],
) -> None:
    intr = wall_intrinsics(640, 480)
    fr = wall_frames(intr, 30, 10)
    (tmp_path / "bags").mkdir()
    poses = enu_odometry(pose_stamps(fr[0][0], fr[-1][0], 100, 0.0), fr[0][0])
    bag = write_bag(
        tmp_path / "bags" / name,
        fr,
        intr,
        poses,
        encoding=encoding,
        pose_type=pose_type,
        pose_topic=topic,
        storage=storage,
    )
    assert main(["replay", str(bag), "--list-topics"]) == 0
    listed = capsys.readouterr().out
    assert (
        f"{topic}  {pose_type}" in listed
        and "/camera/depth/image_rect_raw  sensor_msgs/msg/Image  (10 messages)" in listed
    )
    chosen = f"replay: depth {DEPTH}, camera info {INFO}, poses {topic}"
    assert chosen in listed, listed
    out = tmp_path / "out"
    rc, s, _ = replay_summary(["replay", str(bag), "--out", str(out), "--no-send", *extra], capsys)
    assert rc == 0 and s["log_kind"] == "rosbag" and s["pose_frame"] == "enu", s
    assert s["counters"]["frames_read"] == 10 and s["counters"]["frames_mapped"] == 10
    check_wall(out)  # ENU north is NED north: the wall is where the flight put it


def test_a_bag_without_poses_needs_a_pose_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    intr = wall_intrinsics(424, 240)
    fr = wall_frames(intr, 30, 4)
    (tmp_path / "bags").mkdir()
    bag = write_bag(tmp_path / "bags" / "depth_only", fr, intr, [])
    assert main(["replay", str(bag), "--out", str(tmp_path / "o"), "--no-send"]) == 2
    assert "no pose topic in this bag" in capsys.readouterr().err
    (tmp_path / "poses").mkdir()
    write_wall_tum(tmp_path / "poses" / "p.tum", pose_stamps(fr[0][0], fr[-1][0], 30, 0.0), fr[0][0])
    argv = [
        "replay",
        str(bag),
        "--poses",
        str(tmp_path / "poses" / "p.tum"),
        "--out",
        str(tmp_path / "o2"),
        "--no-send",
    ]
    rc, s, _ = replay_summary(argv, capsys)
    assert rc == 0 and s["counters"]["frames_mapped"] == 4


def test_euroc_and_kitti_pose_files_in_their_own_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    intr = wall_intrinsics(640, 480)
    fr = wall_frames(intr, 30, 10)
    for d in ("rec", "euroc", "kitti"):
        (tmp_path / d).mkdir()
    write_recording(tmp_path / "rec" / "log.db3", fr, intr)
    stamps = pose_stamps(fr[0][0], fr[-1][0], 200, 0.0)
    north = north_at(stamps, fr[0][0])
    q = enu_yaw_quat(math.pi / 2)  # EuRoC: z-up world, FLU body (here facing north)
    rows = [f"{s},0.0,{n:.9f},1.0,{q[0]:.12f},{q[1]},{q[2]},{q[3]:.12f}" for s, n in zip(stamps, north, strict=True)]
    (tmp_path / "euroc" / "data.csv").write_text("#timestamp [ns],x,y,z,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")
    # KITTI: the camera's optical frame in the first camera's; 1 m up is optical -y, forward optical +z
    kitti = [f"{s * 1e-9:.9f} 1 0 0 0 0 1 0 -1.0 0 0 1 {n:.9f}" for s, n in zip(stamps, north, strict=True)]
    (tmp_path / "kitti" / "poses.txt").write_text("\n".join(kitti) + "\n")
    for fmt, path, frame in (("euroc", "euroc/data.csv", "enu"), ("kitti", "kitti/poses.txt", "optical")):
        out = tmp_path / f"out_{fmt}"
        argv = ["replay", str(tmp_path / "rec" / "log.db3"), "--poses", str(tmp_path / path), "--out", str(out)]
        rc, s, _ = replay_summary([*argv, "--no-send"], capsys)
        assert rc == 0 and s["pose_frame"] == frame and s["counters"]["frames_mapped"] == 10, s
        check_wall(out)
    # the same EuRoC file read as NED puts the drone 1 m under the floor: nothing at flight height, a clear exit
    argv = ["replay", str(tmp_path / "rec" / "log.db3"), "--poses", str(tmp_path / "euroc/data.csv"), "--no-send"]
    rc, s, _ = replay_summary([*argv, "--out", str(tmp_path / "wrong"), "--pose-frame", "ned"], capsys)
    assert s["pose_frame"] == "ned" and not s["mosaic"].get("cells_occupied")
    assert any("the poses fly -1.00 m above their origin" in n and "--pose-frame (now ned)" in n for n in s["notes"])


def test_a_realsense_ros1_bag_plays_through_pyrealsense2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = Path(__file__).resolve().parents[1] / "common" / "data" / "realsense_v255.bag"
    (tmp_path / "poses").mkdir()
    stamps = np.arange(0.9e9, 1.3e9, 1e7).astype(np.int64)
    write_tum(
        tmp_path / "poses" / "p.tum",
        stamps,
        np.tile([0, 0, -1.0], (len(stamps), 1)),
        np.tile([1.0, 0, 0, 0], (len(stamps), 1)),
    )
    argv = ["replay", str(bag), "--poses", str(tmp_path / "poses" / "p.tum"), "--out", str(tmp_path / "o"), "--no-send"]
    rc, s, _ = replay_summary(argv, capsys)
    assert s["log_kind"] == "realsense" and s["depth_source"] == "playback" and s["resolutions"] == {"64x48": 5}
    assert rc == 0 and s["counters"]["frames_read"] == 5 and s["counters"]["frames_mapped"] >= 1


def noisy_wall_recording(folder: Path, n: int) -> tuple[Path, list[tuple[int, np.ndarray]]]:
    """A real .db3 written by the recorder (the wall, +-5 mm of noise so that every frame takes pages of its own)
    and its TUM poses beside it."""
    intr = wall_intrinsics(424, 240)
    rng = np.random.default_rng(7)
    noisy = [(s, d.astype(np.int32) + rng.integers(-5, 6, d.shape)) for s, d in wall_frames(intr, 30, n)]
    fr = [(s, d.astype(np.uint16)) for s, d in noisy]
    folder.mkdir()
    write_recording(folder / "log.db3", fr, intr)
    write_wall_tum(folder / "log.tum", pose_stamps(fr[0][0], fr[-1][0], 100, 0.0), fr[0][0])
    return folder / "log.db3", fr


@pytest.mark.parametrize("frac", [0.3, 0.77, 0.999])
def test_a_truncated_recording_replays_what_it_has_and_exits_0_with_a_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], frac: float
) -> None:
    """A recording cut at an arbitrary byte (a copy or a recorder stopped short): the frames before the cut are
    mapped, the run succeeds, and the summary and a note say the rest is lost."""
    log, fr = noisy_wall_recording(tmp_path / "rec", 45)
    data = log.read_bytes()
    log.write_bytes(data[: int(len(data) * frac)])
    rc, s, text = replay_summary(["replay", str(log), "--out", str(tmp_path / "out"), "--no-send"], capsys)
    c = s["counters"]
    assert rc == 0, text
    assert 0 < c["frames_read"] < 45 and c["frames_mapped"] == c["frames_read"] and c["recording_errors"] == 1, c
    assert c["frames_read"] >= int(45 * frac) - 8  # what the cut kept, give or take the pages of a few frames
    lost = [n for n in s["notes"] if "damaged recording" in n and "the rest is lost" in n]
    assert len(lost) == 1 and f"replay: note: {lost[0]}" in text and "error" not in text
    check_wall(tmp_path / "out")


def test_a_recording_with_nothing_usable_left_exits_2_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log, _ = noisy_wall_recording(tmp_path / "rec", 10)
    log.write_bytes(log.read_bytes()[:5000])  # the schema and the device's description, no frame
    rc = main(["replay", str(log), "--out", str(tmp_path / "out"), "--no-send"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("forkpath replay: error:")]
    assert rc == 2 and len(err) == 1 and "log.db3: damaged recording" in err[0], err
    assert "nothing readable" in err[0] or "no whole frame" in err[0], err


def cut_ros2_bag(tmp_path: Path, storage: str, n: int = 30) -> Path:
    """A ROS 2 bag written by rosbags (depth, camera info, odometry), its storage file cut at 60 %."""
    intr = wall_intrinsics(424, 240)
    rng = np.random.default_rng(3)
    fr = [
        (s, (d.astype(np.int32) + rng.integers(-5, 6, d.shape)).astype(np.uint16)) for s, d in wall_frames(intr, 30, n)
    ]
    poses = enu_odometry(pose_stamps(fr[0][0], fr[-1][0], 100, 0), fr[0][0])
    (tmp_path / "bags").mkdir()
    bag = write_bag(tmp_path / "bags" / storage, fr, intr, poses, storage=storage)
    storage_file = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    storage_file.write_bytes(storage_file.read_bytes()[: storage_file.stat().st_size * 3 // 5])
    return bag


def test_a_cut_ros2_bag_replays_its_salvaged_part(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = cut_ros2_bag(tmp_path, "sqlite3")
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    rc, s, text = replay_summary(["replay", str(bag), "--out", str(tmp_path / "o"), "--no-send"], capsys)
    c = s["counters"]
    assert rc == 0 and s["log_kind"] == "rosbag" and 0 < c["frames_mapped"] < 30 and c["recording_errors"] == 1, c
    assert any("read from its salvaged part, the rest is lost" in n for n in s["notes"]), s["notes"]
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before  # the input is only read
    check_wall(tmp_path / "o")


def test_a_cut_mcap_bag_exits_2_with_the_readers_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Not salvaged: an .mcap cut short has no summary section, which rosbags needs to open it."""
    bag = cut_ros2_bag(tmp_path, "mcap", n=10)
    rc = main(["replay", str(bag), "--out", str(tmp_path / "o"), "--no-send"])
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        rc == 2
        and len(err) == 1
        and err[0].startswith("forkpath replay: error:")
        and "not a readable ROS bag" in err[0]
    )


@pytest.mark.parametrize("case", ["rgb8", "covered", "info_elsewhere"])
def test_every_zero_frame_outcome_exits_non_zero_with_its_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    intr = wall_intrinsics(424, 240)
    fr = wall_frames(intr, 30, 4)
    poses = enu_odometry(pose_stamps(fr[0][0], fr[-1][0], 100, 0.0), fr[0][0])
    (tmp_path / "bags").mkdir()
    raws = None
    if case == "covered":  # lens covered: no valid depth anywhere
        fr = [(s, np.zeros_like(d)) for s, d in fr]
    if case == "rgb8":
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        msgs = [image_msg(ts, s, d, "16UC1") for s, d in fr]
        for m in msgs:
            m.encoding = "rgb8"
        raws = [bytes(ts.serialize_cdr(m, "sensor_msgs/msg/Image")) for m in msgs]
    # info_elsewhere: 424 x 240 images under the camera info of a 640 x 480 mode
    info = intr if case != "info_elsewhere" else wall_intrinsics(640, 480)
    bag = write_bag(tmp_path / "bags" / case, fr, info, poses, raw_images=raws)
    rc, s, text = replay_summary(["replay", str(bag), "--out", str(tmp_path / "o"), "--no-send"], capsys)
    err = [ln for ln in text.splitlines() if ln.startswith("forkpath replay: error:")]
    assert rc == 2 and len(err) == 1, text
    expected = {
        "rgb8": "4 depth images could not be decoded (depth encoding 'rgb8' is not one of 16UC1, mono16, 32FC1)",
        "covered": "4 frames gave the mapper nothing to use (too few valid depth pixels",
        "info_elsewhere": "4 depth images differ in size from their camera info",
    }[case]
    assert expected in err[0], err


def test_the_camera_mounting_comes_from_tf_static(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """realsense-ros' tree: base_link -> camera_link (10 cm ahead) -> camera_depth_optical_frame."""
    q_optical = (0.5, -0.5, 0.5, -0.5)  # (w, x, y, z) of realsense-ros' (x -0.5, y 0.5, z -0.5, w 0.5)
    from common.frames import quat_to_matrix

    assert quat_to_matrix(np.asarray(q_optical)) @ np.array([0.0, 0.0, 1.0]) == pytest.approx([1.0, 0.0, 0.0])
    tree = [
        ("base_link", "camera_link", (0.1, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        ("camera_link", "camera_depth_optical_frame", (0.0, 0.0, 0.0), q_optical),
    ]
    intr = wall_intrinsics(424, 240)
    fr = wall_frames(intr, 30, 8, camera_ahead_m=0.1)
    poses = enu_odometry(pose_stamps(fr[0][0], fr[-1][0], 100, 0.0), fr[0][0])
    (tmp_path / "bags").mkdir()
    with_tree = write_bag(tmp_path / "bags" / "tree", fr, intr, poses, static_tf=tree)
    rc, s, _ = replay_summary(["replay", str(with_tree), "--out", str(tmp_path / "o"), "--no-send"], capsys)
    assert rc == 0 and s["camera_extrinsics_from"] == "/tf_static base_link -> camera_depth_optical_frame"
    check_wall(tmp_path / "o")
    without = write_bag(tmp_path / "bags" / "no_tree", fr, intr, poses)  # the camera taken at the body origin
    rc, s, _ = replay_summary(["replay", str(without), "--out", str(tmp_path / "o2"), "--no-send"], capsys)
    assert rc == 0 and s["camera_extrinsics_from"] == "camera.pitch_rad"
    check_wall(tmp_path / "o2", WALL_NORTH_M - 0.1)
