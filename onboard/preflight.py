"""`forkpath preflight`: is this drone ready to fly indoors? One line per check, exit 1 if one fails.

Checks (pure: `judge()` turns `Observations` into `Check`s; the collectors gather them):
- camera: depth frames arrive at >= preflight.camera_min_fps at camera.width_px x camera.height_px;
- depth: the frames hold data (a covered or blinded camera gives frames of zeros);
- pose: the newest VIO pose is younger than preflight.pose_max_age_s; its rate >= vio.min_rate_hz;
- pose vs FC: the VIO position and the flight controller's estimate agree within pose_max_diff_m;
- EV fused: ESTIMATOR_STATUS says the horizontal position is valid, relative only (no GPS), not
  in constant-position mode: EKF2 is fusing the forwarded VIO;
- parameters: the PX4 parameters below (`INDOOR_PARAMS`), one line each; `--fix` sets the wrong
  ones through MAVSDK Param and reads them back;
- geofence: GF_ACTION acts and a distance or height limit is set;
- ground station: at least half of the heartbeats (`status` from node `groundstation`, HEARTBEAT_HZ) it
  stamped during the wait arrive, each within preflight.link_max_latency_ms of the wait's end, with a median
  one-way latency (arrival minus its stamp) within preflight.link_max_latency_ms (host clocks must be
  synchronised, e.g. chrony). The median over the wait, not the newest beat alone: on a lossy link one late
  beat says little, and in flight the pilot holds whenever the heartbeat is silent for pilot.link_hold_s;
- battery: voltage >= preflight.battery_min_v.

The pilot (onboard/flight.py) runs the same checks before it arms when `preflight.required` is true
(the default) and refuses to take off while one fails.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args
from common.config import Config
from common.frames import PoseNED
from common.messages import HEARTBEAT_HZ

# ESTIMATOR_STATUS flags (MAVLink ESTIMATOR_STATUS_FLAGS)
POS_HORIZ_REL, POS_HORIZ_ABS, CONST_POS_MODE = 8, 16, 128


@dataclass(frozen=True)
class ParamRule:
    name: str
    kind: str  # 'i' INT32, 'f' REAL32
    ok: Callable[[float], bool]
    fix: float
    why: str


# PX4 parameters for offboard flight on external vision indoors (PX4 "Using Vision or Motion Capture
# Systems", EKF2 and commander parameter references).
INDOOR_PARAMS: tuple[ParamRule, ...] = (
    ParamRule("EKF2_GPS_CTRL", "i", lambda v: v == 0, 0, "no GNSS indoors: position from vision only"),
    ParamRule("EKF2_EV_CTRL", "i", lambda v: int(v) & 9 == 9, 15, "fuse VIO horizontal position and yaw (15: all)"),
    ParamRule("EKF2_HGT_REF", "i", lambda v: v in (2, 3), 3, "height from vision (3) or a range sensor (2)"),
    ParamRule("EKF2_EV_DELAY", "f", lambda v: 0 <= v <= 300, 0, "VIO latency to the IMU, ms (measure it)"),
    ParamRule("COM_ARM_WO_GPS", "i", lambda v: v == 1, 1, "allow arming without GNSS"),
    ParamRule("COM_OF_LOSS_T", "f", lambda v: 0 < v <= 1.0, 0.5, "offboard setpoints lost after this, s"),
    ParamRule("COM_OBL_RC_ACT", "i", lambda v: v in (4, 5), 4, "offboard lost: land (4) or hold (5)"),
)
FENCE_PARAMS: tuple[ParamRule, ...] = (
    ParamRule("GF_ACTION", "i", lambda v: v != 0, 5, "geofence breach: act (5 land, 2 hold)"),
    ParamRule("GF_MAX_HOR_DIST", "f", lambda v: v > 0, 20, "stay within this of home, m"),
    ParamRule("GF_MAX_VER_DIST", "f", lambda v: v > 0, 4, "stay below this height, m"),
)


@dataclass
class Observations:
    """What the collectors saw during preflight.wait_s."""

    wait_s: float = 0.0
    depth_frames: int = 0
    depth_wrong_size: int = 0
    depth_valid_fraction: float = math.nan  # share of usable depth (pixels with data, or frames the mapper used)
    pose: tuple[int, PoseNED] | None = None  # newest VIO pose, host wall-clock stamp
    vio_rate_hz: float | None = None
    fc_position_ned_m: tuple[float, float, float] | None = None
    estimator_flags: int | None = None
    params: dict[str, float | None] = field(default_factory=dict)  # None = the autopilot has no such parameter
    groundstation_latency_ms: list[float] = field(default_factory=list)  # per heartbeat in the wait: arrival - stamp
    battery_v: float | None = None


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # "ok", "FAIL", "skip"
    detail: str

    @property
    def line(self) -> str:
        return f"{self.status:<4} {self.name:<16} {self.detail}"


def judge(obs: Observations, cfg: Config, now_ns: int | None = None) -> list[Check]:
    now = time.time_ns() if now_ns is None else now_ns
    pf = cfg.preflight
    out: list[Check] = []

    def add(name: str, ok: bool, detail: str) -> None:
        out.append(Check(name, "ok" if ok else "FAIL", detail))

    fps = obs.depth_frames / obs.wait_s if obs.wait_s > 0 else 0.0
    size = f"{cfg.camera.width_px}x{cfg.camera.height_px}"
    if obs.depth_frames == 0:
        add("camera", False, f"no depth frames in {obs.wait_s:.1f} s (is the camera connected and streaming?)")
    elif obs.depth_wrong_size:
        add("camera", False, f"{obs.depth_wrong_size} of {obs.depth_frames} frames are not {size} (camera.*_px)")
    else:
        add("camera", fps >= pf.camera_min_fps, f"{fps:.1f} fps at {size} (want >= {pf.camera_min_fps:g})")
    if obs.depth_frames == 0:
        out.append(Check("depth", "skip", "no frames"))
    else:
        frac = obs.depth_valid_fraction
        add("depth", frac >= 0.2, f"{frac:.0%} usable depth (want >= 20%; lens covered or blinded?)")
    if obs.pose is None:
        add("pose", False, "no VIO pose received (is the VIO publishing `pose`?)")
    else:
        age_s = (now - obs.pose[0]) * 1e-9
        add("pose", age_s <= pf.pose_max_age_s, f"newest VIO pose {age_s:.2f} s old (want <= {pf.pose_max_age_s:g})")
    if obs.vio_rate_hz is not None:
        add(
            "vio rate",
            obs.vio_rate_hz >= cfg.vio.min_rate_hz,
            f"{obs.vio_rate_hz:.0f} Hz (want >= {cfg.vio.min_rate_hz:g}; PX4 wants 30-50)",
        )
    if obs.pose is None or obs.fc_position_ned_m is None:
        out.append(Check("pose vs FC", "skip", "needs both a VIO pose and the flight controller's position"))
    else:
        p = obs.pose[1]
        diff = math.dist((p.north_m, p.east_m, p.down_m), obs.fc_position_ned_m)
        add("pose vs FC", diff <= pf.pose_max_diff_m, f"VIO and flight controller differ by {diff:.2f} m")
    flags = obs.estimator_flags
    if flags is None:
        add("EV fused", False, "no ESTIMATOR_STATUS from the flight controller")
    elif flags & POS_HORIZ_ABS:
        add("EV fused", False, "the position comes from GNSS, not from vision (EKF2_GPS_CTRL)")
    else:
        fused = bool(flags & POS_HORIZ_REL) and not flags & CONST_POS_MODE
        add("EV fused", fused, f"EKF2 {'fuses' if fused else 'does not fuse'} external vision (flags {flags:#x})")
    for rule in INDOOR_PARAMS:
        value = obs.params.get(rule.name)
        if value is None:
            add(f"param {rule.name}", False, f"missing on the flight controller ({rule.why})")
        else:
            add(f"param {rule.name}", rule.ok(value), f"= {value:g} ({rule.why}; --fix sets {rule.fix:g})")
    fence = {r.name: obs.params.get(r.name) for r in FENCE_PARAMS}
    if any(v is None for v in fence.values()):
        add("geofence", False, "GF_ACTION / GF_MAX_HOR_DIST / GF_MAX_VER_DIST missing on the flight controller")
    else:
        bad = [r.name for r in FENCE_PARAMS if not r.ok(float(fence[r.name] or 0.0))]
        add("geofence", not bad, "set" if not bad else f"{', '.join(bad)} not set (--fix sets them)")
    expected = HEARTBEAT_HZ * obs.wait_s
    beats = obs.groundstation_latency_ms
    if not beats:
        add("ground station", False, "no ground-station heartbeat (is `forkpath groundstation` running?)")
    else:
        latency_ms = float(np.median(beats))
        add(
            "ground station",
            len(beats) >= 0.5 * expected and 0 <= latency_ms <= pf.link_max_latency_ms,
            f"{len(beats)} heartbeats in {obs.wait_s:g} s (want >= {0.5 * expected:.0f}), one-way latency median "
            f"{latency_ms:.0f} ms (want <= {pf.link_max_latency_ms:g})",
        )
    if obs.battery_v is None or not math.isfinite(obs.battery_v):
        add("battery", False, "no battery voltage from the flight controller")
    else:
        add("battery", obs.battery_v >= pf.battery_min_v, f"{obs.battery_v:.1f} V (want >= {pf.battery_min_v:g})")
    return out


def passed(checks: list[Check]) -> bool:
    return all(c.status != "FAIL" for c in checks)


# --------------------------------------------------------------------------- collecting from the autopilot


async def read_autopilot(link: Any, obs: Observations, timeout_s: float) -> None:
    """Parameters, ESTIMATOR_STATUS, local position and battery from the flight controller."""
    from onboard.mavsdk_link import MavsdkLinkError

    for rule in (*INDOOR_PARAMS, *FENCE_PARAMS):
        try:
            obs.params[rule.name] = await asyncio.wait_for(link.get_param(rule.name, rule.kind), timeout_s)
        except (MavsdkLinkError, TimeoutError):
            obs.params[rule.name] = None
    status = await link.next_message("ESTIMATOR_STATUS", timeout_s)
    obs.estimator_flags = int(status["flags"]) if status and "flags" in status else None
    try:
        if (await asyncio.wait_for(link.health(), timeout_s)).is_local_position_ok and obs.estimator_flags:
            n, e, d, _, _ = await asyncio.wait_for(link.position_ned(), timeout_s)
            obs.fc_position_ned_m = (n, e, d)
    except (MavsdkLinkError, TimeoutError):
        obs.fc_position_ned_m = None
    try:
        obs.battery_v = (await asyncio.wait_for(link.battery(), timeout_s))[0]
    except (MavsdkLinkError, TimeoutError):
        obs.battery_v = None


async def fix_params(link: Any, obs: Observations) -> list[str]:
    """Set every wrong or missing parameter to its fix value; returns what was set."""
    done = []
    for rule in (*INDOOR_PARAMS, *FENCE_PARAMS):
        value = obs.params.get(rule.name)
        if value is not None and rule.ok(value):
            continue
        await link.set_param(rule.name, rule.kind, rule.fix)
        done.append(f"{rule.name}={rule.fix:g}")
    return done


def latencies_ms(heartbeats: list[tuple[int, int]], start_ns: int, end_ns: int, late_ms: float) -> list[float]:
    """One-way latencies (arrival - stamp, ms) of the heartbeats the ground station sent between start and end
    that arrived within late_ms of the end. The beats sent in the wait, not those that arrived in it: over TCP a
    retransmission holds back every beat behind a lost segment, and a burst that lands just after the wait is a
    late link (the latency's median judges that), not a silent one."""
    last_ns = end_ns + int(late_ms * 1e6)
    return [(a - s) * 1e-6 for a, s in heartbeats if start_ns <= s <= end_ns and start_ns <= a <= last_ns]


async def sleep_until_late_beats(start_ns: int, wait_s: float, late_ms: float) -> None:
    """Wait until the beats sent in the wait have had late_ms to arrive (see latencies_ms)."""
    left_s = (start_ns + int(wait_s * 1e9) - time.time_ns()) * 1e-9 + late_ms * 1e-3
    if left_s > 0:
        await asyncio.sleep(left_s)


class PreflightProbe:
    """The checks as the pilot runs them before arming, from the running onboard node's own inputs."""

    def __init__(
        self,
        cfg: Config,
        counters: Callable[[], dict[str, int]],
        latest_pose: Callable[[], tuple[int, PoseNED] | None],
        heartbeats: Callable[[], list[tuple[int, int]]],
        bridge: Any = None,
    ) -> None:
        self.cfg = cfg
        self.counters = counters
        self.latest_pose = latest_pose
        self.heartbeats = heartbeats  # (arrival, stamp) ns of the newest accepted ground-station heartbeats
        self.bridge = bridge

    async def run(self, link: Any) -> list[Check]:
        obs = Observations(wait_s=self.cfg.preflight.wait_s)
        before, start_ns = self.counters(), time.time_ns()
        await asyncio.sleep(obs.wait_s)
        after = self.counters()

        def delta(key: str) -> int:
            return int(after.get(key, 0)) - int(before.get(key, 0))

        obs.depth_frames = delta("frames") + delta("frames_dropped_slow_consumer")
        obs.depth_wrong_size = delta("frames_wrong_size")
        obs.depth_valid_fraction = delta("frames_with_depth") / max(delta("frames"), 1)
        await read_autopilot(link, obs, 3.0)
        late_ms = self.cfg.preflight.link_max_latency_ms
        await sleep_until_late_beats(start_ns, obs.wait_s, late_ms)
        obs.pose = self.bridge.latest() if self.bridge is not None else self.latest_pose()  # after: ages are now
        obs.vio_rate_hz = self.bridge.rate_hz() if self.bridge is not None else None
        end_ns = start_ns + int(obs.wait_s * 1e9)
        obs.groundstation_latency_ms = latencies_ms(self.heartbeats(), start_ns, end_ns, late_ms)
        return judge(obs, self.cfg)


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url",
        help="MAVSDK connection to the flight controller (default pilot.mavsdk_url), "
        "e.g. serial:///dev/ttyACM0:921600 or udpin://0.0.0.0:14540",
    )
    parser.add_argument("--depth", choices=("realsense", "sim"), default="realsense", help="depth source to check")
    parser.add_argument(
        "--vio",
        choices=("zenoh", "none"),
        default="zenoh",
        help="zenoh: take the VIO from `pose` and forward it to the flight controller while checking; "
        "none: something else forwards it",
    )
    parser.add_argument("--fix", action="store_true", help="set the wrong PX4 parameters through MAVSDK Param")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from common.transport import Transport

    url = args.url or cfg.pilot.mavsdk_url
    transport = Transport(cfg.transport)
    try:
        checks = asyncio.run(_preflight(cfg, args, transport, url))
    finally:
        transport.close()
    for c in checks:
        print(c.line, flush=True)
    ok = passed(checks)
    print(f"preflight: {'PASS' if ok else 'FAIL'}", flush=True)
    return 0 if ok else 1


async def _preflight(cfg: Config, args: argparse.Namespace, transport: Any, url: str) -> list[Check]:
    from common.messages import POSE, STATUS, Status, VehicleState
    from onboard.mavsdk_link import MavsdkLink, MavsdkLinkError
    from onboard.pose_sources import pose_from_state
    from onboard.vio_bridge import VioBridge, forward_vio

    depth = _open_depth(cfg, args, transport)
    obs = Observations(wait_s=cfg.preflight.wait_s)
    bridge = VioBridge(cfg.vio)
    gs: list[tuple[int, int]] = []

    latest_pose: list[tuple[int, PoseNED] | None] = [None]

    def on_pose(msg: VehicleState) -> None:
        pose = pose_from_state(msg)
        latest_pose[0] = (msg.header.stamp_ns, pose)
        v = msg.velocity_ned_m_s
        bridge.on_pose(msg.header.stamp_ns, pose, (float(v[0]), float(v[1]), float(v[2])))

    def on_gs(msg: Status) -> None:
        if msg.node == "groundstation":
            gs.append((time.time_ns(), msg.header.stamp_ns))

    transport.subscribe(POSE, on_pose)
    transport.subscribe(STATUS, on_gs, drone_id="groundstation")
    link = MavsdkLink(url)
    try:
        await link.connect(timeout_s=10.0)
    except MavsdkLinkError as exc:
        depth.close()
        raise UserError(str(exc)) from None
    forward = asyncio.create_task(forward_vio(link, bridge)) if args.vio == "zenoh" else None
    try:
        fractions: list[float] = []
        start_ns, end = time.time_ns(), time.monotonic() + cfg.preflight.wait_s
        while time.monotonic() < end:
            sample = await asyncio.to_thread(depth.read, 0.2)
            if sample is None:
                continue
            obs.depth_frames += 1
            if sample.depth.shape != (cfg.camera.height_px, cfg.camera.width_px):
                obs.depth_wrong_size += 1
            fractions.append(float(np.count_nonzero(sample.depth)) / max(sample.depth.size, 1))
        obs.depth_frames += int(depth.counters.get("frames_dropped_slow_consumer", 0))  # arrived, not read
        obs.depth_valid_fraction = float(np.median(fractions)) if fractions else math.nan
        await read_autopilot(link, obs, 3.0)
        if args.fix:
            for item in await fix_params(link, obs):
                print(f"fix  set {item}", flush=True)
            await read_autopilot(link, obs, 3.0)
        late_ms = cfg.preflight.link_max_latency_ms
        await sleep_until_late_beats(start_ns, obs.wait_s, late_ms)
        # read last, so the ages judged are the ages now
        obs.pose = latest_pose[0]
        obs.vio_rate_hz = bridge.rate_hz() if args.vio == "zenoh" else None
        obs.groundstation_latency_ms = latencies_ms(gs, start_ns, start_ns + int(obs.wait_s * 1e9), late_ms)
        return judge(obs, cfg)
    finally:
        if forward is not None:
            forward.cancel()
        depth.close()
        await link.close()


def _open_depth(cfg: Config, args: argparse.Namespace, transport: Any) -> Any:
    from onboard.depth_sources import DepthSourceError, LiveDepthSource, ZenohDepthSource

    try:
        return ZenohDepthSource(transport) if args.depth == "sim" else LiveDepthSource(cfg.camera)
    except DepthSourceError as exc:
        raise UserError(str(exc)) from None
