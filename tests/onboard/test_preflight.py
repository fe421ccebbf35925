"""`forkpath preflight`: the judgement (one line per check, one FAIL per broken input) and the command as
a user runs it, against the mock autopilot over real MAVSDK/UDP with camera, VIO and ground station on
real Zenoh."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from common.config import AutopilotConfig, TransportConfig, load_config
from common.frames import PoseNED
from common.messages import POSE, SIM_DEPTH, STATUS, DepthFrame, Header, Status, VehicleState
from common.net import free_port
from common.transport import Transport
from onboard.preflight import (
    CONST_POS_MODE,
    POS_HORIZ_REL,
    Observations,
    PreflightProbe,
    judge,
    latencies_ms,
    passed,
)

GOOD_PARAMS = {
    "EKF2_GPS_CTRL": 0.0,
    "EKF2_EV_CTRL": 15.0,
    "EKF2_HGT_REF": 3.0,
    "EKF2_EV_DELAY": 0.0,
    "COM_ARM_WO_GPS": 1.0,
    "COM_OF_LOSS_T": 0.5,
    "COM_OBL_RC_ACT": 4.0,
    "GF_ACTION": 5.0,
    "GF_MAX_HOR_DIST": 20.0,
    "GF_MAX_VER_DIST": 4.0,
}
CFG = load_config(None, [])


def good(now_ns: int) -> Observations:
    return Observations(
        wait_s=2.0,
        depth_frames=60,
        depth_valid_fraction=0.9,
        pose=(now_ns - 20_000_000, PoseNED(1.0, 2.0, -0.1)),
        vio_rate_hz=60.0,
        fc_position_ned_m=(1.02, 2.0, -0.1),
        estimator_flags=POS_HORIZ_REL | 1,
        params=dict(GOOD_PARAMS),
        groundstation_latency_ms=[40.0 + i % 7 for i in range(20)],  # 10 Hz for 2 s
        battery_v=16.2,
    )


def failing(obs: Observations, now_ns: int) -> list[str]:
    return [c.name for c in judge(obs, CFG, now_ns) if c.status == "FAIL"]


def test_all_good_passes_with_one_line_per_check() -> None:
    now = time.time_ns()
    checks = judge(good(now), CFG, now)
    assert passed(checks) and all(c.status == "ok" for c in checks)
    names = [c.name for c in checks]
    assert len(names) == len(set(names)) and {"camera", "pose", "EV fused", "geofence", "battery"} <= set(names)


@pytest.mark.parametrize(
    ("broken", "line"),
    [
        ({"depth_frames": 0}, "camera"),
        ({"depth_wrong_size": 5}, "camera"),
        ({"depth_valid_fraction": 0.0}, "depth"),
        ({"pose": (0, PoseNED(1.0, 2.0, -0.1))}, "pose"),
        ({"vio_rate_hz": 5.0}, "vio rate"),
        ({"fc_position_ned_m": (3.0, 2.0, -0.1)}, "pose vs FC"),
        ({"estimator_flags": CONST_POS_MODE | 1}, "EV fused"),
        ({"estimator_flags": None}, "EV fused"),
        ({"groundstation_latency_ms": []}, "ground station"),
        ({"groundstation_latency_ms": [40.0] * 9}, "ground station"),  # fewer than half the beats came
        ({"groundstation_latency_ms": [150.0] * 20}, "ground station"),  # the link is slower than allowed
        ({"battery_v": 13.0}, "battery"),
    ],
)
def test_each_broken_input_fails_exactly_its_line(broken, line) -> None:
    now = time.time_ns()
    assert failing(replace(good(now), **broken), now) == [line]


def test_the_link_is_judged_by_its_median_latency_over_the_wait_not_one_late_beat() -> None:
    now = time.time_ns()
    lossy = [60.0] * 14 + [900.0] * 3  # a lossy link: a few beats late behind retransmissions, most on time
    assert failing(replace(good(now), groundstation_latency_ms=lossy), now) == []
    beats = [(1_000_000_000 + i * 100_000_000, 1_000_000_000 + i * 100_000_000 - 30_000_000) for i in range(30)]
    got = latencies_ms(beats, 1_500_000_000, 2_500_000_000, 100.0)
    assert len(got) == 10 and all(abs(v - 30.0) < 1e-6 for v in got)  # stamped 1.57 ... 2.47 s


def test_the_beats_counted_are_those_sent_in_the_wait_that_arrive_within_the_latency_allowance() -> None:
    ms = 1_000_000
    stalled = [(2_600 * ms, s * ms) for s in (2_200, 2_300, 2_400)]  # behind a retransmission, out 100 ms after
    before = [(1_050 * ms, 950 * ms)]  # sent before the wait, arrived in it
    too_late = [(2_700 * ms, 2_450 * ms)]  # arrived 200 ms after the wait
    on_time = [((s + 30) * ms, s * ms) for s in range(1_000, 2_200, 100)]
    got = latencies_ms(before + on_time + stalled + too_late, 1_000 * ms, 2_500 * ms, 150.0)
    assert sorted(got) == pytest.approx([30.0] * 12 + [200.0, 300.0, 400.0])


class QuietLink:
    """The flight controller's side of the probe: an indoor-ready autopilot that answers at once."""

    async def get_param(self, name: str, kind: str) -> float:
        return GOOD_PARAMS[name]

    async def next_message(self, name: str, timeout_s: float) -> dict:
        return {"flags": POS_HORIZ_REL | 1}

    async def health(self) -> SimpleNamespace:
        return SimpleNamespace(is_local_position_ok=True)

    async def position_ned(self) -> tuple[float, ...]:
        return (1.0, 2.0, -0.1, 0.0, 0.0)

    async def battery(self) -> tuple[float, float]:
        return (16.2, 0.9)


def test_the_pilots_probe_counts_a_burst_that_lands_after_the_wait() -> None:
    """The ground station's beats of the wait's last 0.6 s held back by a TCP retransmission and let out 0.2 s after
    the wait (10 % loss + 200 ms as `tests/sim/test_link_faults.py` flies it): 4 of 10 beats arrive in the wait,
    all 10 within link_max_latency_ms of its end. The probe waits for them and passes; counting by arrival failed."""
    cfg = load_config(None, ["preflight.wait_s=1.0", "preflight.link_max_latency_ms=500"])
    start: list[int] = []

    def counters() -> dict[str, int]:
        start.append(time.time_ns())
        return {"frames": 30 * len(start), "frames_with_depth": 30 * len(start)}

    def heartbeats() -> list[tuple[int, int]]:
        t0, now, ms = start[0], time.time_ns(), 1_000_000
        beats = []
        for s in range(t0 - 500 * ms, now, 100 * ms):
            arrival = t0 + 1_200 * ms if s > t0 + 350 * ms else s + 30 * ms  # the stall: out at the wait + 0.2 s
            if arrival <= now:
                beats.append((arrival, s))
        return beats

    def pose() -> tuple[int, PoseNED]:
        return (time.time_ns() - 20 * 1_000_000, PoseNED(1.0, 2.0, -0.1))

    checks = asyncio.run(PreflightProbe(cfg, counters, pose, heartbeats).run(QuietLink()))
    link = next(c for c in checks if c.name == "ground station")
    assert link.status == "ok" and link.detail.startswith("10 heartbeats in 1 s"), link.detail
    assert [c.line for c in checks if c.status == "FAIL"] == []


def test_a_missing_or_wrong_parameter_fails_its_own_line() -> None:
    now = time.time_ns()
    obs = good(now)
    obs.params["EKF2_EV_CTRL"] = None
    obs.params["COM_OBL_RC_ACT"] = 0.0
    assert failing(obs, now) == ["param EKF2_EV_CTRL", "param COM_OBL_RC_ACT"]
    checks = {c.name: c for c in judge(obs, CFG, now)}
    assert "missing" in checks["param EKF2_EV_CTRL"].detail
    obs = good(now)
    obs.params["GF_MAX_HOR_DIST"] = 0.0
    assert failing(obs, now) == ["geofence"]


# --------------------------------------------------------------------------- the command against the mock

INDOOR = {
    k: int(v) if k not in ("EKF2_EV_DELAY", "COM_OF_LOSS_T", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST") else v
    for k, v in GOOD_PARAMS.items()
}


class World:
    """The drone's inputs on Zenoh: depth frames (15 Hz), VIO poses of the mock's truth (50 Hz), and the
    ground station's heartbeat (10 Hz); each can be switched off or broken."""

    def __init__(self, hub: Transport, ap) -> None:
        self.hub, self.ap = hub, ap
        self.depth_on = self.pose_on = self.gs_on = True
        self.pose_lag_ns = 0
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._depth, self._pose, self._gs)]
        for t in self.threads:
            t.start()

    def _depth(self) -> None:
        k = 0
        while not self.stop.wait(1 / 15):
            if self.depth_on:
                img = np.full((240, 424), 2000, np.uint16)
                self.hub.publish(
                    SIM_DEPTH, DepthFrame(Header("drone1", k, time.time_ns()), img, 210, 210, 211, 119, 0.001)
                )
                k += 1

    def _pose(self) -> None:
        k = 0
        while not self.stop.wait(1 / 50):
            if self.pose_on:
                p, v, q, stamp = self.ap.true_state()
                self.hub.publish(POSE, VehicleState(Header("drone1", k, time.time_ns() - self.pose_lag_ns), p, v, q))
                k += 1

    def _gs(self) -> None:
        k = 0
        while not self.stop.wait(0.1):
            if self.gs_on:
                self.hub.publish(
                    STATUS, Status(Header("groundstation", k, time.time_ns()), "groundstation", "planning")
                )
                k += 1


def preflight(zenoh_port: int, mav_port: int, *extra: str) -> subprocess.CompletedProcess[str]:
    args = [
        sys.executable, "-m", "common.cli", "preflight", "--depth", "sim",
        "--url", f"udpin://127.0.0.1:{mav_port}",
        "--set", f'transport.connect=["tcp/127.0.0.1:{zenoh_port}"]',
        "--set", "camera.width_px=424", "--set", "camera.height_px=240",
        "--set", "preflight.wait_s=1.0", *extra,
    ]  # fmt: skip
    return subprocess.run(args, capture_output=True, text=True, timeout=60, env=os.environ.copy())


def fails(proc: subprocess.CompletedProcess[str]) -> list[str]:
    return [line for line in proc.stdout.splitlines() if line.startswith("FAIL")]


@pytest.mark.timeout(240)
def test_preflight_command_against_the_mock() -> None:
    from sim.autopilot import MockAutopilot

    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    hub = Transport(TransportConfig(listen=[f"tcp/127.0.0.1:{zport}"], drone_id="drone1"))
    ap = MockAutopilot(AutopilotConfig(onboard_port=mport), params={**INDOOR, "EKF2_NOAID_TOUT": 500_000})
    ap.start()
    world = World(hub, ap)
    try:
        ok = preflight(zport, mport)
        assert ok.returncode == 0, ok.stdout + ok.stderr
        assert "preflight: PASS" in ok.stdout and not fails(ok)
        assert any(line.startswith("ok   EV fused") for line in ok.stdout.splitlines())

        world.depth_on = False  # no camera frames
        proc = preflight(zport, mport)
        assert proc.returncode == 1 and [f.split()[1] for f in fails(proc)] == ["camera"], proc.stdout
        world.depth_on = True

        world.pose_lag_ns = 2_000_000_000  # a stale VIO: 2 s old poses; the bridge forwards none, so EV goes too
        proc = preflight(zport, mport)
        assert proc.returncode == 1 and any(f.startswith("FAIL pose ") for f in fails(proc)), proc.stdout
        world.pose_lag_ns = 0

        time.sleep(0.6)  # EKF2_NOAID_TOUT 0.5 s: nobody forwards the VIO now
        proc = preflight(zport, mport, "--vio", "none")  # EV not fused (no forwarder running)
        assert proc.returncode == 1 and [f.split()[1] for f in fails(proc)] == ["EV"], proc.stdout

        ap.params.set("COM_OBL_RC_ACT", 0)  # a parameter not set for indoor offboard
        proc = preflight(zport, mport)
        assert proc.returncode == 1 and [f.split()[2] for f in fails(proc)] == ["COM_OBL_RC_ACT"], proc.stdout
        fixed = preflight(zport, mport, "--fix")
        assert "fix  set COM_OBL_RC_ACT=4" in fixed.stdout and fixed.returncode == 0, fixed.stdout
        assert ap.params["COM_OBL_RC_ACT"] == 4
    finally:
        world.stop.set()
        ap.stop()
        hub.close()


@pytest.mark.parametrize("url", ["bogus://x", "serial:///dev/ttyNOSUCHDEVICE:921600"])
def test_preflight_bad_or_absent_connection_is_one_line(capsys, url) -> None:
    """A real flight controller on USB is `serial:///dev/ttyACM0:921600`; without one, one clear line."""
    from common.cli import main

    assert main(["preflight", "--depth", "sim", "--url", url, "--vio", "none"]) == 2
    err = capsys.readouterr().err
    assert f"forkpath preflight: error: cannot open MAVSDK connection {url}" in err and "Traceback" not in err
