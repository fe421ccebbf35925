"""End to end: `forkpath demo` as a user runs it (mock autopilot, simulator, onboard node, ground station as
separate processes; real Zenoh on 127.0.0.1, real MAVSDK over UDP), on a short world."""

import json
import subprocess
import sys

import pytest

from sim.world import save_world
from sim.world_gen import generate_world

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


def short_world(tmp_path, route):
    world = generate_world("corridor_L", seed=4, route=route, width_range_m=(1.8, 2.0), segment_range_m=(5.0, 5.5))
    path = tmp_path / "world.yaml"
    save_world(world, path)
    return path


def run_demo(tmp_path, *extra):
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "common.cli",
            "demo",
            "--world",
            str(short_world(tmp_path, ["left"])),
            "--route",
            "left",
            "--out",
            str(out),
            "--timeout-s",
            "150",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=400,
    )
    report = json.loads((out / "report.json").read_text())
    return proc, report, out


def test_short_flight_completes_without_collision(tmp_path):
    proc, report, out = run_demo(tmp_path)
    assert "forkpath demo: PASS" in proc.stdout, proc.stdout + proc.stderr
    assert proc.returncode == 0
    assert report["mission_completed"] and report["collisions"] == 0
    assert [j["taken"] for j in report["junctions"]] == ["left"]
    assert report["distance_m"] > 4.0
    assert report["latency_ms"]["n"] > 0
    assert (out / "report.png").stat().st_size > 10_000


def test_killed_ground_station_holds_in_offboard_and_resumes(tmp_path):
    proc, report, _ = run_demo(tmp_path, "--kill-groundstation-after-m", "1.5")
    drill = report["groundstation_kill"]
    assert drill["stayed_offboard"], drill
    assert drill["hold_commanded_in_s"] <= 0.5, drill  # 0.3 s heartbeat timeout, then a hold setpoint
    assert drill["held_in_s"] <= 1.2, drill  # and braking from cruise speed to < 0.1 m/s
    assert drill["resumed"], drill
    assert report["mission_completed"], report["failure"]
    assert proc.returncode == 0, proc.stdout


def test_sigterm_stops_every_child_and_still_writes_the_report(tmp_path):
    import os
    import re
    import signal
    import threading
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "common.cli",
            "demo",
            "--world",
            str(short_world(tmp_path, ["left"])),
            "--route",
            "left",
            "--out",
            str(out),
            "--timeout-s",
            "150",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    deadline = time.monotonic() + 120
    while sum("started" in ln for ln in lines) < 4 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    pids = [int(m.group(1)) for ln in list(lines) if (m := re.search(r"started \w+ \(pid (\d+)\)", ln))]
    assert len(pids) == 4, lines
    time.sleep(3.0)  # the nodes are up and talking
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 143

    def gone(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] == "Z"

    assert all(gone(p) for p in pids)
    report = json.loads((out / "report.json").read_text())
    assert report["failure"] == "interrupted" and not report["mission_completed"]


@pytest.mark.timeout(30)
def test_world_file_flies_its_own_route_unless_route_is_given(tmp_path):
    import argparse

    from sim.demo import add_arguments, goal_heading_rad, make_world

    path = tmp_path / "world.yaml"
    save_world(generate_world("corridor_T", seed=2, route=["straight"]), path)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    world, route = make_world(parser.parse_args(["--world", str(path)]))
    assert route == ["straight"] == world.route
    _, route = make_world(parser.parse_args(["--world", str(path), "--route", "left"]))
    assert route == ["left"]
    _, route = make_world(parser.parse_args([]))
    assert route == ["left", "right"]  # the generated maze's default
    # a route without junctions (rooms) is flown with a rough goal heading; one with junctions is not
    assert goal_heading_rad(generate_world("rooms", seed=1)) is not None
    assert goal_heading_rad(world) is None
