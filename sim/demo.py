"""`forkpath demo`: a simulated indoor flight through a seeded world with junctions, then a report.

Starts, as separate processes on this machine, the mock autopilot, the simulator (world, depth
camera, VIO), the onboard node (mapper + pilot over real MAVSDK) and the ground station (TPNet +
TSNet with the shipped weights), all talking real Zenoh on 127.0.0.1 (this process is the one peer
that listens, the operator; the nodes are its clients and listen nowhere) and real MAVLink over UDP.
The link is the secure one a drone flies over Wi-Fi: certificates made with `forkpath keys init` in
`<out>/keys` (kept for the next run), mutual TLS, and access control on this peer (common.transport);
`--set transport.security=none` flies plain TCP on loopback instead. It then acts as the operator: sends the route and
takeoff, watches the true vehicle state, sends land at the end of the route, and writes
`report.json` and `report.png` to the output folder. Exit status: 0 for a completed mission without
collision, 1 otherwise, 2 for a setup error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.cli import add_config_arguments, config_from_args, parse_route
from common.config import TransportConfig
from common.messages import (
    COMMAND,
    PROPOSALS,
    SIM_STATE,
    STATUS,
    Command,
    CommandKind,
    Header,
    RouteChoice,
    SeqCounter,
    Status,
)
from common.net import free_port
from common.processes import Child, start_node, stop_nodes
from common.transport import Transport
from sim.flight_report import (
    FlightLog,
    goal_gate,
    junction_decisions,
    mission_goal_ne,
    route_length_m,
    score_flight,
    write_picture,
)
from sim.world import World, save_world
from sim.world_gen import generate_world

log = logging.getLogger("forkpath.demo")


# A half-size depth stream at 15 Hz keeps all four nodes within two CPU cores; --set overrides these.
# The simulated camera renders slower than its 15 Hz on a loaded machine, so the demo's preflight asks
# for 5 fps (a real camera: preflight.camera_min_fps, 10).
DEMO_DEFAULTS = [
    "camera.width_px=424",
    "camera.height_px=240",
    "camera.fps=15",
    "preflight.wait_s=2.0",
    "preflight.camera_min_fps=5",
]
# The indoor PX4 set-up (docs/real-drone.md): no GPS, EKF2 fuses the forwarded VIO, geofence set. The
# autopilot's position then comes only from the sim's VIO, through the onboard node, MAVSDK Mocap and
# its EKF2 emulation; the pilot's preflight checks these and passes (it is required in the demo too).
INDOOR_PARAMS = [
    "EKF2_GPS_CTRL=0",
    "EKF2_EV_CTRL=15",
    "EKF2_HGT_REF=3",
    "EKF2_EV_DELAY=0",
    "COM_ARM_WO_GPS=1",
    "COM_OF_LOSS_T=0.5",
    "COM_OBL_RC_ACT=4",
    "GF_ACTION=5",
    "GF_MAX_HOR_DIST=100",
    "GF_MAX_VER_DIST=5",
]


@dataclass
class Demo:
    out: Path
    world: World
    route: list[RouteChoice]
    zenoh_port: int
    mavlink_port: int
    overrides: list[str]
    timeout_s: float
    keys_dir: str = ""  # empty: plain TCP on loopback
    children: list[Child] = field(default_factory=list)
    groundstation_netns: str = ""
    groundstation_link: str = ""
    config_file: str = ""  # the demo's --config, for every node (its --set values come after it)

    def endpoint(self) -> str:
        return f"{'tls' if self.keys_dir else 'tcp'}/127.0.0.1:{self.zenoh_port}"

    def common_args(self, connect: Sequence[str] | None = None) -> list[str]:
        """Every node's --set values: it connects to the demo's hub (or to `connect`) and listens nowhere."""
        connect = [self.endpoint()] if connect is None else connect
        args = ["--config", self.config_file] if self.config_file else []
        args += ["--set", f"transport.connect={json.dumps(list(connect))}"]
        args += ["--set", "transport.listen=[]"]
        if self.keys_dir:
            args += ["--set", f"transport.keys_dir={self.keys_dir}", "--set", "transport.security=mtls"]
        if self.groundstation_link:  # processes in other namespaces still share /dev/shm: keep payloads on the link
            args += ["--set", "transport.shared_memory=false"]
        for o in DEMO_DEFAULTS:
            args += ["--set", o]
        for o in self.overrides:
            args += ["--set", o]
        return args

    def start(
        self,
        name: str,
        argv: list[str],
        netns: str | None = None,
        connect: Sequence[str] | None = None,
    ) -> Child:
        child = start_node(name, [*argv, *self.common_args(connect)], self.out / f"{name}.log", netns)
        self.children.append(child)
        log.info("started %s (pid %d), log %s", name, child.proc.pid, child.log_path)
        return child

    def stop_all(self) -> None:
        stop_nodes(self.children)

    def dead_child(self) -> Child | None:
        return next((c for c in self.children if c.proc.poll() is not None), None)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--seed", type=int, default=3, help="world seed")
    parser.add_argument(
        "--route",
        default=None,
        help="junction choices the operator asks for (default: the world file's own route; left,right for the "
        "generated maze)",
    )
    parser.add_argument("--world", default="", help="fly this world file (YAML/JSON) instead of a generated one")
    parser.add_argument("--out", default="out/demo", help="output folder for logs and the flight report")
    parser.add_argument("--timeout-s", type=float, default=150.0, help="give up on the mission after this long")
    parser.add_argument(
        "--collision-radius-m",
        type=float,
        default=0.15,
        help="the airframe's physical radius: closer to a wall than this is a collision",
    )
    parser.add_argument(
        "--groundstation-netns", default="", help="link tests: run the ground station in this network namespace"
    )
    parser.add_argument(
        "--groundstation-link",
        default="",
        metavar="ENDPOINT",
        help="link tests: the demo's hub also listens on this Zenoh endpoint (e.g. tls/10.0.0.1:7447, mutual TLS with "
        "the demo's keys); the ground station connects to it and to nothing else, shared memory off "
        "(tests/sim/test_link_faults.py)",
    )
    parser.add_argument(
        "--kill-groundstation-after-m",
        type=float,
        default=0.0,
        help="failure drill: SIGKILL the ground station once the drone has flown this far, "
        "check that the drone holds in offboard, restart it and check that the flight resumes",
    )


def make_world(args: argparse.Namespace) -> tuple[World, list[RouteChoice]]:
    """The world to fly and its route: a world file flies its own route unless --route names one."""
    route = parse_route(args.route) if args.route is not None else None
    if args.world:
        from sim.world import load_world

        world = load_world(args.world)
        return world, route if route is not None else parse_route(",".join(world.route))
    route = route if route is not None else ["left", "right"]
    world = generate_world("maze", seed=args.seed, route=route, width_range_m=(1.6, 2.4), segment_range_m=(5.5, 6.5))
    return world, route


@dataclass(frozen=True)
class FlightOptions:
    """How one flight is flown and judged (the demo's flags; the flight benchmark sets them per world)."""

    overrides: tuple[str, ...] = ()  # --set values for every node
    timeout_s: float = 150.0
    collision_radius_m: float = 0.15
    kill_groundstation_after_m: float = 0.0
    drone_id: str = "drone1"
    flight_height_m: float = 1.0
    security: str = "auto"  # transport.security: "none" flies plain TCP on loopback, anything else mutual TLS
    groundstation_netns: str = ""  # link drills: run the ground station in this network namespace ...
    groundstation_link: str = ""  # ... reaching the drone's side only over this endpoint (sim.link_faults)
    config_file: str = ""  # --config for every node


def goal_heading_rad(world: World) -> float | None:
    """The operator's rough goal direction for a world without junctions (rooms, halls, clutter, a dead end,
    cuts of real maps): the bearing from the start to the end of the route; None where junction choices lead."""
    if world.junctions or len(world.centerline_ne) < 2:
        return None
    d = mission_goal_ne(world) - np.array([world.start.north_m, world.start.east_m])
    return math.atan2(float(d[1]), float(d[0])) if float(np.linalg.norm(d)) > 1e-6 else None


def fly_world(world: World, route: list[RouteChoice], out: Path, opts: FlightOptions) -> dict[str, Any]:
    """Fly `world` along `route` with the four nodes as child processes; write and return the report.

    Ctrl-C / SIGTERM stops the children and still writes the report, then is raised again."""
    out.mkdir(parents=True, exist_ok=True)
    world_path = out / "world.yaml"
    save_world(world, world_path)
    out.mkdir(parents=True, exist_ok=True)
    keys_dir = "" if opts.security == "none" else demo_keys(out / "keys", opts.drone_id)
    demo = Demo(
        out, world, route, free_port(), free_port(socket.SOCK_DGRAM), list(opts.overrides), opts.timeout_s, keys_dir
    )
    demo.groundstation_netns, demo.groundstation_link = opts.groundstation_netns, opts.groundstation_link
    demo.config_file = str(Path(opts.config_file).resolve()) if opts.config_file else ""
    flight = FlightLog(gate=goal_gate(world, opts.flight_height_m))
    hub = Transport(
        TransportConfig(
            listen=[demo.endpoint()] + ([opts.groundstation_link] if opts.groundstation_link else []),
            drone_id=opts.drone_id,
            keys_dir=keys_dir,
            security="mtls" if keys_dir else "none",
        ),
        role="operator",
    )
    hub.subscribe(SIM_STATE, flight.on_state)
    hub.subscribe(PROPOSALS, flight.on_proposals)
    statuses: dict[str, Status] = {}
    hub.subscribe(STATUS, lambda m: statuses.__setitem__(m.node, m))
    hub.subscribe(STATUS, lambda m: statuses.__setitem__(m.node, m), drone_id="groundstation")
    summary_path = out / "onboard-summary.json"
    op = Operator(demo, hub, opts.drone_id, flight, statuses, opts.kill_groundstation_after_m)
    # a world without junctions (rooms, halls, a dead end) is flown towards its goal's rough direction, whether or
    # not the route says "straight"
    op.heading_rad = goal_heading_rad(world)
    t_start = time.monotonic()
    interrupted: KeyboardInterrupt | None = None
    handlers: dict[signal.Signals, Any] = {}
    try:
        start = world.start
        demo.start(
            "autopilot",
            [
                "autopilot",
                "--onboard-port",
                str(demo.mavlink_port),
                "--north-m",
                str(start.north_m),
                "--east-m",
                str(start.east_m),
                "--yaw-deg",
                f"{math.degrees(start.yaw_rad):.3f}",
                *[arg for p in INDOOR_PARAMS for arg in ("--param", p)],
            ],
        )
        demo.start("sim", ["sim", "run", "--world", str(world_path)])
        op.start_groundstation(route)
        demo.start(
            "onboard",
            [
                "onboard",
                "--depth",
                "sim",
                "--pose",
                "mavsdk",
                "--vio",
                "zenoh",
                "--fly",
                "--summary",
                str(summary_path),
                "--set",
                f"pilot.mavsdk_url=udpin://127.0.0.1:{demo.mavlink_port}",
            ],
        )
        op.fly()
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (common.cli.Terminated)
        op.failure = "interrupted"
        interrupted = exc
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal must not cut the cleanup and report short
            handlers[sig] = signal.signal(sig, signal.SIG_IGN)
    finally:
        demo.stop_all()
        hub.close()
    report = make_report(world, flight, op, summary_path, opts.collision_radius_m, opts.flight_height_m)
    report["world"] = {"name": world.name, "kind": world.kind, "seed": world.seed}
    report["route_length_m"] = round(route_length_m(world), 2)
    report["wall_time_s"] = round(time.monotonic() - t_start, 1)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    write_picture(world, flight, out / "report.png", opts.flight_height_m)
    flight.save(out / "track.npz")
    if interrupted is not None:
        print(summary_line(report, out))
        for sig, handler in handlers.items():  # the caller (a benchmark worker) must still be stoppable
            signal.signal(sig, handler)
        raise interrupted  # exit 130 / 143, after the children are stopped and the report is written
    return report


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    world, route = make_world(args)
    opts = FlightOptions(
        tuple(args.overrides),
        args.timeout_s,
        args.collision_radius_m,
        args.kill_groundstation_after_m,
        cfg.transport.drone_id,
        cfg.map.flight_height_m,
        cfg.transport.security,
        args.groundstation_netns,
        args.groundstation_link,
        args.config or "",
    )
    out = Path(args.out)
    report = fly_world(world, route, out, opts)
    print(summary_line(report, out))
    return 0 if report["passed"] else 1


def demo_keys(keys_dir: Path, drone_id: str) -> str:
    """The demo's certificates: made once in keys_dir, reused by later runs (keys are never overwritten)."""
    if not (keys_dir / "ca.key").exists():
        keys.init(keys_dir, (drone_id, *keys.ROLES))
    elif not (keys_dir / f"{drone_id}.pem").exists():
        keys.add(keys_dir, drone_id)
    return str(keys_dir)


def make_report(
    world: World, flight: FlightLog, op: Operator, summary_path: Path, collision_radius_m: float, height_m: float
) -> dict[str, Any]:
    onboard = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    report = score_flight(world, flight, collision_radius_m, height_m)
    report["junctions"] = junction_decisions(world, flight, height_m)
    report["route_asked"] = op.demo.route
    report["mission_completed"] = not op.failure
    report["failure"] = op.failure
    lat = onboard.get("latencies_ms", [])
    report["latency_ms"] = (
        {"median": round(float(np.median(lat)), 1), "p95": round(float(np.percentile(lat, 95)), 1), "n": len(lat)}
        if lat
        else {}
    )
    # where the latency goes (onboard.flight.LATENCY_STAGES: median and p95 of each stage, ms)
    report["latency_stages_ms"] = onboard.get("latency_stages_ms", {})
    report["pilot_counters"] = onboard.get("counters", {})
    report["link"] = op.hub.security
    if op.drill:
        report["groundstation_kill"] = op.drill
    decisions_ok = all(j["taken"] == j["asked"] for j in report["junctions"])
    drill_ok = not op.drill or (
        op.drill.get("hold_commanded_in_s", 99) <= 0.5 and op.drill.get("stayed_offboard") and op.drill.get("resumed")
    )
    report["passed"] = bool(not op.failure and report["collisions"] == 0 and decisions_ok and drill_ok)
    return report


def summary_line(report: dict[str, Any], out: Path) -> str:
    lat = report["latency_ms"]
    return (
        f"forkpath demo: {'PASS' if report['passed'] else 'FAIL'}"
        f"{' (' + report['failure'] + ')' if report['failure'] else ''}: distance {report['distance_m']:.1f} m, "
        f"mean speed {report['mean_speed_m_s']:.2f} m/s, min clearance {report['min_clearance_m']:.2f} m, "
        f"collisions {report['collisions']}, junctions taken {[j['taken'] for j in report['junctions']]} "
        f"asked {report['route_asked']}, latency median {lat.get('median', float('nan')):.0f} ms "
        f"p95 {lat.get('p95', float('nan')):.0f} ms, {report['wall_time_s']:.0f} s. "
        f"Report: {out / 'report.json'}, {out / 'report.png'}"
    )


HEADING_PERIOD_S = 2.0
HEADING_CHANGE_RAD = math.radians(20.0)
HEADING_NEAR_M = 1.0  # nearer the goal than this the bearing swings with every step: it is not pointed again


def repointed_heading_rad(heading_rad: float, here_ne: np.ndarray, goal_ne: np.ndarray) -> float | None:
    """The operator's new rough direction from `here` to the goal, or None to keep `heading_rad` (it differs by
    less than HEADING_CHANGE_RAD, or the drone is within HEADING_NEAR_M of the goal)."""
    d = np.asarray(goal_ne, dtype=np.float64) - np.asarray(here_ne, dtype=np.float64)
    if float(np.linalg.norm(d)) < HEADING_NEAR_M:
        return None
    bearing = math.atan2(float(d[1]), float(d[0]))
    return bearing if abs(math.remainder(bearing - heading_rad, 2 * math.pi)) > HEADING_CHANGE_RAD else None


class Operator:
    """The operator's part: send route and takeoff, land at the end of the route (and the failure drill)."""

    def __init__(
        self,
        demo: Demo,
        hub: Transport,
        drone: str,
        flight: FlightLog,
        statuses: dict[str, Status],
        kill_after_m: float,
    ) -> None:
        self.demo = demo
        self.hub = hub
        self.drone = drone
        self.flight = flight
        self.statuses = statuses
        self.kill_after_m = kill_after_m
        self.failure = ""
        self.drill: dict[str, Any] = {}
        self.groundstation: Child | None = None
        self.seqs = SeqCounter()
        self.heading_rad: float | None = None  # rough goal direction for a route without junction choices
        self._next_heading_s = 0.0

    def start_groundstation(self, route: Sequence[str]) -> None:
        argv = ["groundstation", "--route", ",".join(route)]
        if self.heading_rad is not None:
            argv += ["--heading-deg", f"{math.degrees(self.heading_rad):.2f}"]
            argv += ["--goal-distance-m", f"{self.goal_distance_m():.2f}"]
        link = self.demo.groundstation_link  # link drills: its only path to the drone is the link under test
        self.groundstation = self.demo.start(
            "groundstation", argv, self.demo.groundstation_netns or None, connect=[link] if link else None
        )

    def command(
        self,
        kind: CommandKind,
        route: list[RouteChoice] | None = None,
        heading_rad: float = 0.0,
        distance_m: float = 0.0,
    ) -> None:
        header = Header(self.drone, self.seqs.next(), time.time_ns())
        self.hub.publish(COMMAND, Command(header, kind, route or [], heading_rad, distance_m))

    def goal_distance_m(self) -> float:
        """How far the goal is from the drone, as the operator watching it on a floor plan sees it."""
        here = self.flight.track()
        start = self.demo.world.start
        at = here[-1, :2] if len(here) else np.array([start.north_m, start.east_m])
        return float(np.linalg.norm(mission_goal_ne(self.demo.world) - at))

    def reached_end(self) -> bool:
        self.point_at_goal()
        return self.flight.reached_gate

    def point_at_goal(self) -> None:
        """A world flown by its goal's rough direction: every HEADING_PERIOD_S the operator points again from
        where the drone is now (as one watching it on a floor plan would), when that has turned by more than
        HEADING_CHANGE_RAD. The drone still finds its own way (doors, round furniture); only the direction is
        given."""
        if self.heading_rad is None or time.monotonic() < self._next_heading_s:
            return
        self._next_heading_s = time.monotonic() + HEADING_PERIOD_S
        here = self.flight.track()
        if not len(here):
            return
        bearing = repointed_heading_rad(self.heading_rad, here[-1, :2], mission_goal_ne(self.demo.world))
        if bearing is not None:
            self.heading_rad = bearing
            self.command("heading", heading_rad=bearing, distance_m=self.goal_distance_m())

    def pilot(self) -> Status | None:
        return self.statuses.get("pilot")

    def wait(self, pred: Any, what: str, timeout_s: float) -> str:
        until = time.monotonic() + timeout_s
        while time.monotonic() < until:
            dead = self.demo.dead_child()
            if dead is not None:
                return f"{dead.name} exited with {dead.proc.returncode} (see {dead.log_path})"
            if pred():
                return ""
            if (p := self.pilot()) is not None and p.state == "preflight_failed":
                return f"preflight failed: {p.text}"
            time.sleep(0.05)
        return f"timed out waiting for {what}"

    def fly(self) -> None:
        deadline = time.monotonic() + self.demo.timeout_s
        err = self.wait(lambda: (p := self.pilot()) is not None and p.state == "ready", "the pilot to be ready", 60.0)
        if err:
            self.failure = err
            return
        # the pilot's preflight wants the ground station's heartbeat: start flying once it is up
        err = self.wait(lambda: "groundstation" in self.statuses, "the ground station", 90.0)
        if err:
            self.failure = err
            return
        self.command("route", self.demo.route)
        self.command("takeoff")
        if self.kill_after_m > 0:
            err = self.wait(
                lambda: self.flight.distance_flown_m() >= self.kill_after_m,
                "the kill distance",
                deadline - time.monotonic(),
            )
            err = err or self.kill_and_restart()
        err = err or self.wait(self.reached_end, "the end of the route", deadline - time.monotonic())
        self.command("land")
        landed = self.wait(lambda: (p := self.pilot()) is not None and p.state == "landed", "landing", 40.0)
        self.failure = err or landed

    def kill_and_restart(self) -> str:
        """SIGKILL the ground station by its PID: the drone must hold in offboard, then resume after a restart."""
        assert self.groundstation is not None
        self.groundstation.proc.kill()
        self.groundstation.proc.wait()
        self.demo.children.remove(self.groundstation)
        t_kill = time.monotonic()
        modes: set[str] = set()
        held_in = commanded_in = math.inf
        while time.monotonic() - t_kill < 4.0:
            if (p := self.pilot()) is not None:
                modes.add(p.flight_mode)
                if commanded_in == math.inf and p.text == "pilot=hold":
                    commanded_in = (p.header.stamp_ns * 1e-9) - (time.time() - (time.monotonic() - t_kill))
            if held_in == math.inf and self.flight.speed_m_s() < 0.1:
                held_in = time.monotonic() - t_kill
            time.sleep(0.02)
        stay = self.flight.track()[-1, :2]
        # hold_commanded_in_s: the pilot's hold setpoint (its status is stamped, 5 Hz); held_in_s: speed < 0.1 m/s
        self.drill = {
            "hold_commanded_in_s": round(commanded_in, 2),
            "held_in_s": round(held_in, 2),
            "autopilot_modes": sorted(modes),
            "stayed_offboard": modes == {"OFFBOARD"},
        }
        remaining = [
            j.choice
            for j in self.demo.world.junctions
            if np.linalg.norm(self.flight.track()[:, :2] - [j.north_m, j.east_m], axis=1).min() > 0.5 * j.width_m
        ]
        self.start_groundstation(remaining)
        err = self.wait(
            lambda: float(np.linalg.norm(self.flight.track()[-1, :2] - stay)) > 0.5, "the flight to resume", 60.0
        )
        self.drill["resumed"] = not err
        return err
