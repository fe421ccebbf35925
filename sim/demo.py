"""`forkpath demo`: a simulated indoor flight through a seeded world with junctions, then a report.

Starts, as separate processes on this machine, the mock autopilot, the simulator (world, depth
camera, VIO), the onboard node (mapper + pilot over real MAVSDK) and the ground station (TPNet +
TSNet with the shipped weights), all talking real Zenoh on 127.0.0.1 (this process is the peer they
connect to: no router) and real MAVLink over UDP. It then acts as the operator: sends the route and
takeoff, watches the true vehicle state, sends land at the end of the route, and writes
`report.json` and `report.png` to the output folder. Exit status: 0 for a completed mission without
collision, 1 otherwise, 2 for a setup error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import add_config_arguments, config_from_args
from common.config import TransportConfig
from common.messages import Command, Header, Proposals, Status, VehicleState
from common.transport import Transport
from sim.flight_report import FlightLog, junction_decisions, mission_goal_ne, score_flight, write_picture
from sim.world import World, save_world
from sim.world_gen import generate_world

log = logging.getLogger("forkpath.demo")


# A half-size depth stream at 15 Hz keeps all four nodes within two CPU cores; --set overrides these.
DEMO_DEFAULTS = ["camera.width_px=424", "camera.height_px=240", "camera.fps=15"]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path


@dataclass
class Demo:
    out: Path
    world: World
    route: list[str]
    zenoh_port: int
    mavlink_port: int
    overrides: list[str]
    timeout_s: float
    children: list[Child] = field(default_factory=list)

    def common_args(self) -> list[str]:
        args = ["--set", f'transport.connect=["tcp/127.0.0.1:{self.zenoh_port}"]']
        for o in DEMO_DEFAULTS:
            args += ["--set", o]
        for o in self.overrides:
            args += ["--set", o]
        return args

    def start(self, name: str, argv: list[str]) -> Child:
        log_path = self.out / f"{name}.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        fh = open(log_path, "wb")  # noqa: SIM115 - the child owns it until it exits
        proc = subprocess.Popen([sys.executable, "-m", "common.cli", *argv, *self.common_args()],
                                stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        child = Child(name, proc, log_path)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, proc.pid, log_path)
        return child

    def stop_all(self) -> None:
        """SIGTERM every child by its own PID, then SIGKILL what is left after 5 s."""
        for c in self.children:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for c in self.children:
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()

    def dead_child(self) -> Child | None:
        return next((c for c in self.children if c.proc.poll() is not None), None)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--seed", type=int, default=3, help="world seed")
    parser.add_argument("--route", default="left,right", help="junction choices the operator asks for")
    parser.add_argument("--world", default="", help="fly this world file (YAML/JSON) instead of a generated one")
    parser.add_argument("--out", default="out/demo", help="output folder for logs and the flight report")
    parser.add_argument("--timeout-s", type=float, default=150.0, help="give up on the mission after this long")
    parser.add_argument("--collision-radius-m", type=float, default=0.15,
                        help="the airframe's physical radius: closer to a wall than this is a collision")


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from groundstation.node import parse_route

    route = parse_route(args.route)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.world:
        from sim.world import load_world

        world = load_world(args.world)
        route = route or list(world.route)
    else:
        world = generate_world("maze", seed=args.seed, route=route, width_range_m=(1.6, 2.4), segment_range_m=(4.0, 5.0))
    world_path = out / "world.yaml"
    save_world(world, world_path)
    demo = Demo(out, world, route, free_port(), free_port(socket.SOCK_DGRAM), list(args.overrides), args.timeout_s)
    flight = FlightLog()
    hub = Transport(TransportConfig(listen=[f"tcp/127.0.0.1:{demo.zenoh_port}"], drone_id=cfg.transport.drone_id))
    drone = cfg.transport.drone_id
    hub.subscribe("sim/state", lambda m: flight.on_state(m) if isinstance(m, VehicleState) else None)
    hub.subscribe("proposals", lambda m: flight.on_proposals(m) if isinstance(m, Proposals) else None)
    statuses: dict[str, Status] = {}
    hub.subscribe("status", lambda m: statuses.__setitem__(m.node, m) if isinstance(m, Status) else None, drone_id="*")
    summary_path = out / "onboard-summary.json"
    ok = False
    reason = ""
    t_start = time.monotonic()
    try:
        start = world.start
        demo.start("autopilot", ["autopilot", "--onboard-port", str(demo.mavlink_port), "--north-m", str(start.north_m),
                                 "--east-m", str(start.east_m), "--yaw-deg", f"{math.degrees(start.yaw_rad):.3f}"])
        demo.start("sim", ["sim", "run", "--world", str(world_path)])
        demo.start("groundstation", ["groundstation", "--route", ",".join(route)])
        demo.start("onboard", ["onboard", "--depth", "sim", "--pose", "sim", "--fly", "--summary", str(summary_path),
                               "--set", f"pilot.mavsdk_url=udpin://127.0.0.1:{demo.mavlink_port}"])
        ok, reason = operate(demo, hub, drone, flight, statuses)
    except KeyboardInterrupt:
        reason = "interrupted"
    finally:
        demo.stop_all()
        hub.close()
    onboard_summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    report = score_flight(world, flight, args.collision_radius_m, cfg.map.flight_height_m)
    report["junctions"] = junction_decisions(world, flight)
    report["mission_completed"] = ok
    report["failure"] = reason
    report["wall_time_s"] = round(time.monotonic() - t_start, 1)
    lat = onboard_summary.get("latencies_ms", [])
    report["latency_ms"] = ({"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)), "n": len(lat)}
                            if lat else {})
    report["pilot_counters"] = onboard_summary.get("counters", {})
    report["route_asked"] = route
    (out / "report.json").write_text(json.dumps(report, indent=2))
    write_picture(world, flight, out / "report.png", cfg.map.flight_height_m)
    decisions_ok = all(j["taken"] == j["asked"] for j in report["junctions"])
    passed = ok and report["collisions"] == 0 and decisions_ok
    print(f"forkpath demo: {'PASS' if passed else 'FAIL'}"
          f"{' (' + reason + ')' if reason else ''}: distance {report['distance_m']:.1f} m, mean speed "
          f"{report['mean_speed_m_s']:.2f} m/s, min clearance {report['min_clearance_m']:.2f} m, "
          f"collisions {report['collisions']}, junctions {[j['taken'] for j in report['junctions']]} "
          f"asked {route}, latency p95 {report['latency_ms'].get('p95', float('nan')):.0f} ms, "
          f"{report['wall_time_s']:.0f} s. Report: {out / 'report.json'}, {out / 'report.png'}")
    return 0 if passed else 1


def operate(demo: Demo, hub: Transport, drone: str, flight: FlightLog, statuses: dict[str, Status]) -> tuple[bool, str]:
    """The operator's part: wait for the nodes, send route and takeoff, land at the end of the route."""
    deadline = time.monotonic() + demo.timeout_s

    def command(kind: str, route: list[str] | None = None) -> None:
        hub.publish("command", Command(Header(drone, int(time.time()), time.time_ns()), kind, route or []))

    def wait(pred: Any, what: str, until: float) -> str:
        while time.monotonic() < until:
            dead = demo.dead_child()
            if dead is not None:
                return f"{dead.name} exited with {dead.proc.returncode} (see {dead.log_path})"
            if pred():
                return ""
            time.sleep(0.1)
        return f"timed out waiting for {what}"

    err = wait(lambda: statuses.get("pilot") is not None and statuses["pilot"].state == "ready", "the pilot to be ready",
               time.monotonic() + 60.0)
    if err:
        return False, err
    command("route", demo.route)
    command("takeoff")
    goal = mission_goal_ne(demo.world)
    err = wait(lambda: flight.distance_to(goal) < 0.5, "the end of the route", deadline)
    if err:
        command("land")
        wait(lambda: statuses.get("pilot") is not None and statuses["pilot"].state == "landed", "landing",
             time.monotonic() + 30.0)
        return False, err
    command("land")
    err = wait(lambda: statuses.get("pilot") is not None and statuses["pilot"].state == "landed", "landing",
               time.monotonic() + 40.0)
    return (not err), err
