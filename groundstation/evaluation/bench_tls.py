"""`forkpath bench tls`: what mutual TLS costs on the map round trip, against plain TCP, in one run.

A drone-side session listens on 127.0.0.1 and a ground-station session connects, as the nodes do
(common.transport); the drone publishes a 128 x 128 `LocalMap` and the ground station answers each one
with a `Proposals` naming it. The round trip is the drone's clock from publishing the map to receiving
the answer. The two links are measured in alternating blocks in the same process, so load on the machine
falls on both alike; the figure is the ratio of their medians.
"""

from __future__ import annotations

import operator
import tempfile
import threading
import time
from dataclasses import dataclass
from functools import partial

import numpy as np

from common import keys
from common.config import TransportConfig
from common.messages import MAP, PROPOSALS, Header, LocalMap, Proposals
from common.net import free_port
from common.transport import Transport

ROWS = COLS = 128  # the paper's input size (map.rows x map.cols): 64 KiB of grid


@dataclass
class LinkTimes:
    round_trip_ms: dict[str, list[float]]  # security -> round trips

    def median_ms(self, security: str) -> float:
        return float(np.median(self.round_trip_ms[security]))

    def p95_ms(self, security: str) -> float:
        return float(np.percentile(self.round_trip_ms[security], 95))

    @property
    def ratio(self) -> float:
        return self.median_ms("mtls") / self.median_ms("none")


def _map(seq: int) -> LocalMap:
    grid = np.zeros((4, ROWS, COLS), np.uint8)
    grid[2] = 1
    return LocalMap(Header("drone1", seq, time.time_ns()), grid, 0.05, 0.0, 0.0, 0.0, -1.0)


def _block(security: str, keys_dir: str, n: int, timeout_s: float = 2.0) -> list[float]:
    port = free_port()
    kd = keys_dir if security == "mtls" else ""
    drone = Transport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], keys_dir=kd, security=security))
    gs = Transport(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], keys_dir=kd, security=security), "groundstation")
    wp = np.zeros((1, 4, 2), np.float32)
    answered: dict[int, int] = {}
    cond = threading.Condition()

    def answer(m: LocalMap) -> None:
        gs.publish(
            PROPOSALS,
            Proposals(
                Header("drone1", m.header.seq, time.time_ns()),
                m.header.seq,
                wp,
                wp,
                np.ones(1, np.float32),
                0,
                0.0,
                -1.0,
            ),
        )

    def received(p: Proposals) -> None:
        with cond:
            answered[p.map_seq] = time.perf_counter_ns()
            cond.notify_all()

    gs.subscribe(MAP, answer)
    drone.subscribe(PROPOSALS, received)
    out: list[float] = []
    try:
        seq = 0
        warm_until = time.monotonic() + 10.0  # routes appear asynchronously: the first answer starts the block
        while time.monotonic() < warm_until and not answered:
            seq += 1
            drone.publish(MAP, _map(seq))
            time.sleep(0.05)
        if not answered:
            raise RuntimeError(f"no answer over the {security} link")
        for _ in range(n):
            seq += 1
            t0 = time.perf_counter_ns()
            drone.publish(MAP, _map(seq))
            with cond:
                if cond.wait_for(partial(operator.contains, answered, seq), timeout_s):
                    out.append((answered[seq] - t0) * 1e-6)
            time.sleep(0.01)  # 10 ms apart: latency, not throughput
    finally:
        gs.close()
        drone.close()
    return out


def measure(n: int = 200, blocks: int = 4) -> LinkTimes:
    """n round trips per link, in `blocks` alternating blocks of each."""
    times: dict[str, list[float]] = {"none": [], "mtls": []}
    with tempfile.TemporaryDirectory() as d:
        keys.init(d)
        for _ in range(blocks):
            for security in ("none", "mtls"):
                times[security] += _block(security, d, max(1, n // blocks))
    return LinkTimes(times)


def report(t: LinkTimes) -> str:
    n = {s: len(v) for s, v in t.round_trip_ms.items()}
    return (
        f"map round trip on loopback ({ROWS}x{COLS} map out, proposals back): plain TCP median "
        f"{t.median_ms('none'):.2f} ms (p95 {t.p95_ms('none'):.2f}, n={n['none']}), mutual TLS median "
        f"{t.median_ms('mtls'):.2f} ms (p95 {t.p95_ms('mtls'):.2f}, n={n['mtls']}): mTLS / TCP = {t.ratio:.2f}"
    )
