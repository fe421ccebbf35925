"""The Wi-Fi link under faults: network namespaces joined by the lossy relay (sim.link_faults), real Zenoh through
it, and the goal flights: `forkpath demo` with the ground station in its own namespace behind the relay.

Skipped, with the reason, where namespaces cannot be built (not root, no `ip`)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sim.link_faults import (
    CLEAN,
    Condition,
    LinkUnavailable,
    LossyRelay,
    NetnsLink,
    check_available,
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
import json, socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(0.05)
sent, rtts = int(sys.argv[2]), {}
for i in range(sent):
    s.sendto(i.to_bytes(4, "big") + time.monotonic().hex().encode(), (sys.argv[1], 9999))
    time.sleep(0.005)
until = time.monotonic() + 2.0
while time.monotonic() < until:
    try:
        data = s.recv(65536)
    except TimeoutError:
        continue
    rtts[int.from_bytes(data[:4], "big")] = time.monotonic() - float.fromhex(data[4:].decode())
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


def short_world(tmp_path: Path) -> Path:
    world = generate_world("corridor_L", seed=4, route=["left"], width_range_m=(1.8, 2.0), segment_range_m=(5.0, 5.5))
    path = tmp_path / "world.yaml"
    save_world(world, path)
    return path


class LinkFlight:
    """`forkpath demo` in the drone namespace, its ground station behind the relay over Zenoh UDP, and an
    observer on the drone's side of the link that reports pilot status, position and map ages every 0.1 s."""

    def __init__(self, tmp_path: Path, link: NetnsLink) -> None:
        self.out = tmp_path / "out"
        self.endpoint, observer = f"udp/{link.drone_ip}:7447", f"udp/{link.drone_ip}:7448"
        demo = [sys.executable, "-m", "common.cli", "demo", "--world", str(short_world(tmp_path)), "--route", "left"]
        demo += ["--out", str(self.out), "--timeout-s", "200", "--groundstation-netns", link.gs_ns]
        demo += ["--groundstation-link", f"{self.endpoint},{observer}"]
        self.demo = subprocess.Popen(
            ["ip", "netns", "exec", link.drone_ns, *demo], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.observer = subprocess.Popen(
            ["ip", "netns", "exec", link.drone_ns, sys.executable, "-m", "sim.link_faults", "observe"]
            + ["--connect", self.endpoint, "--listen", observer],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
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
        return stdout, json.loads((self.out / "report.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_mission_completes_at_10_percent_loss_and_200_ms(tmp_path, link):
    with LossyRelay(link, Condition(0.1, 200.0), seed=2) as relay:
        flight = LinkFlight(tmp_path, link)
        stdout, report = flight.finish()
        assert relay.dropped[0] > 0 and relay.dropped[1] > 0  # the link was lossy both ways
    assert report["mission_completed"] and report["passed"], stdout
    assert report["collisions"] == 0
    ages = [a for ln in flight.lines for a in ln["map_ages"]]
    assert len(ages) > 50
    assert np.percentile(ages, 95) < 0.5, (np.median(ages), np.percentile(ages, 95))


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_at_30_percent_loss_the_drone_holds_and_resumes_when_the_link_recovers(tmp_path, link):
    with LossyRelay(link, Condition(0.0, 200.0), seed=3) as relay:
        flight = LinkFlight(tmp_path, link)
        assert flight.wait(lambda: flight.flown_m() > 1.5, 150.0), "the drone never got going"
        n_before = len(flight.lines)
        relay.set(Condition(0.3, 200.0))
        bad_until = time.monotonic() + 10.0
        while time.monotonic() < bad_until:
            time.sleep(0.1)
        relay.set(Condition(0.0, 200.0))
        n_bad = len(flight.lines)
        stdout, report = flight.finish()
    before, bad, after = flight.lines[:n_before], flight.lines[n_before:n_bad], flight.lines[n_bad:]
    holds = [ln["pilot"]["counters"].get("link_hold", 0) for ln in (before[-1], bad[-1])]
    assert holds[1] > holds[0], "the pilot never held on the lossy link"
    # holding safely: stopped in the air, in offboard all along, never landing or losing the link for good
    assert min(ln["speed"] for ln in bad) < 0.1
    assert {ln["pilot"]["mode"] for ln in bad if "pilot" in ln} == {"OFFBOARD"}
    assert all(ln["pilot"]["counters"].get("link_lost", 0) == 0 for ln in bad if "pilot" in ln)
    # the hold is the heartbeat timeout's (its timing, pilot.link_hold_s: tests/onboard/test_pilot.py)
    # resumed: moving again once the link is back, and the mission completes
    assert max(ln.get("speed", 0.0) for ln in after) > 0.3
    assert report["mission_completed"] and report["passed"], stdout
