"""MockAutopilot: the PX4-like flight controller in one object, with its threads.

Two threads: `rx` waits on the UDP sockets and queues decoded messages; `loop` runs at the fixed
step (AutopilotConfig.sim_rate_hz) in real time and, in order, handles the queued messages,
updates the commander, steps the dynamics, sends the due telemetry and publishes the true state.
Everything but the queue and the true-state snapshot belongs to the loop thread, so the flight
logic needs no locks.

    ap = MockAutopilot(AutopilotConfig(onboard_port=14540), params={"MIS_TAKEOFF_ALT": 1.5})
    ap.start()                          # MAVSDK: udpin://127.0.0.1:14540
    pos_ned_m, vel_ned_m_s, q_wxyz, stamp_ns = ap.true_state()
    ap.stop()
"""

from __future__ import annotations

import logging
import queue
import select
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

from common.config import AutopilotConfig
from common.messages import SIM_STATE, Header, VehicleState
from sim.autopilot import dynamics, telemetry
from sim.autopilot.commander import POSITION_MODES, Commander, LandedState
from sim.autopilot.estimator import Estimator
from sim.autopilot.link import LinkError, UdpLink, is_loopback, mavlink
from sim.autopilot.mission import MissionType
from sim.autopilot.modes import FlightMode
from sim.autopilot.params import Params
from sim.autopilot.protocol import COMPONENT_ID, SYSTEM_ID, Protocol
from sim.autopilot.telemetry import Origin, Snapshot, Streams

log = logging.getLogger("forkpath.autopilot")
MAX_CATCH_UP_S = 0.1  # a loop stalled longer than this drops the time instead of racing to catch up


class AutopilotError(RuntimeError):
    """The autopilot could not start (port in use, bad config) or was used wrongly."""


class MockAutopilot:
    """A PX4-like quadrotor flight controller on MAVLink 2 (system 1, component 1)."""

    def __init__(
        self,
        cfg: AutopilotConfig,
        params: dict[str, float] | None = None,
        transport: Any = None,
        drone_id: str | None = None,
    ) -> None:
        if cfg.sim_rate_hz < 50 or cfg.sim_rate_hz > 1000:
            raise AutopilotError(f"autopilot.sim_rate_hz {cfg.sim_rate_hz} outside [50, 1000]")
        if cfg.state_hz < 0 or cfg.state_hz > cfg.sim_rate_hz:
            raise AutopilotError(f"autopilot.state_hz {cfg.state_hz} outside [0, sim_rate_hz]")
        self.cfg = cfg
        self.params = Params(params)
        self.origin = Origin(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
        self._transport = transport
        self._drone_id = drone_id or (transport.cfg.drone_id if transport is not None else "drone1")
        self._counters: Counter[str] = Counter()
        self._dt_s = 1.0 / cfg.sim_rate_hz
        self._boot_s = time.monotonic()
        self._state = dynamics.RigidState.at_rest(np.zeros(3), 0.0)
        self.estimator = Estimator(self.params)
        self._estimate = self._state  # what the autopilot believes (the true state while GPS is on)
        self.commander = Commander(self.params, self._state.position_ned_m, 0.0, self.origin)
        self.commander.position_valid = self.estimator.xy_valid
        self._protocol = Protocol(
            self.commander,
            self.params,
            self.origin,
            self._counters,
            lambda: self._estimate,
            self.snapshot,
            self.estimator,
        )
        self._links: list[tuple[UdpLink, Streams]] = []
        self._inbox: queue.Queue[tuple[int, Any]] = queue.Queue(maxsize=10_000)
        self._snapshot_lock = threading.Lock()
        self._true = (self._state, time.time_ns())
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._limits_version = -1
        self._limits = dynamics.Limits.from_params(self.params)
        self._sent_version = -1
        self._sent_mission = (-1, -1)
        self._state_seq = 0
        self._next_timesync_s = 0.0

    # ------------------------------------------------------------------ public API

    def set_initial_pose(self, position_ned_m: Any, yaw_rad: float = 0.0) -> None:
        """Place the vehicle on the ground at position_ned_m (its down is the floor). Before start() only."""
        if self._threads:
            raise AutopilotError("set_initial_pose() must be called before start()")
        pos = np.asarray(position_ned_m, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or not np.isfinite(yaw_rad):
            raise AutopilotError(f"initial pose must be 3 finite NED metres and a finite yaw, got {position_ned_m!r}")
        self._state = dynamics.RigidState.at_rest(pos, float(yaw_rad))
        self._estimate = self._state
        self.commander.home_ned_m = pos.copy()
        self._true = (self._state, time.time_ns())

    def start(self) -> MockAutopilot:
        if self._threads:
            return self
        try:
            self._open_links()
        except LinkError as exc:
            self._close_links()
            raise AutopilotError(str(exc)) from None
        self._stop.clear()
        self._boot_s = time.monotonic()
        self._threads = [
            threading.Thread(target=self._rx_loop, name="autopilot-rx", daemon=True),
            threading.Thread(target=self._main_loop, name="autopilot-loop", daemon=True),
        ]
        for t in self._threads:
            t.start()
        log.info(
            "autopilot up: onboard link udp %d -> %s:%d%s",
            self.local_port,
            self.cfg.onboard_host,
            self.cfg.onboard_port,
            f", GCS link -> {self.cfg.gcs_host}:{self.cfg.gcs_port}" if self.cfg.gcs_port else "",
        )
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._close_links()

    def __enter__(self) -> MockAutopilot:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def local_port(self) -> int:
        """UDP port the onboard link sends from (and listens on)."""
        return self._links[0][0].local_port if self._threads else 0

    @property
    def gcs_local_port(self) -> int:
        return self._links[1][0].local_port if self._threads and len(self._links) > 1 else 0

    def true_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(position_ned_m (3,), velocity_ned_m_s (3,), q_wxyz (4,) body FRD -> NED, stamp_ns wall clock)."""
        with self._snapshot_lock:
            state, stamp_ns = self._true
        return state.position_ned_m.copy(), state.velocity_ned_m_s.copy(), state.q_wxyz, stamp_ns

    def estimated_state(self) -> tuple[np.ndarray, float]:
        """(position_ned_m (3,), yaw_rad) the autopilot believes: LOCAL_POSITION_NED and ODOMETRY report it."""
        est = self._estimate
        return est.position_ned_m.copy(), est.yaw_rad

    @property
    def flight_mode(self) -> FlightMode:
        return self.commander.mode

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def landed_state(self) -> LandedState:
        return self.commander.landed_state

    @property
    def counters(self) -> dict[str, int]:
        """Protocol and link counters (rx, garbage, ignored, commands, setpoints, overruns ...)."""
        out = dict(self._counters)
        out.update(self.estimator.counters)
        for link, _ in self._links:
            for key, value in link.counters.items():
                out[f"{link.name}_{key}"] = value
        return out

    def set_preflight_failure(self, failing: bool) -> None:
        """Make the pre-arm checks fail (SYS_STATUS shows not armable, arming is DENIED)."""
        self.commander.preflight_ok = not failing

    def snapshot(self) -> Snapshot:
        now = time.monotonic()
        volts = self.params["SIM_BAT_V"]
        return Snapshot(
            time_boot_ms=int((now - self._boot_s) * 1000) & 0xFFFFFFFF,
            time_unix_us=time.time_ns() // 1000,
            state=self._estimate,
            armed=self.commander.armed,
            mode=self.commander.mode,
            landed_state=int(self.commander.landed_state),
            home_ned_m=self.commander.home_ned_m.copy(),
            origin=self.origin,
            prearm_ok=self.commander.preflight_ok
            and not self.commander.terminated
            and (self.estimator.xy_valid() or self.commander.mode not in POSITION_MODES),
            battery_v=volts,
            battery_remaining_pct=100 if volts > 0 else 0,
            mission_seq=self.commander.mission_seq,
            mission_total=len(self.commander.plans.plans[MissionType.MISSION]),
            fence_ok=self.commander.fence_ok,
            position_valid=self.estimator.xy_valid(),
            gps=self.estimator.gps,
            estimator_flags=self.estimator.status_flags(),
            eph_epv_m=self.estimator.position_std_m(),
        )

    # ------------------------------------------------------------------ threads

    def _open_links(self) -> None:
        cfg = self.cfg
        self._links = []
        bind_host = "127.0.0.1" if is_loopback(cfg.onboard_host) else "0.0.0.0"
        onboard = UdpLink(
            "onboard", (bind_host, cfg.local_port), (cfg.onboard_host, cfg.onboard_port), SYSTEM_ID, COMPONENT_ID
        )
        self._links.append((onboard, Streams(telemetry.ONBOARD_RATES_HZ, cfg.sim_rate_hz)))
        if cfg.gcs_port:
            gcs_bind = "127.0.0.1" if is_loopback(cfg.gcs_host) else "0.0.0.0"
            gcs = UdpLink("gcs", (gcs_bind, cfg.gcs_local_port), (cfg.gcs_host, cfg.gcs_port), SYSTEM_ID, COMPONENT_ID)
            self._links.append((gcs, Streams(telemetry.GCS_RATES_HZ, cfg.sim_rate_hz)))

    def _close_links(self) -> None:
        for link, _ in self._links:
            link.close()  # the list stays, so counters survive stop()

    def _rx_loop(self) -> None:
        socks = {link.fileno(): i for i, (link, _) in enumerate(self._links)}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(socks), [], [], 0.1)
            except (OSError, ValueError):  # sockets closed under us during stop()
                return
            for fd in ready:
                index = socks[fd]
                try:
                    msgs = self._links[index][0].drain()
                except Exception:  # hostile input must never kill the receiver
                    self._counters["rx_errors"] += 1
                    log.exception("receive failed")
                    continue
                for msg in msgs:
                    try:
                        self._inbox.put_nowait((index, msg))
                    except queue.Full:
                        self._counters["inbox_overflow"] += 1

    def _main_loop(self) -> None:
        next_s = time.monotonic()
        state_interval = 1.0 / self.cfg.state_hz if self.cfg.state_hz > 0 else 0.0
        next_state_s = next_s
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_s:
                time.sleep(next_s - now)
                continue
            if now - next_s > MAX_CATCH_UP_S:
                self._counters["overruns"] += 1
                next_s = now
            try:
                self._tick(next_s)
            except Exception:  # keep flying (and counting) whatever a bug does
                self._counters["loop_errors"] += 1
                log.exception("autopilot step failed")
            if state_interval and self._transport is not None and next_s >= next_state_s:
                next_state_s = max(next_state_s + state_interval, next_s)
                self._publish_state()
            next_s += self._dt_s

    def _tick(self, t_s: float) -> None:
        """One fixed step at (monotonic) time t_s."""
        now_s = t_s - self._boot_s
        self._handle_inbox(now_s)
        if self.params.version != self._limits_version:
            self._limits_version = self.params.version
            self._limits = dynamics.Limits.from_params(self.params)
        # The flight logic and the controller act on the estimate; the physics moves the truth.
        self.estimator.update(now_s, self._state, self._dt_s)
        self._estimate = self.estimator.estimate(self._state)
        target = self.commander.update(now_s, self._estimate)
        self._state = dynamics.step(self._state, self.estimator.to_true_target(target), self._limits, self._dt_s)
        self._estimate = self.estimator.estimate(self._state)
        with self._snapshot_lock:
            self._true = (self._state, time.time_ns())
        self._send_telemetry(now_s)

    def _handle_inbox(self, now_s: float) -> None:
        while True:
            try:
                index, msg = self._inbox.get_nowait()
            except queue.Empty:
                return
            link, streams = self._links[index]
            self._protocol.handle(link, streams, msg, now_s)

    def _send_telemetry(self, now_s: float) -> None:
        snap: Snapshot | None = None
        urgent_heartbeat = self.commander.version != self._sent_version
        self._sent_version = self.commander.version
        events, self.commander.events = self.commander.events, []
        reached, self.commander.mission_reached = self.commander.mission_reached, []
        mission = (self.commander.mission_seq, len(self.commander.plans.plans[MissionType.MISSION]))
        mission_changed = mission != self._sent_mission  # PX4 sends MISSION_CURRENT at once on a change
        self._sent_mission = mission
        timesync = now_s >= self._next_timesync_s  # PX4 asks every link for its clock (TIMESYNC)
        if timesync:
            self._next_timesync_s = now_s + 1.0
            for link, _ in self._links:
                link.send(self._protocol.timesync_request(now_s))
        for link, streams in self._links:
            due = streams.due(now_s)
            if not due and not urgent_heartbeat and not events and not reached and not mission_changed:
                continue
            snap = snap or self.snapshot()
            for seq in reached:
                link.send(mavlink.MAVLink_mission_item_reached_message(seq))
            if mission_changed and telemetry.ID["MISSION_CURRENT"] not in due:
                link.send(telemetry.mission_current(snap))
            if urgent_heartbeat and telemetry.ID["HEARTBEAT"] not in due:
                link.send(telemetry.heartbeat(snap))
                link.send(telemetry.extended_sys_state(snap))
            for msg_id in due:
                msg = telemetry.build(msg_id, snap)
                if msg is not None:
                    link.send(msg)
            for event in events:
                link.send(mavlink.MAVLink_statustext_message(event.severity, event.text[:50].encode(), 0, 0))
        for event in events:
            log.info("%s", event.text)

    def _publish_state(self) -> None:
        pos, vel, q, stamp_ns = self.true_state()
        self._state_seq += 1
        msg = VehicleState(Header(self._drone_id, self._state_seq, stamp_ns), pos, vel, q)
        try:
            self._transport.publish(SIM_STATE, msg)
        except Exception:  # a Zenoh hiccup must not stop the flight controller
            self._counters["state_publish_errors"] += 1
