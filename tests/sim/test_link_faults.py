"""The Wi-Fi link under faults: network namespaces joined by the lossy relay (sim.link_faults), real Zenoh through
it, and the goal flights: `forkpath demo` with the ground station in its own namespace behind the relay.

Skipped, with the reason, where namespaces cannot be built (not root, no `ip`)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest

from common.config import PilotConfig
from sim.link_faults import (
    CLEAN,
    Condition,
    LinkBenchOptions,
    LinkUnavailable,
    LossyRelay,
    NetnsLink,
    check_available,
    endpoint,
    link_keys,
    run_link_bench,
)
from sim.world import save_world
from sim.world_gen import generate_world


def _why_not() -> str:
    try:
        check_available()
    except LinkUnavailable as exc:
        return str(exc)
    return ""


WHY_NOT = _why_not()
pytestmark = pytest.mark.skipif(bool(WHY_NOT), reason=f"cannot build a test link here: {WHY_NOT}")

# A UDP echo: a stock kernel socket on each side, nothing of ours but the relay between them.
ECHO_SERVER = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 9999))
print("up", flush=True)
while True:
    data, peer = s.recvfrom(65536)
    s.sendto(data, peer)
"""
ECHO_CLIENT = """
import json, socket, sys, threading, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(0.05)
sent, rtts, done = int(sys.argv[2]), {}, threading.Event()
def receive():
    while not done.is_set():
        try:
            data = s.recv(65536)
        except TimeoutError:
            continue
        rtts[int.from_bytes(data[:4], "big")] = time.monotonic() - float.fromhex(data[4:].decode())
threading.Thread(target=receive).start()
for i in range(sent):
    s.sendto(i.to_bytes(4, "big") + time.monotonic().hex().encode(), (sys.argv[1], 9999))
    time.sleep(0.005)
time.sleep(2.0)
done.set()
print(json.dumps(sorted(rtts.values())))
"""


@pytest.fixture
def link() -> Iterator[NetnsLink]:
    with NetnsLink() as net:
        yield net


def echo(link: NetnsLink, n: int) -> list[float]:
    server = subprocess.Popen(
        ["ip", "netns", "exec", link.gs_ns, sys.executable, "-c", ECHO_SERVER, link.gs_ip],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert server.stdout is not None and server.stdout.readline().strip() == "up"
        out = subprocess.run(
            ["ip", "netns", "exec", link.drone_ns, sys.executable, "-c", ECHO_CLIENT, link.gs_ip, str(n)],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        )
        return json.loads(out.stdout)
    finally:
        server.kill()
        server.wait()


def test_relay_loses_and_delays_both_ways(link):
    with LossyRelay(link, CLEAN, seed=1) as relay:
        clean = echo(link, 50)
        assert len(clean) == 50 and np.median(clean) < 0.05
        relay.set(Condition(0.3, 100.0))
        lossy = echo(link, 300)
    # an echo crosses twice: 0.7 ** 2 = 49 % come back (binomial, 300 tries: 5 sigma is +-14 %)
    assert 0.35 < len(lossy) / 300 < 0.63, len(lossy)
    assert 0.19 < np.median(lossy) < 0.35, np.median(lossy)  # 2 x 100 ms
    assert relay.dropped[0] > 0 and relay.dropped[1] > 0


def test_namespaces_are_removed(link):
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert link.drone_ns in names
    link.destroy()
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert link.drone_ns not in names and link.gs_ns not in names and link.relay_ns not in names


# --------------------------------------------------------------------------- goal flights (slow)


def short_world(tmp_path: Path, segment_m: tuple[float, float]) -> Path:
    world = generate_world("corridor_L", seed=4, route=["left"], width_range_m=(1.8, 2.0), segment_range_m=segment_m)
    path = tmp_path / "world.yaml"
    save_world(world, path)
    return path


class LinkFlight:
    """`forkpath demo` in the drone namespace, its ground station behind the relay over forkpath's secure link
    (mutual TLS with the demo's keys) to the demo's hub, and an observer (a `viewer` certificate) on the drone's side
    of the link that reports pilot status, position and map ages every 0.1 s."""

    def __init__(
        self,
        tmp_path: Path,
        link: NetnsLink,
        delay_ms: float,
        segment_m: tuple[float, float] = (5.0, 5.5),
        transport: str = "tls",
    ) -> None:
        self.out = tmp_path / "out"
        keys_dir = link_keys(self.out / "keys")  # the demo's own keys folder: it uses these
        self.endpoint = endpoint(transport, link.drone_ip, 7447)
        world = short_world(tmp_path, segment_m)
        demo = [sys.executable, "-m", "common.cli", "demo", "--world", str(world), "--route", "left"]
        demo += ["--out", str(self.out), "--timeout-s", "200", "--groundstation-netns", link.gs_ns]
        demo += ["--groundstation-link", self.endpoint]
        # the drone's preflight wants the heartbeat's one-way latency within 100 ms; this link has `delay` ms, and at
        # 10 % loss a TCP retransmission (200 ms at the least, doubled for each loss in a row) holds back every
        # heartbeat behind a lost segment (and behind the maps on the same connection), which lifts the median of the
        # wait (at 10 % loss and 200 ms delay: 301-504 ms over the demo's 2 s in six flights, 307-616 ms over 5 s in
        # three) and once held back 12 of a 2 s wait's 20 beats past its end: the drill is about the mission, not the
        # preflight, so the wait is 5 s and the latency allowed delay + 1000 ms
        demo += ["--set", f"preflight.link_max_latency_ms={delay_ms + 1000:g}", "--set", "preflight.wait_s=5"]
        self.demo = subprocess.Popen(
            ["ip", "netns", "exec", link.drone_ns, *demo], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.observer = subprocess.Popen(
            ["ip", "netns", "exec", link.drone_ns, sys.executable, "-m", "sim.link_faults", "observe"]
            + ["--connect", self.endpoint, "--keys", str(keys_dir)],
            stdout=subprocess.PIPE,
            stderr=(self.out / "observer.log").open("w"),
            text=True,
        )
        self.lines: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.observer.stdout is not None
        for line in self.observer.stdout:
            self.lines.append(json.loads(line))

    def flown_m(self) -> float:
        track = np.array([ln["ne"] for ln in self.lines if "ne" in ln])
        return float(np.linalg.norm(np.diff(track, axis=0), axis=1).sum()) if len(track) > 1 else 0.0

    def wait(self, pred, timeout_s: float) -> bool:
        until = time.monotonic() + timeout_s
        while time.monotonic() < until and self.demo.poll() is None:
            if pred():
                return True
            time.sleep(0.1)
        return pred()

    def finish(self) -> tuple[str, dict]:
        stdout, _ = self.demo.communicate(timeout=300)
        self.observer.kill()
        self.observer.wait()
        (self.out / "observer.jsonl").write_text("".join(json.dumps(ln) + "\n" for ln in self.lines))
        ages = [a for ln in self.lines for a in ln["map_ages"]]
        if ages:  # shown with -s; the figures in docs/results.md
            print(
                f"map age over {len(ages)} plans: median {np.median(ages):.3f} s, p95 {np.percentile(ages, 95):.3f} s"
            )
        return stdout, json.loads((self.out / "report.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_at_10_percent_loss_and_200_ms_maps_stay_fresh_and_the_mission_completes(tmp_path):
    """Map age as the issue measured it (publication -> the ground station), here even to the moment the planner
    took the map: `forkpath bench link`'s probe with a real ground station; then the whole mission."""
    from groundstation.evaluation.bench_link import simulated_maps

    maps = tmp_path / "maps.npz"
    np.savez_compressed(maps, grids=simulated_maps(n=20))
    opts = LinkBenchOptions((Condition(0.1, 200.0),), ("tls",), window_s=10.0, settle_s=2.0, out=tmp_path / "bench")
    (res,) = run_link_bench(opts, maps)
    assert not res.error, res.error
    assert res.plans_received > 10, res
    assert res.map_age_s["p95"] < 0.5, res.map_age_s
    with NetnsLink() as link, LossyRelay(link, Condition(0.1, 200.0), seed=2) as relay:
        flight = LinkFlight(tmp_path, link, 200.0)
        stdout, report = flight.finish()
        assert relay.dropped[0] > 0 and relay.dropped[1] > 0  # the link was lossy both ways
    assert report["mission_completed"] and report["passed"], stdout
    assert report["collisions"] == 0


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_at_30_percent_loss_the_drone_holds_and_resumes_when_the_link_recovers(tmp_path, link):
    """30 % loss + 200 ms, then the link gone for 2.5 s, then back: through all of it the drone stays in offboard
    and never takes the link-lost action; it holds within pilot.link_hold_s of the last message that got
    through, and flies on to complete the mission once the link is back."""
    hold_s = PilotConfig().link_hold_s
    delay = 0.2
    with LossyRelay(link, Condition(0.0, delay * 1e3), seed=3) as relay:
        flight = LinkFlight(tmp_path, link, delay * 1e3, segment_m=(7.0, 7.5))
        assert flight.wait(lambda: flight.flown_m() > 1.0, 150.0), "the drone never got going"
        n0 = len(flight.lines)
        relay.set(Condition(0.3, delay * 1e3))
        time.sleep(6.0)
        n1, t_cut = len(flight.lines), time.time()
        relay.set(Condition(1.0, delay * 1e3))  # every packet lost
        time.sleep(2.5)
        n2 = len(flight.lines)
        relay.set(Condition(0.0, delay * 1e3))
        stdout, report = flight.finish()
    lossy, cut, after = flight.lines[n0:n1], flight.lines[n1:n2], flight.lines[n2:]
    pilot = [ln["pilot"] for ln in flight.lines[n0:] if "pilot" in ln and ln["pilot"]["state"] == "flying"]
    assert {p["mode"] for p in pilot} == {"OFFBOARD"}
    assert all(p["counters"].get("link_lost", 0) == 0 for p in pilot)
    assert max(ln["speed"] for ln in lossy) > 0.3  # 30 % loss: still flying on fresh plans
    # the last packets in flight arrive up to `delay` after the cut; the pilot's status goes out at 5 Hz
    holds = [ln["pilot"]["stamp_s"] for ln in cut if ln["pilot"]["text"] == "pilot=hold"]
    assert holds, "the pilot never held while the link was gone"
    print(f"link cut: the pilot's first hold status {holds[0] - t_cut:.2f} s later")
    assert holds[0] - t_cut <= delay + hold_s + 0.2 + 0.1, holds[0] - t_cut
    assert min(ln["speed"] for ln in cut) < 0.1  # held: stopped in the air
    stay = np.array(cut[-1]["ne"])
    assert max(float(np.linalg.norm(np.array(ln["ne"]) - stay)) for ln in after) > 0.5  # resumed
    assert report["mission_completed"] and report["passed"], stdout


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_bench_link_stopped_by_a_signal_removes_its_namespaces_and_children(tmp_path, sig):
    before = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout.split())
    bench = subprocess.Popen(
        [sys.executable, "-m", "common.cli", "bench", "link", "--transports", "tls", "--window-s", "5"]
        + ["--out", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    children: set[int] = set()
    until = time.monotonic() + 120.0
    while time.monotonic() < until and len(children) < 2:  # the ground station and the probe are running
        children = {p.pid for p in psutil.Process(bench.pid).children(recursive=True)}
        time.sleep(0.5)
    assert len(children) >= 2, "the bench never started its ground station and probe"
    time.sleep(3.0)
    bench.send_signal(sig)
    _, err = bench.communicate(timeout=30)
    assert bench.returncode == (130 if sig == signal.SIGINT else 143) and "Traceback" not in err, err
    after = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout.split())
    assert not {n for n in after - before if n.startswith("fp")}
    assert not [pid for pid in children if psutil.pid_exists(pid) and psutil.Process(pid).status() != "zombie"]
