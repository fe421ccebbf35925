"""`forkpath onboard` mapping part: recorded or simulated depth + poses -> maps and status over real Zenoh."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.config import Config
from common.frames import PoseNED
from common.messages import (
    MAP,
    SIM_DEPTH,
    SIM_STATE,
    STATUS,
    DepthFrame,
    Header,
    LocalMap,
    M,
    Status,
    Topic,
    VehicleState,
)
from common.net import wait_until
from common.transport import Transport
from onboard.depth_sources import PlaybackDepthSource, ZenohDepthSource
from onboard.node import OnboardNode
from onboard.pose_sources import TumPoseSource, ZenohPoseSource

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sibling helper module, by path
from onboard_fixtures import INTR, loopback_pair, record_corridor  # noqa: E402


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "corridor"
    record_corridor(out, duration_s=0.7, fps=15)
    return out


def collect(t: Transport, topic: Topic[M]) -> list[M]:
    got: list[M] = []
    t.subscribe(topic, got.append)
    return got


def test_recording_through_the_node_to_a_subscriber(log_dir: Path) -> None:
    cfg = Config()
    cfg.map.publish_hz = 1000.0  # one map per frame, so the count below is exact
    frames = int(json.loads((log_dir / "meta.json").read_text())["frames"])
    with loopback_pair() as (a, b, _):
        maps = collect(b, MAP)
        statuses = collect(b, STATUS)
        probe = iter(range(1, 10**6))
        # wait until a's publications reach b before the node starts (routes are asynchronous)
        assert wait_until(
            lambda: (a.publish(STATUS, Status(Header("drone1", next(probe), 0), "probe", "x")), len(statuses) > 0)[1]
        )
        node = OnboardNode(cfg, a, PlaybackDepthSource(log_dir / "depth.db3"), TumPoseSource(log_dir / "vio.tum"))
        # the pilot (a listener) has each map before it goes out: a ground station's answer never finds it unknown
        unpublished_when_heard = []
        node.map_listeners.append(
            lambda m: unpublished_when_heard.append(node.counters["maps_published"] < m.header.seq)
        )
        node.start()
        try:
            assert node.wait(60.0) and node.state == "depth_finished"
            assert wait_until(
                lambda: len(maps) == frames and any(isinstance(s, Status) and s.node == "onboard" for s in statuses),
                10.0,
            )
        finally:
            node.stop()
    assert node.counters["frames_mapped"] == frames and node.counters["maps_published"] == frames
    assert len(unpublished_when_heard) == frames and all(unpublished_when_heard)
    assert [m.header.seq for m in maps] == list(range(1, frames + 1))
    last = maps[-1]
    assert isinstance(last, LocalMap) and last.grid[0].sum() > 20 and last.grid[3].sum() > 5
    assert last.header.stamp_ns > 1_000_000_000  # the depth frame's stamp, not the wall clock
    # every map is timed, its frame's stages in order, stamped with the map's own stamp
    assert list(node.map_timings) == [m.header.seq for m in maps]
    for m in maps:
        t = node.map_timings[m.header.seq]
        assert t.stamp_ns == m.header.stamp_ns and t.read_ns <= t.posed_ns <= t.mapped_ns <= t.published_ns
    status = node.status()
    assert status.state == "depth_finished" and status.counters["frames_read"] == frames


class SimFeed:
    """Plays the simulator: true state on sim/state at ~100 Hz, wall frames on sim/depth at ~30 Hz."""

    def __init__(self, t: Transport, bad_every: int = 0) -> None:
        self.t = t
        self.bad_every = bad_every
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        k = 0
        seq = 0
        while not self.stop.is_set():
            now = time.time_ns()
            pose = PoseNED.from_yaw(0.0, 0.0, -1.0, 0.0)  # hovering: the wall stays in one place
            self.t.publish(
                SIM_STATE, VehicleState(Header("drone1", k, now), pose.position, np.zeros(3), np.asarray(pose.q_wxyz))
            )
            if k % 3 == 0:
                seq += 1
                depth = np.full((INTR.height_px, INTR.width_px), 2020, np.uint16)
                stamp = now - 5_000_000
                if self.bad_every and seq % self.bad_every == 0:
                    depth = np.zeros((240, 424), np.uint16) if seq % (2 * self.bad_every) else np.zeros_like(depth)
                if self.bad_every and seq % (self.bad_every + 2) == 0:
                    stamp = now - 500_000_000  # half a second in the past: out of order
                self.t.publish(
                    SIM_DEPTH,
                    DepthFrame(
                        Header("drone1", seq, stamp), depth, INTR.fx_px, INTR.fy_px, INTR.cx_px, INTR.cy_px, 0.001
                    ),
                )
                self.sent += 1
            k += 1
            time.sleep(0.01)


def test_simulator_sources_over_zenoh_with_bad_frames() -> None:
    cfg = Config()
    with loopback_pair() as (a, b, _):
        maps = collect(a, MAP)
        # every 3rd frame bad (all zeros, alternately at another size), every 5th out of order
        feed = SimFeed(a, bad_every=3)
        feed.thread.start()
        node = OnboardNode(cfg, b, ZenohDepthSource(b), ZenohPoseSource(b, SIM_STATE))
        node.start()
        try:
            assert wait_until(
                lambda: (
                    len(maps) >= 5 and node.counters["frames_empty"] >= 2 and node.counters["frames_backwards"] >= 1
                ),
                30.0,
            ), dict(node.counters)
        finally:
            feed.stop.set()
            feed.thread.join()
            node.stop()
    c = node.counters
    # a frame of another size carries its own intrinsics: refused for its zeros, never for its size
    assert c["frames_mapped"] > 0 and c["frames_rejected"] == 0 and c["frames_wrong_size"] == 0
    m = maps[-1]
    assert isinstance(m, LocalMap)
    # the wall 2.02 m ahead is in every good frame: row 23 of the window (forward 2.0-2.05 m), marked
    # out to hit_max_range_m (2.5 m): +-1.47 m sideways, ~59 cells
    assert 50 <= m.grid[0, 23].sum() <= 62 and m.grid[0].sum() == m.grid[0, 23].sum()
    assert node.status().state in ("mapping", "waiting_for_depth", "waiting_for_pose")


def test_cli_replays_a_log_and_writes_a_summary(log_dir: Path, tmp_path: Path) -> None:
    summary = tmp_path / "onboard.json"
    rc = main(
        [
            "onboard",
            "--depth",
            "playback",
            "--log",
            str(log_dir / "depth.db3"),
            "--pose",
            "tum",
            "--tum",
            str(log_dir / "vio.tum"),
            "--duration-s",
            "60",
            "--summary",
            str(summary),
        ]
    )
    assert rc == 0
    data = json.loads(summary.read_text())
    frames = int(json.loads((log_dir / "meta.json").read_text())["frames"])
    counters = data["mapping_counters"] if "mapping_counters" in data else data["counters"]
    assert data["state"] == "depth_finished" and counters["frames_mapped"] == frames
    assert counters["maps_published"] >= 1 and counters["maps_published"] <= frames  # throttled to map.publish_hz


def test_cli_bad_source_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["onboard", "--depth", "playback", "--pose", "sim"]) == 2
    assert "needs --log" in capsys.readouterr().err
    assert main(["onboard", "--depth", "sim", "--pose", "tum", "--tum", str(tmp_path / "none.tum")]) == 2
    assert "not found" in capsys.readouterr().err


def test_a_flight_that_cannot_be_flown_exits_1_with_its_reason_in_the_summary(
    log_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No flight controller answers: the node ends, exit 1 (not 0), and the summary says why."""
    from onboard.flight import Flight
    from onboard.mavsdk_link import MavsdkLinkError

    async def no_autopilot(self: Flight, stop: object) -> dict:
        raise MavsdkLinkError("autopilot on udpin://127.0.0.1:1 not ready (local position / armable) in 30 s")

    monkeypatch.setattr(Flight, "fly", no_autopilot)
    summary = tmp_path / "onboard.json"
    argv = ["onboard", "--depth", "playback", "--log", str(log_dir / "depth.db3"), "--pose", "tum"]
    argv += ["--tum", str(log_dir / "vio.tum"), "--fly", "--duration-s", "60", "--summary", str(summary)]
    assert main(argv) == 1
    assert "not ready" in json.loads(summary.read_text())["error"]
