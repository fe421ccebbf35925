"""`forkpath replay`: a simulated recording (real .db3 + TUM) mapped, written out, and sent over real Zenoh."""

from __future__ import annotations

import hashlib
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.config import TransportConfig
from common.messages import MAP, PROPOSALS, STATUS, Header, LocalMap, Message, Proposals, Status
from common.net import wait_until
from common.transport import Transport

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from onboard_fixtures import free_port, record_corridor  # noqa: E402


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
