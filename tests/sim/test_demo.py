"""End to end: `forkpath demo` as a user runs it (mock autopilot, simulator, onboard node, ground station as
separate processes; real Zenoh with mutual TLS on 127.0.0.1, real MAVSDK over UDP), on a short world."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
import zenoh

from common.config import PilotConfig
from common.messages import COMMAND, PROPOSALS, STATUS, Command, Header, Proposals, Status, encode
from sim.world import save_world
from sim.world_gen import generate_world

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


def short_world(tmp_path, route):
    world = generate_world("corridor_L", seed=4, route=route, width_range_m=(1.8, 2.0), segment_range_m=(5.0, 5.5))
    path = tmp_path / "world.yaml"
    save_world(world, path)
    return path


def demo_argv(tmp_path, out, *extra):
    world = short_world(tmp_path, ["left"])
    return [
        sys.executable,
        "-m",
        "common.cli",
        "demo",
        "--world",
        str(world),
        "--route",
        "left",
        "--out",
        str(out),
        "--timeout-s",
        "150",
        *extra,
    ]


def run_demo(tmp_path, *extra, during=None):
    """Run the demo to its end; `during(pid)` runs while it flies."""
    out = tmp_path / "out"
    proc = subprocess.Popen(
        demo_argv(tmp_path, out, *extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    result: dict = {}
    attack = threading.Thread(target=lambda: result.update(during(proc.pid)), daemon=True) if during else None
    if attack is not None:
        attack.start()
    stdout, stderr = proc.communicate(timeout=400)
    if attack is not None:
        attack.join(30.0)
    report = json.loads((out / "report.json").read_text())
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), report, out, result


def listening_ports(pid: int) -> set[tuple[str, str, int]]:
    """Every TCP port the demo and its nodes listen on, read from the processes as an attacker on the
    machine would (the only one should be the hub's TLS port: the nodes listen nowhere)."""
    ports = set()
    for p in [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]:
        try:
            found = [(c.laddr.ip, c.laddr.port) for c in p.net_connections("tcp") if c.status == psutil.CONN_LISTEN]
            ports |= {(" ".join(p.cmdline()[1:4]), ip, port) for ip, port in found}
        except psutil.NoSuchProcess:
            continue
    return ports


def hostile_peers(pid: int) -> dict:
    """The attack that found the open link: once every node runs, a stock zenoh peer with no certificate on
    every port they opened reads everything it can and forges a land, plans and a heartbeat for 8 s."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(psutil.Process(pid).children()) < 4:
        time.sleep(0.2)
    time.sleep(8.0)  # the nodes are up and the flight has started
    ports = listening_ports(pid)
    read: list[str] = []
    sessions = []
    for _, _, port in sorted(ports):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("connect/timeout_ms", "500")
        conf.insert_json5("connect/exit_on_failure", "false")
        session = zenoh.open(conf)
        session.declare_subscriber("forkpath/**", lambda s: read.append(str(s.key_expr)))
        sessions.append(session)
    own = [COMMAND.key("drone1", s) for s in ("operator", "groundstation")] + [PROPOSALS.key("drone1")]
    own.append(STATUS.key("groundstation"))
    wp = np.zeros((1, 4, 2), np.float32)
    end = time.monotonic() + 8.0
    seq = 2**61
    while time.monotonic() < end:
        seq += 1
        for session in sessions:
            for key in own[:2]:
                session.put(key, encode(Command(Header("drone1", seq, time.time_ns()), "land")))
            plan = Proposals(Header("drone1", seq, time.time_ns()), 1, wp, wp, np.ones(1, np.float32), 0, 1.0, -1.0)
            session.put(own[2], encode(plan))
            session.put(own[3], encode(Status(Header("groundstation", seq, time.time_ns()), "groundstation", "x")))
        time.sleep(0.05)
    for session in sessions:
        session.close()
    return {"tcp_ports": ports, "read": [k for k in read if k not in own]}


def test_short_flight_completes_without_collision_under_attack(tmp_path):
    """Secure by default: the demo flies mutual TLS, and hostile peers on every port it opened read nothing
    and are obeyed in nothing (their forged land would have ended the mission at once)."""
    proc, report, out, attack = run_demo(tmp_path, during=hostile_peers)
    ports = attack.get("tcp_ports")
    assert ports, f"the attack found no port to try: {attack}"
    assert [(who, ip) for who, ip, _ in ports] == [("-m common.cli demo", "127.0.0.1")]  # the nodes listen nowhere
    assert attack["read"] == []
    assert "forkpath demo: PASS" in proc.stdout, proc.stdout + proc.stderr
    assert proc.returncode == 0
    assert report["mission_completed"] and report["collisions"] == 0
    assert [j["taken"] for j in report["junctions"]] == ["left"]
    assert report["distance_m"] > 4.0
    assert report["latency_ms"]["n"] > 0
    stages = report["latency_stages_ms"]  # where the latency goes: every stage, medians no larger than p95s
    assert len(stages) == 9 and all(0 <= s["median"] <= s["p95"] for k, s in stages.items() if k != "groundstation")
    assert (out / "report.png").stat().st_size > 10_000
    assert report["link"] == "mtls"
    assert report["pilot_counters"].get("command_land", 0) == 1  # the operator's own, at the end of the route


def test_killed_ground_station_holds_in_offboard_and_resumes(tmp_path):
    proc, report, _, _ = run_demo(tmp_path, "--kill-groundstation-after-m", "1.5")
    drill = report["groundstation_kill"]
    assert drill["stayed_offboard"], drill
    assert drill["hold_commanded_in_s"] <= 0.5, drill  # 0.3 s heartbeat timeout, then a hold setpoint
    # then the hold brakes along the plan at max_accel (a dead stop overshoots): from at most cruise speed
    pilot = PilotConfig()
    assert drill["held_in_s"] <= drill["hold_commanded_in_s"] + pilot.max_speed_m_s / pilot.max_accel_m_s2, drill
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
        demo_argv(tmp_path, out),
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


def test_worlds_without_junctions_are_flown_by_a_goal_direction_the_operator_points_again_as_the_drone_goes():
    import math

    from sim.demo import goal_heading_rad, repointed_heading_rad

    # halls, clutter and dead ends say "straight" but have no junction: they get the goal's direction too
    for kind in ("hall_pillars", "clutter", "dead_end"):
        world = generate_world(kind, seed=0)
        assert world.route == ["straight"] and not world.junctions
        assert goal_heading_rad(world) is not None
    goal = np.array([10.0, 0.0])
    assert repointed_heading_rad(0.0, np.array([0.0, 0.0]), goal) is None  # still the same way
    # past a wall's corner 3 m to the east: the operator points north-west, back at the goal
    assert repointed_heading_rad(0.0, np.array([5.0, 3.0]), goal) == pytest.approx(math.atan2(-3.0, 5.0))
    assert repointed_heading_rad(0.0, np.array([9.5, 0.6]), goal) is None  # at the goal: not pointed again


def test_every_node_gets_the_demos_config_file_before_its_own_settings(tmp_path):
    from sim.demo import Demo

    world = generate_world("corridor_L", seed=1)
    demo = Demo(tmp_path, world, [], 1, 2, ["pilot.max_speed_m_s=1.0"], 10.0, config_file="/x/c.toml")
    args = demo.common_args()
    assert args[:2] == ["--config", "/x/c.toml"]
    assert args[-2:] == ["--set", "pilot.max_speed_m_s=1.0"]  # a --set still wins over the file
    assert "--config" not in Demo(tmp_path, world, [], 1, 2, [], 10.0).common_args()
