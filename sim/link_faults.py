"""A lossy, slow Wi-Fi link between drone and ground station, built from Linux network namespaces.

This kernel class has no `netem`, so the link is made by hand: three namespaces, drone and ground station
each with one end of a veth pair, the other ends in a relay namespace where `LossyRelay` forwards Ethernet
frames between them (AF_PACKET raw sockets) and drops each with probability `loss` and delays the rest by
`delay_ms`, in both directions, changeable while it runs. ARP is never dropped (a Wi-Fi link retransmits
its own management frames; the loss modelled here is of IP packets).

    drone ns  [veth 10.N.M.1] <-> [veth | relay ns | veth] <-> [veth 10.N.M.2]  ground-station ns

`forkpath bench link` (`run_link_bench`, wired in groundstation.evaluation.bench_link) runs the map ->
proposals flow through it: a real `forkpath groundstation` in the ground-station namespace and, in the drone
namespace, a probe that publishes maps (simulated ones: the onboard mapper over the simulated depth camera)
at the onboard map rate and measures the proposals that come back, for every transport (`TRANSPORTS`:
forkpath's secure link over QUIC or TLS, and plain Zenoh UDP and TCP for reference) and link condition.
Zenoh's shared memory is off on both sides: /dev/shm is shared between namespaces and would carry large
payloads past the link.

Needs root (namespaces, raw sockets) and the `ip` tool; `check_available()` says why not, in one line.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import functools
import heapq
import itertools
import json
import math
import os
import random
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

# The transports the bench compares. The first three are forkpath's own secure link (mutual TLS and access control,
# certificates from common.keys): `tls` (TLS over TCP, the default), `quic` (common.transport.QUIC_METADATA:
# best-effort streams in QUIC datagrams, commands in a stream) and `quic-streams` (everything in QUIC streams).
# `udp` and `tcp` are plain Zenoh without authentication, for reference only: forkpath refuses them off loopback.
TRANSPORTS = ("tls", "quic", "quic-streams", "udp", "tcp")
PLAIN_TRANSPORTS = ("udp", "tcp")
_CLONE_NEWNET = 0x40000000  # linux/sched.h
_ETH_P_ALL = 0x0003
_ETH_P_ARP = 0x0806
_MTU = 1500  # Wi-Fi's IP MTU
_SIOCETHTOOL = 0x8946  # linux/sockios.h
_ETHTOOL_STXCSUM = 0x17  # linux/ethtool.h: set transmit checksum offload


class LinkUnavailable(RuntimeError):
    """This machine cannot build the namespaces (not root, no `ip`, no network namespaces)."""


@dataclass(frozen=True)
class Condition:
    """One link condition: each packet is lost with probability `loss`, the rest arrive `delay_ms` late."""

    loss: float
    delay_ms: float

    @property
    def name(self) -> str:
        if self.loss == 0 and self.delay_ms == 0:
            return "clean"
        parts = ([f"{self.loss * 100:g} % loss"] if self.loss else []) + (
            [f"{self.delay_ms:g} ms"] if self.delay_ms else []
        )
        return " + ".join(parts)


CLEAN = Condition(0.0, 0.0)
ISSUE_CONDITIONS = (CLEAN, Condition(0.0, 200.0), Condition(0.1, 200.0), Condition(0.3, 200.0))


def _run(cmd: Sequence[str]) -> None:
    proc = subprocess.run(list(cmd), capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise LinkUnavailable(f"`{' '.join(cmd)}` failed: {proc.stderr.strip() or proc.returncode}")


def check_available() -> None:
    """Raise LinkUnavailable with the reason when namespaces cannot be built here."""
    if not sys.platform.startswith("linux"):
        raise LinkUnavailable("network namespaces need Linux")
    if os.geteuid() != 0:
        raise LinkUnavailable("building network namespaces needs root")
    if shutil.which("ip") is None:
        raise LinkUnavailable("the `ip` tool (iproute2) is not installed")
    probe = f"fpchk{os.getpid() % 100000}"
    _run(["ip", "netns", "add", probe])
    _run(["ip", "netns", "del", probe])


@dataclass
class NetnsLink:
    """Drone, relay and ground-station namespaces joined by two veth pairs (see the module docstring)."""

    tag: str = field(default_factory=lambda: f"{os.getpid() % 10000}{random.randrange(100):02d}")
    subnet: int = field(default_factory=lambda: random.randrange(1, 250))

    @property
    def drone_ns(self) -> str:
        return f"fpd{self.tag}"

    @property
    def relay_ns(self) -> str:
        return f"fpr{self.tag}"

    @property
    def gs_ns(self) -> str:
        return f"fpg{self.tag}"

    @property
    def drone_ip(self) -> str:
        return f"10.213.{self.subnet}.1"

    @property
    def gs_ip(self) -> str:
        return f"10.213.{self.subnet}.2"

    @property
    def relay_ifaces(self) -> tuple[str, str]:
        return f"rd{self.tag}", f"rg{self.tag}"

    def create(self) -> None:
        rd, rg = self.relay_ifaces
        for ns in (self.drone_ns, self.relay_ns, self.gs_ns):
            _run(["ip", "netns", "add", ns])
            _run(["ip", "-n", ns, "link", "set", "lo", "up"])
        for ns, inner, outer, ip in ((self.drone_ns, "eth0", rd, self.drone_ip), (self.gs_ns, "eth0", rg, self.gs_ip)):
            tmp = f"t{outer}"
            _run(["ip", "link", "add", tmp, "type", "veth", "peer", "name", outer])
            _run(["ip", "link", "set", tmp, "netns", ns])
            _run(["ip", "-n", ns, "link", "set", tmp, "name", inner])
            # one IP packet per frame (no segmentation offload), so the relay loses packets, not 64 KB bursts
            _run(["ip", "-n", ns, "link", "set", inner, "mtu", str(_MTU), "gso_max_segs", "1"])
            _in_netns(ns, functools.partial(_disable_tx_checksum, inner))
            _run(["ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", inner])
            _run(["ip", "-n", ns, "link", "set", inner, "up"])
            _run(["ip", "link", "set", outer, "netns", self.relay_ns])
            _run(["ip", "-n", self.relay_ns, "link", "set", outer, "mtu", str(_MTU), "promisc", "on", "up"])
        # the relay namespace only forwards: no addresses, no IPv6 chatter of its own
        _run(["ip", "netns", "exec", self.relay_ns, "sysctl", "-q", "-w", "net.ipv6.conf.all.disable_ipv6=1"])

    def destroy(self) -> None:
        from common.cli import signals_deferred

        with signals_deferred():  # a Ctrl-C or SIGTERM now must not leave namespaces behind
            for ns in (self.drone_ns, self.relay_ns, self.gs_ns):
                subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)

    def __enter__(self) -> NetnsLink:
        try:
            self.create()
        except BaseException:
            self.destroy()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.destroy()


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise LinkUnavailable(f"setns: {os.strerror(err)}")


T = TypeVar("T")


def _in_netns(netns: str, fn: Callable[[], T]) -> T:
    """fn() with this thread in another network namespace (sockets it opens stay there), then back."""
    own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    target = os.open(f"/run/netns/{netns}", os.O_RDONLY)
    try:
        _setns(target)
        try:
            return fn()
        finally:
            _setns(own)
    finally:
        os.close(own)
        os.close(target)


class _EthtoolValue(ctypes.Structure):
    _fields_ = [("cmd", ctypes.c_uint32), ("data", ctypes.c_uint32)]


class _Ifreq(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char * 16), ("data", ctypes.c_void_p), ("pad", ctypes.c_char * 16)]


def _disable_tx_checksum(iface: str) -> None:
    """`ethtool -K IFACE tx off` (the ioctl itself: ethtool is not always installed). A veth leaves checksums to
    the receiver; frames the relay copies through raw sockets would arrive with a wrong one and be dropped."""
    value = _EthtoolValue(_ETHTOOL_STXCSUM, 0)
    req = _Ifreq(iface.encode(), ctypes.addressof(value))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        fcntl.ioctl(s.fileno(), _SIOCETHTOOL, req)


def _raw_sockets_in(netns: str, ifaces: Sequence[str]) -> list[socket.socket]:
    """AF_PACKET sockets bound to interfaces of another namespace."""

    def open_all() -> list[socket.socket]:
        socks = []
        for iface in ifaces:
            s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(_ETH_P_ALL))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.bind((iface, 0))
            s.settimeout(0.2)
            socks.append(s)
        return socks

    return _in_netns(netns, open_all)


class LossyRelay:
    """Forwards frames between the relay namespace's two veths, dropping and delaying them (both directions)."""

    def __init__(self, link: NetnsLink, condition: Condition = CLEAN, seed: int = 0) -> None:
        self.link = link
        self.condition = condition
        self._socks = _raw_sockets_in(link.relay_ns, link.relay_ifaces)
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, int, bytes]] = []  # (due, order, out socket index, frame)
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.forwarded = [0, 0]  # drone -> gs, gs -> drone
        self.dropped = [0, 0]
        self._threads = [
            threading.Thread(target=self._receive, args=(0, 1), daemon=True, name="relay-d2g"),
            threading.Thread(target=self._receive, args=(1, 0), daemon=True, name="relay-g2d"),
            threading.Thread(target=self._send, daemon=True, name="relay-send"),
        ]
        for t in self._threads:
            t.start()

    def set(self, condition: Condition) -> None:
        """Change loss and delay from now on (frames already delayed keep their due time)."""
        self.condition = condition

    def _receive(self, src: int, dst: int) -> None:
        sock = self._socks[src]
        while not self._stop.is_set():
            try:
                frame, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if addr[2] == socket.PACKET_OUTGOING:  # our own transmissions on this veth
                continue
            cond = self.condition
            is_arp = len(frame) >= 14 and int.from_bytes(frame[12:14], "big") == _ETH_P_ARP
            if not is_arp and self._rng.random() < cond.loss:
                self.dropped[src] += 1
                continue
            with self._cond:
                heapq.heappush(self._queue, (time.monotonic() + cond.delay_ms * 1e-3, next(self._order), dst, frame))
                self._cond.notify()

    def _send(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                if not self._queue:
                    self._cond.wait(0.2)
                    continue
                due = self._queue[0][0]
                now = time.monotonic()
                if due > now:
                    self._cond.wait(due - now)
                    continue
                _, _, dst, frame = heapq.heappop(self._queue)
            try:
                self._socks[dst].send(frame)
                self.forwarded[1 - dst] += 1
            except OSError:  # a frame larger than the MTU, or the namespace going away
                self.dropped[1 - dst] += 1

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(1.0)
        for s in self._socks:
            s.close()

    def __enter__(self) -> LossyRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- zenoh configs per transport


def zenoh_json5(listen: list[str], connect: list[str]) -> str:
    """A complete Zenoh config for one side of a plain (unauthenticated) reference link: no scouting of any kind
    (the one configured link is the only path), shared memory off."""
    conf: dict[str, Any] = {
        "mode": "peer",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
    return json.dumps(conf, indent=2)


def endpoint(transport: str, ip: str, port: int) -> str:
    """The Zenoh endpoint of a bench transport (forkpath adds its QUIC metadata to a bare quic/ endpoint)."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport {transport!r} is not one of {TRANSPORTS}")
    if transport == "quic-streams":
        return f"quic/{ip}:{port}?mixed_rel=0"
    return f"{transport}/{ip}:{port}"


def link_keys(folder: Path, drone_id: str = "drone1") -> Path:
    """Certificates for a bench or drill link (`forkpath keys init`: a CA, the drone and every role), made once."""
    from common import keys

    if not (folder / "ca.pem").exists():
        keys.init(folder, (drone_id, *keys.ROLES))
    return folder


def transport_config(listen: list[str], connect: list[str], keys_dir: str, config_file: str = "") -> Any:
    """The TransportConfig of a probe or observer: forkpath's secure link with `keys_dir`, else `config_file`."""
    from common.config import TransportConfig

    if config_file:
        return TransportConfig(config_file=config_file)
    return TransportConfig(listen=listen, connect=connect, keys_dir=keys_dir, shared_memory=False)


# --------------------------------------------------------------------------- the drone-side probe


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": math.nan, "p95": math.nan}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95))}


def probe_main(argv: Sequence[str] | None = None) -> int:
    """The drone side of `forkpath bench link`, run in the drone namespace by the bench (stdin/stdout protocol):
    publishes maps at --rate-hz from the start, prints `ready` at the first plan, then for each line
    `window SECONDS` on stdin measures that long and prints one JSON line; ends at end of input."""
    from common.messages import MAP, PROPOSALS, STATUS, Header, LocalMap, Proposals, Status
    from common.transport import Transport

    ap = argparse.ArgumentParser(prog="link_faults probe")
    ap.add_argument("--listen", default="", help="the drone's endpoint (forkpath's secure link, with --keys)")
    ap.add_argument("--keys", default="", help="keys folder holding drone1's certificate")
    ap.add_argument("--config", default="", help="a plain reference link's Zenoh config file instead")
    ap.add_argument("--maps", required=True)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--ready-timeout-s", type=float, default=180.0)
    args = ap.parse_args(argv)
    grids = np.load(args.maps)["grids"]
    lock = threading.Lock()
    plans: list[tuple[float, float]] = []  # (map age when planned, plan age on arrival), seconds
    sent = [0]
    gs: dict[str, int] = {}
    got_plan = threading.Event()

    def on_plan(p: Proposals) -> None:
        now = time.time_ns()
        if not p.map_stamp_ns:
            return
        map_age_s = (p.header.stamp_ns - p.map_stamp_ns) * 1e-9 - p.inference_ms * 1e-3
        with lock:
            plans.append((max(map_age_s, 0.0), (now - p.map_stamp_ns) * 1e-9))
        got_plan.set()

    def on_status(s: Status) -> None:
        if s.node == "groundstation":
            with lock:
                gs.clear()
                gs.update(s.counters)

    stop = threading.Event()
    with Transport(transport_config([args.listen], [], args.keys, args.config), role="drone1") as t:
        t.subscribe(PROPOSALS, on_plan, drone_id="drone1")
        t.subscribe(STATUS, on_status, drone_id="groundstation")

        def publish() -> None:
            period = 1.0 / args.rate_hz
            next_t = time.monotonic()
            for seq in itertools.count():
                if stop.is_set():
                    return
                grid = grids[seq % len(grids)]
                t.publish(MAP, LocalMap(Header("drone1", seq, time.time_ns()), grid, 0.05, 0.0, 0.0, 0.0, -1.0))
                with lock:
                    sent[0] += 1
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))

        threading.Thread(target=publish, daemon=True).start()
        if not got_plan.wait(args.ready_timeout_s):
            print(json.dumps({"error": f"no plan from the ground station in {args.ready_timeout_s:.0f} s"}), flush=True)
            return 1
        print("ready", flush=True)
        for line in sys.stdin:
            words = line.split()
            if len(words) != 2 or words[0] != "window":
                continue
            with lock:
                plans.clear()
                sent0, gs0 = sent[0], dict(gs)
            time.sleep(float(words[1]))
            time.sleep(0.5)  # let plans for the window's last maps arrive
            with lock:
                window, sent1, gs1 = list(plans), sent[0], dict(gs)

            def received(c: dict[str, int]) -> int:  # every map the planner got was planned, stale or superseded
                return c.get("planned", 0) + c.get("stale_maps", 0) + c.get("superseded_maps", 0)

            map_ages, plan_ages = [a for a, _ in window], [b for _, b in window]
            print(
                json.dumps(
                    {
                        "maps_sent": sent1 - sent0,
                        "maps_received": received(gs1) - received(gs0),
                        "plans_received": len(window),
                        "map_age_s": _stats(map_ages),
                        "plan_age_s": _stats(plan_ages),
                        "plans_older_than_1s": sum(1 for a in plan_ages if a > 1.0),
                    }
                ),
                flush=True,
            )
        stop.set()
    return 0


def observe_main(argv: Sequence[str] | None = None) -> int:
    """A flight seen from the drone's side of the link (`python -m sim.link_faults observe`), for link drills:
    every 0.1 s one JSON line with the pilot's status, the true position and speed, and the map ages (s) of the
    plans that arrived since the last line. It connects, as a `viewer`, to the demo's hub on the drone's side of
    the link (`forkpath demo --groundstation-link ENDPOINT`), where the ground station's plans arrive."""
    from common.messages import PROPOSALS, SIM_STATE, STATUS, Proposals, Status, VehicleState
    from common.transport import Transport

    ap = argparse.ArgumentParser(prog="link_faults observe")
    ap.add_argument("--connect", required=True, help="the demo hub's link endpoint (on the drone's side)")
    ap.add_argument("--keys", required=True, help="the demo's keys folder (the observer is a `viewer`)")
    ap.add_argument("--duration-s", type=float, default=600.0)
    args = ap.parse_args(argv)
    lock = threading.Lock()
    seen: dict[str, Any] = {}
    ages: list[float] = []

    def on_status(s: Status) -> None:
        if s.node == "pilot":
            with lock:
                seen["pilot"] = {
                    "state": s.state,
                    "text": s.text,
                    "mode": s.flight_mode,
                    "counters": s.counters,
                    "stamp_s": s.header.stamp_ns * 1e-9,
                }

    def on_state(v: VehicleState) -> None:
        with lock:
            seen["ne"] = [float(v.position_ned_m[0]), float(v.position_ned_m[1])]
            seen["speed"] = float(np.linalg.norm(v.velocity_ned_m_s[:2]))

    def on_plan(p: Proposals) -> None:
        if p.map_stamp_ns:
            with lock:
                ages.append(max(0.0, (p.header.stamp_ns - p.map_stamp_ns) * 1e-9 - p.inference_ms * 1e-3))

    from common.config import ConfigError

    until_s = time.monotonic() + 60.0  # started beside the demo: its hub comes up within seconds
    while True:
        try:
            session = Transport(transport_config([], [args.connect], args.keys), role="viewer")
            break
        except ConfigError:
            if time.monotonic() > until_s:
                raise
            time.sleep(0.5)
    with session as t:
        t.subscribe(STATUS, on_status)
        t.subscribe(SIM_STATE, on_state)
        t.subscribe(PROPOSALS, on_plan)
        until = time.monotonic() + args.duration_s
        while time.monotonic() < until:
            time.sleep(0.1)
            with lock:
                line = {"t": time.time(), **seen, "map_ages": list(ages)}
                ages.clear()
            try:
                print(json.dumps(line), flush=True)
            except BrokenPipeError:
                return 0
    return 0


# --------------------------------------------------------------------------- the bench


@dataclass
class LinkResult:
    transport: str
    condition: str
    loss: float
    delay_ms: float
    maps_sent: int = 0
    maps_received: int = 0
    plans_received: int = 0
    map_age_s: dict[str, float] = field(default_factory=dict)
    plan_age_s: dict[str, float] = field(default_factory=dict)
    plans_older_than_1s: int = 0
    error: str = ""


@dataclass
class LinkBenchOptions:
    conditions: tuple[Condition, ...]
    transports: tuple[str, ...] = TRANSPORTS
    window_s: float = 15.0
    settle_s: float = 3.0
    out: Path = Path("out/bench/link")
    seed: int = 0


def _read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    """One line of the probe's stdout, or '' after timeout_s (a reader thread keeps this bounded)."""
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return box[0].strip() if box else ""


def _one_transport(
    transport: str, opts: LinkBenchOptions, link: NetnsLink, relay: LossyRelay, maps_path: Path
) -> list[LinkResult]:
    from common.processes import start_node, stop_nodes

    folder = opts.out / transport
    folder.mkdir(parents=True, exist_ok=True)
    # as on a real drone, the drone listens and the ground station connects (the listener enforces access control)
    ep = endpoint(transport, link.drone_ip, 7447)  # the namespace is new: every port is free
    if transport in PLAIN_TRANSPORTS:
        gs_conf, probe_conf = folder / "groundstation.json5", folder / "drone.json5"
        gs_conf.write_text(zenoh_json5([], [ep]))
        probe_conf.write_text(zenoh_json5([ep], []))
        gs_link = ["--set", f"transport.config_file={gs_conf}"]
        probe_link = ["--config", str(probe_conf)]
    else:
        keys_dir = str(link_keys(opts.out / "keys"))
        gs_link = ["--set", f"transport.connect={json.dumps([ep])}", "--set", "transport.listen=[]"]
        gs_link += ["--set", f"transport.keys_dir={keys_dir}", "--set", "transport.shared_memory=false"]
        probe_link = ["--listen", ep, "--keys", keys_dir]
    results = [LinkResult(transport, c.name, c.loss, c.delay_ms) for c in opts.conditions]
    relay.set(CLEAN)
    gs = start_node(
        f"groundstation-{transport}",
        ["groundstation", "--route", "left,right", *gs_link],
        folder / "groundstation.log",
        netns=link.gs_ns,
    )
    with open(folder / "probe.log", "w") as probe_log:  # the child keeps its own copy of the descriptor
        probe = subprocess.Popen(
            [
                *("ip", "netns", "exec", link.drone_ns, sys.executable, "-m", "sim.link_faults", "probe"),
                *probe_link,
                *("--maps", str(maps_path)),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=probe_log,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    try:
        ready = _read_line(probe, 200.0)
        if ready != "ready":
            why = ready or f"no plan in 200 s (see {folder / 'groundstation.log'}, {folder / 'probe.log'})"
            for r in results:
                r.error = why
            return results
        assert probe.stdin is not None
        for cond, res in zip(opts.conditions, results, strict=True):
            relay.set(cond)
            time.sleep(opts.settle_s)
            probe.stdin.write(f"window {opts.window_s}\n")
            probe.stdin.flush()
            line = _read_line(probe, opts.window_s + 30.0)
            try:
                for key, value in json.loads(line).items():
                    setattr(res, key, value)
            except ValueError:
                res.error = f"probe gave {line!r}"
        return results
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop the probe now instead of waiting for its window
        probe.terminate()
        raise
    finally:
        relay.set(CLEAN)
        if probe.stdin:
            probe.stdin.close()
        try:
            probe.wait(10.0)
        except subprocess.TimeoutExpired:
            probe.kill()
            probe.wait()
        stop_nodes([gs])


def run_link_bench(opts: LinkBenchOptions, maps_path: Path) -> list[LinkResult]:
    """Every transport under every condition, maps from `maps_path` (an npz with `grids`, (n, 4, rows, cols));
    writes link.json and link.md to opts.out."""
    check_available()
    opts.out.mkdir(parents=True, exist_ok=True)
    results: list[LinkResult] = []
    with NetnsLink() as link, LossyRelay(link, seed=opts.seed) as relay:
        for transport in opts.transports:
            results += _one_transport(transport, opts, link, relay, maps_path)
            print(results_table([r for r in results if r.transport == transport]), flush=True)
    (opts.out / "link.json").write_text(json.dumps([asdict(r) for r in results], indent=2))
    (opts.out / "link.md").write_text(results_table(results) + "\n")
    return results


def results_table(results: Sequence[LinkResult]) -> str:
    lines = [
        "| link | transport | maps received | map age median / p95 (s) | plan age median / p95 (s) "
        "| plans older than 1 s |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.error:
            lines.append(f"| {r.condition} | {r.transport} | {r.error} | | | |")
            continue
        ma, pa = r.map_age_s, r.plan_age_s
        lines.append(
            f"| {r.condition} | {r.transport} | {r.maps_received} / {r.maps_sent} "
            f"| {ma['median']:.3f} / {ma['p95']:.3f} | {pa['median']:.3f} / {pa['p95']:.3f} "
            f"| {r.plans_older_than_1s} of {r.plans_received} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "probe":
        sys.exit(probe_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "observe":
        sys.exit(observe_main(sys.argv[2:]))
    sys.exit("usage: python -m sim.link_faults probe ...  (users: forkpath bench link)")
