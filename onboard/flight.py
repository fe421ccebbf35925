"""The flight part of `forkpath onboard`: take off, stream the pilot's setpoints, land.

Glue only: `Pilot` (pure) decides, `MavsdkLink` (the MAVSDK adapter) talks to the flight
controller, `Transport` brings proposals and operator commands. The setpoint loop runs at
`pilot.setpoint_hz` and never stops streaming while in offboard, whatever the ground station does.

Trust (docs/architecture.md): commands arrive on `forkpath/<id>/command/<sender>`, where access control
lets only the `groundstation` and `operator` certificates publish under their own names; each sender's
sequence numbers must increase (a replay is refused and counted, `commands_refused_replay`). The
heartbeat that keeps the pilot following plans is the `groundstation` node's status on
`forkpath/groundstation/status`, which only the ground station's certificate may publish; it must
increase its sequence too. The pilot's status carries `command_ack_seq_<sender>`, the newest command
it accepted from each sender, so `forkpath groundstation --send` can tell whether it was delivered.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from common.config import Config
from common.messages import COMMAND, HEARTBEAT_HZ, PROPOSALS, STATUS, Command, Header, LocalMap, Proposals, Status
from common.transport import Transport
from onboard.latency import MapTiming, latency_stages, stage_summary
from onboard.mavsdk_link import MavsdkLink
from onboard.pilot import Mode, Pilot, Sequences
from onboard.pose_sources import PoseSink, PoseSource
from onboard.preflight import Check, PreflightProbe
from onboard.vio_bridge import VioBridge, forward_vio

log = logging.getLogger("forkpath.flight")

COMMAND_SENDERS = ("groundstation", "operator")  # the roles access control lets publish commands
LAND_BRAKE_MAX_S = 5.0  # braking from 2 m/s at 0.5 m/s^2 takes 4 s: then the autopilot lands whatever the setpoint does


class LinkPoseSource(PoseSource):
    """Poses from the flight's own MAVSDK link (one UDP port cannot serve two MAVSDK instances)."""

    name = "mavsdk"

    def __init__(self) -> None:
        super().__init__()
        self.sink: PoseSink | None = None

    def start(self, sink: PoseSink) -> None:
        self.sink = sink


class Flight:
    """One flight: wait for takeoff (command or `auto_takeoff`), follow plans until told to land."""

    def __init__(
        self,
        cfg: Config,
        transport: Transport,
        auto_takeoff: bool = False,
        poses: LinkPoseSource | None = None,
        vio: VioBridge | None = None,
        preflight: PreflightProbe | None = None,
    ) -> None:
        self.cfg = cfg
        self.vio = vio  # forwarded to the flight controller as external vision (onboard/vio_bridge.py)
        self.preflight = preflight  # checked before arming when preflight.required (onboard/preflight.py)
        self.preflight_checks: list[Check] = []
        # (arrival, stamp) ns of the newest accepted ground-station heartbeats, for the preflight's link check
        self.heartbeats: deque[tuple[int, int]] = deque(maxlen=int(10 * HEARTBEAT_HZ))
        self.poses = poses
        self.transport = transport
        self.drone_id = cfg.transport.drone_id
        self.flight_down_m = -cfg.map.flight_height_m
        self.pilot: Pilot | None = None
        self.lock = threading.Lock()
        self.takeoff_requested = threading.Event()
        if auto_takeoff:
            self.takeoff_requested.set()
        self.land_requested = threading.Event()
        self._early: LocalMap | None = None
        self._early_ns = 0
        self.state = "connecting"
        self.seq = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self.sequences = Sequences()  # commands per sender, and the heartbeat
        self.counters: dict[str, int] = {}
        self.map_timings: Mapping[int, MapTiming] = {}  # the onboard node's, for the latency stages
        self._arrivals: dict[int, int] = {}  # plan seq -> when it arrived, for the plans accepted and not yet followed
        self._followed: tuple[Proposals, int] | None = None  # the plan the pilot last started to follow, and when
        self.stage_rows: list[dict[str, float]] = []  # one row per latency the pilot measured (onboard.latency)
        transport.subscribe(PROPOSALS, self._on_proposals)
        transport.subscribe_from(COMMAND, self._on_command)
        transport.subscribe(STATUS, self._on_ground_station, drone_id="groundstation")

    # inputs arrive on Zenoh threads; the pilot is only touched under the lock
    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def on_map(self, m: LocalMap) -> None:
        """A map this drone has just published (the onboard node calls it; never a map from the link)."""
        with self.lock:
            if self.pilot is not None:
                self.pilot.on_map(m, time.time_ns())
            else:
                self._early, self._early_ns = m, time.time_ns()

    def _on_proposals(self, p: Proposals) -> None:
        with self.lock:
            now_ns = time.time_ns()
            accepted = self.pilot is not None and self.pilot.on_proposals(p, now_ns).ok
            if accepted and self.pilot is not None:
                self._arrivals = {p.header.seq: now_ns}  # only the newest plan can still be followed later
                if self.pilot.pending is None and self.pilot.trajectory_start_ns == now_ns:
                    self._followed = (p, time.time_ns())  # judged, stitched and checked: the pilot's work done
        if accepted and self._loop is not None and self._wake is not None:
            # stream the new plan's first setpoint now, not at the next 20 Hz tick (end-to-end latency)
            self._loop.call_soon_threadsafe(self._wake.set)

    def _on_ground_station(self, status: Status) -> None:
        with self.lock:
            if status.node != "groundstation":
                self._count("heartbeats_refused_node")
                log.warning("heartbeat refused: node %r is not the ground station", status.node)
                return
            if not self.sequences.fresh("heartbeat", status.header.seq):
                self._count("heartbeats_refused_replay")
                log.warning("heartbeat refused: seq %d is a replay", status.header.seq)
                return
            now_ns = time.time_ns()
            self.heartbeats.append((now_ns, status.header.stamp_ns))
            if self.pilot is not None:
                self.pilot.on_link(now_ns)

    def _on_command(self, cmd: Command, sender: str) -> None:
        with self.lock:
            if sender not in COMMAND_SENDERS:
                self._count("commands_refused_sender")
                log.warning("command %s refused: sender %r may not command", cmd.kind, sender)
                return
            if not self.sequences.fresh(f"command/{sender}", cmd.header.seq):
                self._count("commands_refused_replay")
                log.warning("command %s refused: seq %d from %s is a replay", cmd.kind, cmd.header.seq, sender)
                return
            self.counters[f"command_ack_seq_{sender}"] = cmd.header.seq
        if cmd.kind == "takeoff":
            self.takeoff_requested.set()
        if cmd.kind == "land":
            self.land_requested.set()
        with self.lock:
            if self.pilot is not None:
                self.pilot.on_command(cmd)

    def _status(self, pos: tuple[float, ...] | None, yaw_rad: float, autopilot_mode: str = "") -> Status:
        self.seq += 1
        with self.lock:
            counters = dict(self.counters)
            if self.pilot is not None:
                counters.update({k: int(v) for k, v in self.pilot.counters.items()})
        n, e, d = (pos[0], pos[1], pos[2]) if pos else (0.0, 0.0, 0.0)
        mode = self.pilot.mode.value if self.pilot is not None else ""
        return Status(
            Header(self.drone_id, self.seq, time.time_ns()),
            "pilot",
            self.state,
            n,
            e,
            d,
            yaw_rad,
            self.state not in ("connecting", "ready", "landed"),
            autopilot_mode,
            counters,
            (f"pilot={mode}" + "".join(f"; {c.line}" for c in self.preflight_checks if c.status == "FAIL"))[:1000],
        )

    async def fly(self, stop: threading.Event) -> dict[str, Any]:
        """The whole flight; returns a summary (counters, latencies)."""
        link = MavsdkLink(self.cfg.pilot.mavsdk_url)
        await link.connect(timeout_s=30.0)
        pose_task = asyncio.create_task(self._follow_poses(link)) if self.poses is not None else None
        vio_task = asyncio.create_task(forward_vio(link, self.vio)) if self.vio is not None else None
        try:
            await link.wait_ready(timeout_s=30.0)
            self.state = "ready"
            while not self.takeoff_requested.is_set() or not await self._preflight_passed(link):
                if stop.is_set():
                    return {}
                self.transport.publish(STATUS, self._status(None, 0.0))
                await asyncio.sleep(0.2)
            self.state = "taking_off"
            await link.arm_and_takeoff(self.cfg.map.flight_height_m)
            n, e, _, _, _ = await link.position_ned()
            yaw = await link.yaw_rad()
            with self.lock:
                self.pilot = Pilot(self.cfg.pilot, self.flight_down_m, np.array([n, e]), yaw, time.time_ns())
                if self._early is not None:
                    self.pilot.on_map(self._early, self._early_ns)
            await self._send(link)
            await link.start_offboard()
            self.state = "flying"
            await self._stream(link, stop)
            self.state = "landing"
            await link.stop_offboard()
            await link.land_and_wait()
            self.state = "landed"
            self.transport.publish(STATUS, self._status(await link.position_ned(), 0.0))
        finally:
            for task in (pose_task, vio_task):
                if task is not None:
                    task.cancel()
            await link.close()
        assert self.pilot is not None
        return {
            "counters": {**self.counters, **self.pilot.counters},
            "latencies_ms": list(self.pilot.latencies_ms),
            "max_tracking_m": round(self.pilot.max_tracking_m, 3),  # the vehicle's farthest off its setpoints' path
            "latency_stages_ms": stage_summary(self.stage_rows),
            "latency_stage_rows_ms": [{k: round(v, 2) for k, v in row.items()} for row in self.stage_rows],
        }

    async def _preflight_passed(self, link: MavsdkLink) -> bool:
        """Before arming: the preflight checks, unless preflight.required is off. A failure is logged
        line by line, sent in the status text, and the takeoff request is dropped (ask again)."""
        if not self.cfg.preflight.required:
            return True
        if self.preflight is None:
            self.state = "preflight_failed"
            log.error("takeoff refused: preflight.required and no preflight probe")
            self.takeoff_requested.clear()
            return False
        self.state = "preflight"
        self.preflight_checks = await self.preflight.run(link)
        failed = [c for c in self.preflight_checks if c.status == "FAIL"]
        for c in self.preflight_checks:
            log.log(logging.ERROR if c.status == "FAIL" else logging.INFO, "preflight: %s", c.line)
        if failed:
            self.state = "preflight_failed"
            self.takeoff_requested.clear()
            return False
        return True

    async def _follow_poses(self, link: MavsdkLink) -> None:
        assert self.poses is not None
        async for stamp_ns, pose in link.poses():
            self.poses.counters["poses_received"] += 1
            if self.poses.sink is not None:
                self.poses.sink(stamp_ns, pose)

    async def _send(self, link: MavsdkLink) -> None:
        with self.lock:
            assert self.pilot is not None
            pending, measured = self.pilot.pending, len(self.pilot.latencies_ms)
            now_ns = time.time_ns()
            sp = self.pilot.setpoint(now_ns)
            if pending is not None and self.pilot.pending is None and self.pilot.trajectory_start_ns == now_ns:
                self._followed = (pending, now_ns)  # the sharp turn held back is flown now
            if len(self.pilot.latencies_ms) > measured and self._followed is not None:
                self._time_stages(now_ns)
        await link.set_setpoint(
            sp.north_m, sp.east_m, sp.down_m, sp.north_m_s, sp.east_m_s, sp.yaw_rad, sp.north_m_s2, sp.east_m_s2
        )

    def _time_stages(self, setpoint_ns: int) -> None:
        """The latency the pilot has just measured, in stages (when the node timed the plan's map)."""
        assert self._followed is not None
        p, followed_ns = self._followed
        timing = self.map_timings.get(p.map_seq)
        arrived_ns = self._arrivals.get(p.header.seq)
        if timing is None or arrived_ns is None:
            return
        self.stage_rows.append(latency_stages(timing, p, arrived_ns, followed_ns, setpoint_ns))

    async def _stream(self, link: MavsdkLink, stop: threading.Event) -> None:
        period_s = 1.0 / self.cfg.pilot.setpoint_hz
        next_status = 0.0
        next_tick = time.monotonic() + period_s
        self._loop, self._wake = asyncio.get_running_loop(), asyncio.Event()
        land_by = math.inf  # a land request waits for the setpoint to brake to a stop along its plan, this long at most
        while not stop.is_set():
            await self._send(link)
            if self.land_requested.is_set() or (self.pilot is not None and self.pilot.mode == Mode.LAND):
                land_by = min(land_by, time.monotonic() + LAND_BRAKE_MAX_S)
                if self.pilot is None or self.pilot.stopped or time.monotonic() > land_by:
                    break
            if time.monotonic() >= next_status:
                pos = await link.position_ned()
                with self.lock:
                    if self.pilot is not None:  # how far the vehicle is off its setpoints' path (the pilot slows)
                        self.pilot.on_vehicle(np.array(pos[:2]), time.time_ns())
                mode = await link.flight_mode()
                self.transport.publish(STATUS, self._status(pos, self.pilot.yaw_rad if self.pilot else 0.0, mode))
                next_status = time.monotonic() + 0.1  # 10 Hz: the operator sees a hold within 0.1 s
            try:  # sleep until the next tick, or until a new plan is accepted (then the tick stays)
                await asyncio.wait_for(self._wake.wait(), max(0.0, next_tick - time.monotonic()))
            except TimeoutError:
                next_tick = max(next_tick + period_s, time.monotonic())
            self._wake.clear()
