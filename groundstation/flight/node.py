"""`forkpath groundstation`: newest map of each drone in, k proposals and the chosen one out.

Thin node: the transport delivers the newest map per drone (older ones are superseded and
counted), maps older than `planner.stale_map_s` are dropped and counted, the planner runs TPNet and
TSNet for all fresh maps in one batch, waypoints go back to NED with each map's window pose, the
policy chooses, and a `Proposals` message goes out per map. Operator commands on
`forkpath/<drone>/command` set the route or goal heading of that drone.

`forkpath groundstation --send KIND` publishes one operator command (as the `operator` certificate) and
exits 0 once the drone's pilot acknowledges it in its status, 1 if it did not within `--timeout-s`: an
acknowledgement is what a user can trust; a matched subscriber only says a route exists, not that access
control let the command through or that the pilot accepted it.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from common.cli import (
    UserError,
    add_config_arguments,
    config_from_args,
    parse_route,
    signals_deferred,
    signals_exit_at_once,
    stop_on_signals,
)
from common.config import Config
from common.frames import GridSpec, WindowPose, grid_to_ned, ned_to_grid
from common.messages import (
    COMMAND,
    COMMANDS,
    GOAL_DISTANCE_MAX_M,
    HEARTBEAT_HZ,
    MAP,
    PROPOSALS,
    STATUS,
    Command,
    CommandKind,
    Header,
    LocalMap,
    Proposals,
    RouteChoice,
    SeqCounter,
    Status,
)
from common.transport import Transport
from groundstation.flight.policy import PolicyParams, PolicyState, choose, policy_clearance_m, usable_proposals
from groundstation.flight.route_events import RouteSnapshot, route_events

if TYPE_CHECKING:
    from groundstation.flight.viewer import Viewer

log = logging.getLogger("forkpath.groundstation")


class ProposalModel(Protocol):
    """What the node needs of the networks (groundstation.flight.planner.Planner)."""

    def propose(
        self, grids: NDArray[np.uint8]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float16]]: ...


def _window(m: LocalMap) -> tuple[GridSpec, WindowPose]:
    rows, cols = m.grid.shape[1:]
    return GridSpec(rows, cols, m.resolution_m), WindowPose(m.window_north_m, m.window_east_m, m.window_yaw_rad)


def waypoints_to_ned(waypoints_rc: NDArray[np.float32], m: LocalMap) -> NDArray[np.float32]:
    """(k, T, 2) grid (row, col) -> (k, T, 2) NED (north, east) with the map's window pose."""
    return _convert(grid_to_ned, waypoints_rc, m)


def ned_to_waypoints(waypoints_ne: NDArray[np.float32], m: LocalMap) -> NDArray[np.float32]:
    """(k, T, 2) NED (north, east) -> (k, T, 2) grid (row, col) with the map's window pose."""
    return _convert(ned_to_grid, waypoints_ne, m)


def _convert(fn: Callable[..., NDArray[np.float64]], points: NDArray[np.float32], m: LocalMap) -> NDArray[np.float32]:
    spec, window = _window(m)
    return fn(points.reshape(-1, 2).astype(np.float64), window, spec).reshape(points.shape).astype(np.float32)


class GroundStation:
    """Plans for every drone that sends maps; `step()` is one batch, `run()` loops until stopped."""

    def __init__(self, cfg: Config, model: ProposalModel, transport: Transport, viewer: Any = None) -> None:
        self.cfg = cfg
        self.model = model
        self.transport = transport
        self.viewer = viewer
        self.params = PolicyParams(drone_radius_m=cfg.pilot.drone_radius_m)
        self.policies: defaultdict[str, PolicyState] = defaultdict(PolicyState)
        self.counters: defaultdict[str, int] = defaultdict(int)
        self.seqs = SeqCounter()  # proposals and heartbeat: increasing across restarts, or the pilot refuses them
        self.seq = 0
        self._command_seqs: dict[str, int] = {}
        self._maps = transport.latest(MAP, drone_id="*")
        transport.subscribe_from(COMMAND, self._on_command_from, drone_id="*")

    def _on_command_from(self, cmd: Command, sender: str) -> None:
        key = f"{cmd.header.drone_id}/{sender}"
        if cmd.header.seq <= self._command_seqs.get(key, -1):
            self.counters["commands_refused_replay"] += 1
            log.warning("command %s from %s refused: seq %d is a replay", cmd.kind, sender, cmd.header.seq)
            return
        self._command_seqs[key] = cmd.header.seq
        self.on_command(cmd)

    def on_command(self, cmd: Command) -> None:
        state = self.policies[cmd.header.drone_id]
        if cmd.kind == "route":
            state.route = list(cmd.route)
            state.route_given = bool(cmd.route)
            state.decided_at_ne = None
            state.unconfirmed = None  # a choice of the old route is not given back to the new one
            log.info("%s: route %s", cmd.header.drone_id, cmd.route)
        elif cmd.kind == "heading":
            state.point(cmd.goal_heading_rad, cmd.goal_distance_m)

    def step(self, timeout_s: float = 0.2) -> list[Proposals]:
        maps = self._maps.take(timeout_s)
        self.counters["superseded_maps"] = self._maps.superseded
        now_ns = time.time_ns()
        fresh = []
        for m in maps:
            if (now_ns - m.header.stamp_ns) * 1e-9 > self.cfg.planner.stale_map_s:
                self.counters["stale_maps"] += 1
            else:
                fresh.append(m)
        if not fresh:
            return []
        t0 = time.perf_counter()
        waypoints, scores, _ = self.model.propose(np.stack([m.grid for m in fresh]))
        inference_ms = (time.perf_counter() - t0) * 1e3
        out = []
        for m, wp_net, sc in zip(fresh, waypoints, scores, strict=True):
            # proposals are cut short of obstacles; what goes out is what the policy judged
            clearance_m = policy_clearance_m(m, self.params.hidden_side_m)  # one distance transform per map
            wp_ne, valid = usable_proposals(waypoints_to_ned(wp_net, m), m, self.params, clearance_m)
            wp_rc = ned_to_waypoints(wp_ne, m)
            policy = self.policies[m.header.drone_id]
            before = RouteSnapshot.of(policy)
            chosen = choose(policy, m, wp_rc, wp_ne, sc, self.params, valid, clearance_m)
            wp_rc = ned_to_waypoints(wp_ne, m)  # a retreat out of a dead end replaces a proposal (in NED)
            for line in route_events(before, policy, m):
                log.info("%s: %s", m.header.drone_id, line)
            self.counters["planned"] += 1
            if chosen < 0:
                self.counters["no_valid_proposal"] += 1
            self.seq = self.seqs.next()
            msg = Proposals(
                Header(m.header.drone_id, self.seq, time.time_ns()),
                m.header.seq,
                wp_rc.astype(np.float32),
                wp_ne,
                np.clip(sc, 0, 1).astype(np.float32),
                chosen,
                inference_ms,
                m.flight_down_m,
                m.header.stamp_ns,
            )
            self.transport.publish(PROPOSALS, msg)
            if self.viewer is not None:
                self.viewer.log(m, msg)
            out.append(msg)
        return out

    def status(self) -> Status:
        text = ";".join(f"{d}:{','.join(s.route)}" for d, s in self.policies.items())
        return Status(
            Header("groundstation", self.seqs.next(), time.time_ns()),
            "groundstation",
            "planning",
            counters=dict(self.counters),
            text=text[:1000],
        )

    def heartbeat(self, stop: threading.Event) -> None:
        """Status at HEARTBEAT_HZ from its own thread: pilots hold at once when it stops (a dead ground
        station), not when inference is merely slow."""
        while not stop.wait(1.0 / HEARTBEAT_HZ):
            self.transport.publish(STATUS, self.status())

    def run(self, stop: threading.Event) -> None:
        beat = threading.Thread(target=self.heartbeat, args=(stop,), name="gs-heartbeat", daemon=True)
        beat.start()
        while not stop.is_set():
            self.step(0.2)
        beat.join(2.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--route", default="", help="junction choices for --drone, e.g. left,straight,right")
    parser.add_argument("--heading-deg", type=float, default=None, help="rough goal direction in NED (0 = north)")
    parser.add_argument(
        "--goal-distance-m",
        type=float,
        default=0.0,
        help="with --heading-deg: how far the goal is that way from the drone (0 = not known); a goal in plain view "
        "is then flown to straight",
    )
    parser.add_argument("--drone", default=None, help="drone id the route/command is for (default transport.drone_id)")
    parser.add_argument(
        "--send",
        choices=COMMANDS,
        default=None,
        help="publish one operator command (with --route / --heading-deg) and exit",
    )
    parser.add_argument(
        "--timeout-s",
        type=float,
        default=5.0,
        help="--send: give up (exit 1) if the drone has not acknowledged by then",
    )
    parser.add_argument("--rrd", default="", help="save the live view to this .rrd file (headless)")
    parser.add_argument("--view", action="store_true", help="open a rerun viewer window")
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0 = until Ctrl-C)")


def send_command(
    transport: Transport,
    drone_id: str,
    kind: CommandKind,
    route: list[RouteChoice],
    heading_rad: float,
    timeout_s: float = 5.0,
    goal_distance_m: float = 0.0,
) -> bool:
    """Publish a command until the drone's pilot acknowledges it (`command_ack_seq_<sender>` in its status
    reaches the command's seq) or timeout_s passes; True if acknowledged. Each retry is a new command with a
    higher seq: the pilot refuses a repeated one as a replay."""
    ack_key = f"command_ack_seq_{transport.identity}"
    acked = threading.Event()
    sent = [0]

    def on_status(s: Status) -> None:
        if s.node == "pilot" and sent[0] and s.counters.get(ack_key, 0) >= sent[0]:
            acked.set()

    transport.subscribe(STATUS, on_status, drone_id)
    seqs = SeqCounter()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sent[0] = seqs.next()
        header = Header(drone_id, sent[0], time.time_ns())
        transport.publish(COMMAND, Command(header, kind, route, heading_rad, goal_distance_m))
        if acked.wait(min(1.0, max(0.0, deadline - time.monotonic()))):
            return True
    return False


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.send or not (args.rrd or args.view):
        return _run(args, cfg, None)
    # The live view (the .rrd) is opened first, before torch and the weights load (~18 s), and closed however
    # the node ends, so a signal at any moment of the start-up leaves the recording that was asked for, whole.
    viewer = None
    try:
        from groundstation.flight.viewer import Viewer

        viewer = Viewer(rrd_path=args.rrd or None, spawn=args.view)
        return _run(args, cfg, viewer)
    finally:
        with signals_deferred():
            if viewer is None and args.rrd:  # the signal came while rerun imported: still a readable, empty .rrd
                from groundstation.flight.viewer import Viewer

                viewer = Viewer(rrd_path=args.rrd)
            if viewer is not None:
                viewer.close()


def _load_planner(cfg: Config) -> ProposalModel:
    """torch, OpenVINO and the weights (~3 s): imported only by the node that needs them."""
    import torch

    from groundstation.flight.planner import Planner
    from groundstation.models.checkpoints import CheckpointError

    torch.set_num_threads(max(1, cfg.planner.threads))
    try:
        return Planner.from_config(cfg)
    except (CheckpointError, OSError, ValueError) as exc:
        raise UserError(f"cannot load the planner's weights: {exc}") from None


def _run(args: argparse.Namespace, cfg: Config, viewer: Viewer | None) -> int:
    drone_id = args.drone or cfg.transport.drone_id
    route = parse_route(args.route)
    heading = math.radians(args.heading_deg) if args.heading_deg is not None else None
    if not (0.0 <= args.goal_distance_m <= GOAL_DISTANCE_MAX_M):  # also NaN: the message's own bound, checked here
        raise UserError(
            f"--goal-distance-m {args.goal_distance_m:g}: expected 0 (not known) to {GOAL_DISTANCE_MAX_M:g} m"
        )
    with Transport(cfg.transport, role="operator" if args.send else "groundstation") as transport:
        if args.send:
            kind = cast(CommandKind, args.send)
            if send_command(transport, drone_id, kind, route, heading or 0.0, args.timeout_s, args.goal_distance_m):
                log.info("%s: %s acknowledged by the pilot", drone_id, args.send)
                return 0
            print(
                f"forkpath groundstation: {args.send} was not acknowledged by {drone_id}'s pilot within "
                f"{args.timeout_s:g} s (is `forkpath onboard --fly` running? a refused certificate shows in its log)",
                file=sys.stderr,
            )
            return 1
        with signals_exit_at_once(viewer.close if viewer is not None else None):
            model = _load_planner(cfg)
        node = GroundStation(cfg, model, transport, viewer)
        if route:
            node.policies[drone_id].route = route
            node.policies[drone_id].route_given = True
        if heading is not None:
            node.policies[drone_id].point(heading, args.goal_distance_m)
        stop = stop_on_signals()
        if args.duration_s > 0:
            threading.Timer(args.duration_s, stop.set).start()
        log.info("ground station planning for forkpath/*/map (k proposals per map)")
        try:
            node.run(stop)
        except KeyboardInterrupt:
            pass
        finally:
            stop.set()
        log.info("counters: %s", dict(node.counters))
    return 0
