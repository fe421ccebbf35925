"""A flight in one process on one simulated clock, the same every time: for regression tests and diagnosis.

The world's depth camera -> the onboard mapper -> the ground station's planner and policy (their answer delayed by
a fixed latency, one map at a time, as a busy ground station answers) -> the pilot -> the mock autopilot's
dynamics (PX4's cascaded position and velocity loops, `sim.autopilot.dynamics`). No transport, MAVLink, threads or
noise: the machine's load changes nothing, so a contact seen once is seen every time on that machine (the
networks' floats follow the CPU's vector instructions, which OpenVINO picks its kernels by: on another kind of CPU
the same flight may fly a few centimetres differently). What it leaves out (the link, MAVSDK, the estimator, VIO
noise, real timing) is what `forkpath demo` and `forkpath bench flights` fly; `forkpath bench flights
--lockstep-ms L` flies the benchmark's worlds this way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config
from common.frames import PoseNED, body_from_camera
from common.messages import Header, LocalMap, Proposals, RouteChoice
from groundstation.flight.node import ned_to_waypoints, waypoints_to_ned
from groundstation.flight.planner import Planner
from groundstation.flight.policy import PolicyParams, PolicyState, choose, policy_clearance_m, usable_proposals
from onboard.mapper import Mapper
from onboard.pilot import Pilot
from sim.autopilot.dynamics import Limits, RigidState, Target, step
from sim.autopilot.params import Params
from sim.demo import HEADING_PERIOD_S, goal_heading_rad, repointed_heading_rad
from sim.depth_camera import DepthCamera
from sim.flight_report import (
    FlightLog,
    goal_gate,
    junction_decisions,
    mission_goal_ne,
    route_length_m,
    score_flight,
    write_picture,
)
from sim.world import World

DYNAMICS_STEP_S = 0.005
AIRFRAME_RADIUS_M = 0.15  # a contact: the vehicle's centre closer than this to an obstacle (as the demo judges)


@dataclass
class _Planned:
    due_s: float  # when the answer reaches the pilot
    proposals: Proposals


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def fly(
    world: World, cfg: Config, latency_s: float = 0.15, timeout_s: float = 120.0, out: Path | None = None
) -> dict[str, Any]:
    """Fly `world` along its route; the demo's report (completed, collisions, clearance, junctions, speed) plus the
    vehicle's distance from its setpoint (`tracking_m`: median, p95, max) and off their path (`off_path_max_m`, the
    pilot's own measure: lagging along the path is not off it). With `out`, report.png beside it."""
    camera = DepthCamera(world, cfg.camera, body_from_camera(cfg.camera.pitch_rad), nthreads=1)
    mapper = Mapper(cfg.map, body_from_camera(cfg.camera.pitch_rad))
    planner = Planner.from_config(cfg, device="cpu", threads=1)  # one core per flight, the same flight anywhere
    params = PolicyParams(drone_radius_m=cfg.pilot.drone_radius_m)
    route: list[RouteChoice] = list(world.route)  # type: ignore[arg-type]
    policy = PolicyState(route=route, route_given=bool(route))
    heading = goal_heading_rad(world)
    height_m = cfg.map.flight_height_m
    s = world.start
    goal_ne = mission_goal_ne(world)
    if heading is not None:  # the operator points at the goal, and knows how far it is (as the demo's operator)
        policy.point(heading, float(np.hypot(goal_ne[0] - s.north_m, goal_ne[1] - s.east_m)))
    # in the air at the flight height (the takeoff is the demo's business)
    state = replace(RigidState.at_rest(np.array([s.north_m, s.east_m, -height_m]), s.yaw_rad), ground_down_m=0.0)
    state = replace(state, on_ground=False)
    limits = Limits.from_params(Params())
    pilot = Pilot(cfg.pilot, -height_m, np.array([s.north_m, s.east_m]), s.yaw_rad, 0)
    flight = FlightLog(gate=goal_gate(world, height_m))
    rng = np.random.default_rng(cfg.sim.seed)  # the camera noise: sim.seed, as in the simulator process
    target = Target(position_ned_m=state.position_ned_m.copy(), yaw_rad=s.yaw_rad)
    queued: LocalMap | None = None
    answers: list[_Planned] = []
    errors_m: list[float] = []
    busy_until_s = next_frame_s = next_map_s = next_setpoint_s = 0.0
    next_heading_s = HEADING_PERIOD_S
    map_seq = plan_seq = 0
    t_s = 0.0
    while t_s < timeout_s and not flight.reached_gate:
        if t_s >= next_frame_s:
            next_frame_s += 1.0 / cfg.camera.fps
            q = state.q_wxyz
            north, east, down = (float(x) for x in state.position_ned_m)
            pose = PoseNED(north, east, down, (float(q[0]), float(q[1]), float(q[2]), float(q[3])))
            mapper.integrate(camera.render(pose, rng), camera.intrinsics, pose)
            if t_s >= next_map_s:
                next_map_s += 1.0 / cfg.map.publish_hz
                map_seq += 1
                queued = mapper.local_map(pose, Header("drone1", map_seq, _ns(t_s)))
                pilot.on_map(queued, _ns(t_s))
        if queued is not None and t_s >= busy_until_s:  # the ground station takes the newest map when free
            m, queued = queued, None
            waypoints, scores, _ = planner.propose(m.grid[None])
            clearance_m = policy_clearance_m(m, params.hidden_side_m)
            wp_ne, valid = usable_proposals(waypoints_to_ned(waypoints[0], m), m, params, clearance_m)
            chosen = choose(policy, m, ned_to_waypoints(wp_ne, m), wp_ne, scores[0], params, valid, clearance_m)
            plan_seq += 1
            p = Proposals(
                Header("groundstation", plan_seq, _ns(t_s)),
                m.header.seq,
                ned_to_waypoints(wp_ne, m).astype(np.float32),
                wp_ne,
                np.clip(scores[0], 0, 1).astype(np.float32),
                chosen,
                latency_s * 1e3,
                m.flight_down_m,
                m.header.stamp_ns,
            )
            busy_until_s = t_s + latency_s
            answers.append(_Planned(t_s + latency_s, p))
            flight.on_proposals(p)
        while answers and answers[0].due_s <= t_s:
            pilot.on_link(_ns(t_s))
            pilot.on_proposals(answers.pop(0).proposals, _ns(t_s))
        pilot.on_link(_ns(t_s))  # the ground station's heartbeat
        if heading is not None and t_s >= next_heading_s:
            next_heading_s += HEADING_PERIOD_S
            bearing = repointed_heading_rad(heading, state.position_ned_m[:2], goal_ne)
            if bearing is not None:
                heading = bearing
                policy.point(bearing, float(np.linalg.norm(goal_ne - state.position_ned_m[:2])))
        if t_s >= next_setpoint_s:
            next_setpoint_s += 1.0 / cfg.pilot.setpoint_hz
            pilot.on_vehicle(state.position_ned_m[:2], _ns(t_s))
            sp = pilot.setpoint(_ns(t_s))
            errors_m.append(math.hypot(sp.north_m - state.position_ned_m[0], sp.east_m - state.position_ned_m[1]))
            target = Target(
                position_ned_m=np.array([sp.north_m, sp.east_m, sp.down_m]),
                velocity_ned_m_s=np.array([sp.north_m_s, sp.east_m_s, 0.0]),
                accel_ned_m_s2=np.array([sp.north_m_s2, sp.east_m_s2, 0.0]),
                yaw_rad=sp.yaw_rad,
            )
            flight.on_position(_ns(t_s), state.position_ned_m, state.velocity_ned_m_s)
        state = step(state, target, limits, DYNAMICS_STEP_S)
        t_s += DYNAMICS_STEP_S
    report = score_flight(world, flight, AIRFRAME_RADIUS_M, height_m)
    report["junctions"] = junction_decisions(world, flight, height_m)
    report["mission_completed"] = flight.reached_gate
    report["failure"] = "" if flight.reached_gate else f"the goal line not reached in {timeout_s:g} s"
    report["route_length_m"] = round(route_length_m(world), 2)
    off = np.array(errors_m) if errors_m else np.zeros(1)
    stats = (("median", np.median(off)), ("p95", np.percentile(off, 95)), ("max", off.max()))
    report["tracking_m"] = {k: round(float(v), 3) for k, v in stats}
    report["off_path_max_m"] = round(pilot.max_tracking_m, 3)  # off the setpoints' path (flight.py's max_tracking_m)
    report["pilot_counters"] = dict(pilot.counters)
    report["latency_ms"] = {"median": latency_s * 1e3, "p95": latency_s * 1e3, "n": plan_seq}
    report["passed"] = bool(
        flight.reached_gate and report["collisions"] == 0 and all(j["taken"] == j["asked"] for j in report["junctions"])
    )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_picture(world, flight, out / "report.png", height_m)
    return report
