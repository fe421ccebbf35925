"""The onboard pilot's decisions, as pure code: which setpoint to stream next.

Inputs arrive as they come (newest map, proposals from the ground station, operator commands);
`setpoint(now_ns)` is called at the setpoint rate and always returns a setpoint, so the flight
controller never falls out of offboard:

- a plan is accepted only if its sequence number is above the last one accepted (a replay is refused),
  it answers (`map_seq`) a map this drone published less than `max_plan_age_s` ago by the drone's own
  clock (no stamp the sender writes is trusted), and its chosen trajectory is safe on the *newest* local
  map (inflated by the drone radius) and stays in the geofence; it is then time-parameterised from the
  current setpoint (stitching) and followed if the stitched path is safe on that map too;
- the speed along it is governed (onboard.trajectory.Follower): below what stops the vehicle within the
  checked plan, and within the part of it the newest map has seen free across the airframe's width
  (`pilot.airframe_radius_m`: open unknown space beside the path may hide a thin pole the camera never faced;
  unknown cells at a wall's side are the wall's; the first 0.3 m beside the drone, which the camera cannot see,
  only while it faces the way), after flying on for the age of that plan's map; below the
  turn caps ahead; below the clearance caps ahead (slower the closer the path passes an obstacle of the newest
  map: the vehicle's tracking error is the margin left there); and slow while the camera (yaw, rate-limited
  like the flight controller's) does not yet face the way it goes. So a slow or loaded ground station makes
  the drone slower, never closer to walls;
- the vehicle's own motion is watched too (its velocity from its positions): where its velocity off the setpoint's
  would carry it nearer an obstacle of the newest map than the plans pass, before the autopilot's loop takes that
  velocity away, the setpoint's acceleration feed-forward brakes it back towards the checked path (a setpoint that
  has slowed near a wall does not by itself brake a vehicle coming on faster than the autopilot's gains do);
- a plan whose first metre turns the setpoint's velocity by more than MAX_VELOCITY_STEP_M_S (a sharp turn, or
  a way back, at speed) is not switched to at once: the stitch turns onto a plan over a third of a metre, and the
  vehicle cannot turn sharper than that at speed (it slides on, off both plans). The pilot brakes along the plan it
  is flying (checked free) at `max_accel_m_s2` until the newest such plan starts within that step, checks it on the
  newest map again and then follows it;
- no fresh valid plan for `plan_timeout_s` -> hold the current setpoint (still streaming);
- ground station heartbeat silent for `link_hold_s` -> hold at once (a dead ground station is not
  waited out for a whole plan timeout);
- ground station silent for `link_lost_s` -> the configured action (hold, or land);
- operator commands: hold (stop following plans), resume, land, takeoff.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import OrderedDict, defaultdict, deque
from dataclasses import dataclass

import numpy as np

from common.config import PilotConfig
from common.frames import GridSpec, WindowPose, ned_to_grid, wrap_angle_rad
from common.messages import Command, LocalMap, Proposals
from common.plan_check import NEAR_FIELD_M, Verdict, check_plan, clearance_map_m, known_free_length_m
from onboard.trajectory import BLEND_MIN_SPEED_M_S, Follower, path_yaw_rad, point_at, time_parameterise

log = logging.getLogger("forkpath.pilot")

YAW_LOOKAHEAD_S = 1.5  # face where the trajectory will be this much later (at least YAW_LOOKAHEAD_M ahead)
YAW_LOOKAHEAD_M = 1.0
FACING_RAD = math.radians(35)  # the camera (~87 deg wide) sees the way ahead: full speed
BLIND_RAD = math.radians(70)  # the way ahead is at the edge of the camera's view or beyond it: blind speed
MAX_STEP_S = 0.1  # a late setpoint tick advances the plan by at most this (no leap after a stall)
ENTRY_CHORD_M = 1.0  # a plan's direction is judged over its first metre (a network's wiggles are not turns)
TRACKING_FRESH_S = 0.5  # an older position says nothing about where the vehicle is now
TRAIL_TICKS = 20  # the setpoints of the last second at 20 Hz: the path the vehicle is meant to be on
MAX_VELOCITY_STEP_M_S = 0.6  # a new plan turning the setpoint's velocity by more than this is not flown at once
# (see above): the stitch's 0.3 m curve (trajectory._blend) turns 25 deg at 1.5 m/s within what the vehicle follows
MOMENTUM_S = 0.5  # the vehicle's velocity off its setpoint's carries it about this long (PX4's velocity loop, 1.8 /s)
MOMENTUM_BRAKE_M_S2 = 3.0  # the most acceleration feed-forward added against it (PX4's MPC_ACC_HOR_MAX is 5)
VELOCITY_WINDOW_S = 0.2  # the vehicle's velocity is read from its positions over this long
PUBLISHED_MAPS_KEPT = 256  # 25 s of maps at 10 Hz: far more than any max_plan_age_s


class Sequences:
    """Sequence numbers only increase per sender: a message whose seq is not above the last one accepted
    from the same sender is a replay (or a duplicate) and is refused."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}

    def fresh(self, sender: str, seq: int) -> bool:
        if seq <= self.last.get(sender, -1):
            return False
        self.last[sender] = seq
        return True


TRUST_CODES = ("replay", "unknown_map")  # refusals that point at a forged or replayed message: logged as warnings


class Mode(enum.Enum):
    FOLLOW = "follow"  # following the newest accepted plan
    HOLD = "hold"  # holding position, waiting for a fresh valid plan
    PAUSED = "paused"  # operator said hold: plans are ignored until resume
    LAND = "land"  # braking along the plan; once stopped the flight node lands the vehicle


@dataclass(frozen=True)
class Setpoint:
    north_m: float
    east_m: float
    down_m: float
    north_m_s: float
    east_m_s: float
    yaw_rad: float
    north_m_s2: float = 0.0  # acceleration feed-forward: without it a PX4-style position loop lags a
    east_m_s2: float = 0.0  # setpoint that speeds up, slows down or turns by accel / (P_pos x P_vel), ~0.5 m here


def clearance_along_m(points_ne: np.ndarray, local_map: LocalMap, clearance_m: np.ndarray | None = None) -> np.ndarray:
    """Clearance (m) of each point from the map's occupied cells (`clearance_m`: the map's clearance grid, if it is
    at hand); inf outside the window (not judged)."""
    rows, cols = local_map.grid.shape[1:]
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    rc = np.floor(ned_to_grid(points_ne, window, GridSpec(rows, cols, local_map.resolution_m))).astype(int)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    out = np.full(len(points_ne), np.inf)
    grid = clearance_map_m(local_map) if clearance_m is None else clearance_m
    out[inside] = grid[rc[inside, 0], rc[inside, 1]]
    return out


def distance_to_polyline_m(point_ne: np.ndarray, polyline_ne: np.ndarray) -> float:
    """Distance from a point to the nearest point of a polyline (N, 2) (a single point for N = 1)."""
    if len(polyline_ne) == 1:
        return float(np.linalg.norm(point_ne - polyline_ne[0]))
    a, b = polyline_ne[:-1], polyline_ne[1:]
    ab = b - a
    t = np.clip(((point_ne - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - point_ne, axis=1)))


def _entry_direction(start_ne: np.ndarray, plan_ne: np.ndarray) -> np.ndarray:
    """Unit vector from `start_ne` to the plan's first point more than ENTRY_CHORD_M away (zeros if none is apart)."""
    ahead = plan_ne[np.argmax(np.linalg.norm(plan_ne - start_ne, axis=1) > ENTRY_CHORD_M)] - start_ne
    norm = float(np.linalg.norm(ahead))
    return ahead / norm if norm > 1e-6 else np.zeros(2)


def velocity_step_m_s(velocity_ne: np.ndarray, start_ne: np.ndarray, plan_ne: np.ndarray) -> float:
    """How much entering `plan_ne` from `start_ne` changes the velocity at once: the part of the current velocity
    that is not along the plan's first metre (all of it for a plan that turns back)."""
    speed = entry_speed_m_s(velocity_ne, start_ne, plan_ne)
    along = _entry_direction(start_ne, plan_ne)
    return float(np.linalg.norm(np.asarray(velocity_ne, dtype=np.float64) - speed * along))


def entry_speed_m_s(velocity_ne: np.ndarray, start_ne: np.ndarray, plan_ne: np.ndarray) -> float:
    """Speed to enter a new plan with: the current speed's component along the plan's first metre, so a
    plan that turns sharply starts slowly and tight instead of swinging wide (the vehicle keeps its
    momentum only in the direction it is asked to go)."""
    speed = float(np.linalg.norm(velocity_ne))
    along = _entry_direction(start_ne, plan_ne)
    if speed < 1e-6 or not along.any():
        return speed
    return max(0.0, float(np.dot(velocity_ne, along)))


class Pilot:
    def __init__(
        self, cfg: PilotConfig, flight_down_m: float, start_ne: np.ndarray, start_yaw_rad: float, now_ns: int
    ) -> None:
        self.cfg = cfg
        self.flight_down_m = flight_down_m
        self.home_ne = np.asarray(start_ne, dtype=np.float64)
        self.mode = Mode.HOLD
        self.hold_ne = self.home_ne.copy()
        self.yaw_rad = start_yaw_rad
        self.follower: Follower | None = None
        self.trajectory_start_ns = now_ns
        self.plan_map_stamp_ns = now_ns  # when the map the followed plan answers was made
        self.last_tick_ns = now_ns
        self.last_plan_ns = now_ns  # last accepted plan
        self.last_link_ns = now_ns  # last message of any kind from the ground station
        self.latest_map: LocalMap | None = None
        self._latest_clearance: np.ndarray | None = None  # the newest map's clearance grid (m), once per map
        self.published: OrderedDict[int, tuple[int, int]] = OrderedDict()  # map seq -> (published at, map stamp)
        self.sequences = Sequences()
        self.counters: defaultdict[str, int] = defaultdict(int)
        self.last_setpoint = Setpoint(self.home_ne[0], self.home_ne[1], flight_down_m, 0.0, 0.0, start_yaw_rad)
        self._pending_latency_stamp_ns: int | None = None
        self.pending: Proposals | None = None  # a sharp turn waiting for the vehicle to slow down (see above)
        self.latencies_ms: list[float] = []  # depth frame stamp -> first setpoint that follows a plan made from it
        self.tracking_m, self.tracking_ns = 0.0, now_ns  # the vehicle's distance off its setpoints' path (on_vehicle)
        self.trail_ne: deque[tuple[float, float]] = deque(maxlen=TRAIL_TICKS)  # the last setpoints' positions
        self._positions: deque[tuple[int, np.ndarray]] = deque(maxlen=16)  # the vehicle's (time, position) reports
        self.vehicle_velocity_ne: np.ndarray | None = None  # from them (on_vehicle); None until two are apart
        self.max_tracking_m = 0.0

    # ------------------------------------------------------------------ inputs

    def on_map(self, m: LocalMap, published_ns: int) -> None:
        """A map this drone published at published_ns (its own clock): plans must answer one of these."""
        self.latest_map = m
        self._latest_clearance = None  # computed when a plan is first judged on it (a distance transform)
        self.published[m.header.seq] = (published_ns, m.header.stamp_ns)
        while len(self.published) > PUBLISHED_MAPS_KEPT:
            self.published.popitem(last=False)

    def on_vehicle(self, position_ne: np.ndarray, now_ns: int) -> None:
        """The vehicle's estimated position (the flight controller's, by the drone's clock): how far it is off the
        path its last TRAIL_TICKS setpoints traced (lagging along that path is no closer to a wall;
        the follower slows down while the distance off it eats the clearance, see Follower.set_tracking_error)."""
        p = np.asarray(position_ne, dtype=np.float64)[:2]
        if not np.all(np.isfinite(p)):
            return
        error_m = distance_to_polyline_m(p, np.array(self.trail_ne)) if self.trail_ne else 0.0
        self.tracking_m, self.tracking_ns = error_m, now_ns
        self._positions.append((now_ns, p))
        while len(self._positions) > 2 and (now_ns - self._positions[1][0]) * 1e-9 >= VELOCITY_WINDOW_S:
            self._positions.popleft()
        t0, p0 = self._positions[0]
        dt_s = (now_ns - t0) * 1e-9
        self.vehicle_velocity_ne = (p - p0) / dt_s if dt_s >= 0.04 else None
        self.max_tracking_m = max(self.max_tracking_m, error_m)

    def on_command(self, cmd: Command) -> None:
        """An operator command that has passed the sender and sequence checks (onboard.flight)."""
        if cmd.kind == "hold":
            self._hold(Mode.PAUSED)
        elif cmd.kind == "resume" and self.mode == Mode.PAUSED:
            self.mode = Mode.HOLD
        elif cmd.kind == "land":
            self._hold(Mode.LAND)
        self.counters[f"command_{cmd.kind}"] += 1

    def on_link(self, now_ns: int) -> None:
        """Any sign of life from the ground station (its heartbeat status)."""
        self.last_link_ns = max(self.last_link_ns, now_ns)

    def on_proposals(self, p: Proposals, now_ns: int) -> Verdict:
        """Accept or refuse a plan; a refusal is counted by its code."""
        if not self.sequences.fresh("proposals", p.header.seq):
            verdict = Verdict(
                False, "replay", f"plan seq {p.header.seq} is not above {self.sequences.last['proposals']}"
            )
        else:
            self.on_link(now_ns)
            verdict = self._judge(p, now_ns)
        if not verdict.ok:
            self.counters["plans_refused"] += 1
            self.counters[f"refused_{verdict.code}"] += 1
            log.log(
                logging.WARNING if verdict.code in TRUST_CODES else logging.DEBUG,
                "plan %d refused: %s",
                p.header.seq,
                verdict,
            )
            return verdict
        self.last_plan_ns = now_ns
        self.counters["plans_accepted"] += 1
        sp = self.last_setpoint
        plan = p.waypoints_ne[p.chosen].astype(np.float64)
        step = velocity_step_m_s(np.array([sp.north_m_s, sp.east_m_s]), np.array([sp.north_m, sp.east_m]), plan)
        if self.mode in (Mode.FOLLOW, Mode.HOLD) and self.follower is not None and step > MAX_VELOCITY_STEP_M_S:
            self.pending = p  # brake first (setpoint), then follow it
            self.counters["plans_deferred"] += 1
            return verdict
        self._follow(p, now_ns)
        return verdict

    def _follow(self, p: Proposals, now_ns: int) -> None:
        """Follow an accepted plan from the current setpoint (stitched, entered at the speed along it)."""
        self.pending = None
        sp = self.last_setpoint
        start = np.array([sp.north_m, sp.east_m])
        velocity = np.array([sp.north_m_s, sp.east_m_s])
        plan = p.waypoints_ne[p.chosen].astype(np.float64)
        # joined along the setpoint's velocity (a curve, no corner): the speed carries on, and the turn caps of the
        # curve slow it; a plan joined with a corner is entered at the speed along it
        blend = float(np.linalg.norm(velocity)) >= BLEND_MIN_SPEED_M_S
        speed = float(np.linalg.norm(velocity)) if blend else entry_speed_m_s(velocity, start, plan)
        trajectory = time_parameterise(
            plan, start, speed, self.cfg.max_speed_m_s, self.cfg.max_accel_m_s2, velocity if blend else None
        )
        assert self.latest_map is not None  # _judge checked the plan against it
        # the plan was checked from where its map was made; stitched to the setpoint, which has flown on since,
        # its first leg is a new line (towards a corner the plan itself went round): that must be safe too
        clearance_grid = self._clearance()
        stitched = check_plan(
            trajectory.points_ne,
            self.latest_map,
            self.cfg.drone_radius_m,
            self.home_ne,
            self.cfg.geofence_radius_m,
            clearance_grid,
        )
        if not stitched.ok:
            self.counters["stitch_refused_unsafe"] += 1
            return
        # the near field beside the drone, which the camera cannot see even facing the way, is taken on trust only
        # while it faces the way: turned away, the drone moves only where its map has seen its airframe's width free
        lead = point_at(trajectory.points_ne, trajectory.cum_m, NEAR_FIELD_M)[0] - trajectory.points_ne[0]
        off_rad = self._off_camera_rad(lead) if lead.any() else 0.0
        free_m = known_free_length_m(
            trajectory.points_ne,
            self.latest_map,
            skip_m=NEAR_FIELD_M if off_rad <= FACING_RAD else 0.0,
            radius_m=self.cfg.airframe_radius_m,
            clearance_m=clearance_grid,
        )
        clearance = clearance_along_m(trajectory.points_ne, self.latest_map, clearance_grid)
        self.follower = Follower(trajectory, speed, self.cfg.max_lateral_accel_m_s2, free_m, clearance_m=clearance)
        self.trajectory_start_ns = now_ns
        # the reaction time counts from when the drone itself made the map the plan answers (never a stamp the
        # sender writes): the older of its stamp and its publication, both by the drone's clock
        published_ns, map_stamp_ns = self.published[p.map_seq]
        self.plan_map_stamp_ns = min(published_ns, map_stamp_ns, now_ns)
        # the new plan starts at the last setpoint, where the vehicle was meant to be at the last tick: the next
        # tick advances it by all the time since then (not from now, which would lose the time between them and
        # leave the setpoint behind the vehicle by speed x that, plan after plan)
        self.mode = Mode.FOLLOW
        self._pending_latency_stamp_ns = map_stamp_ns  # the map's own stamp, not the sender's copy

    def _take_pending(self, now_ns: int) -> None:
        """Switch to the waiting plan once it starts within MAX_VELOCITY_STEP_M_S of the setpoint's velocity,
        if it is still fresh and safe on the newest map; drop it if not."""
        p = self.pending
        if p is None:
            return
        sp = self.last_setpoint
        plan = p.waypoints_ne[p.chosen].astype(np.float64)
        step = velocity_step_m_s(np.array([sp.north_m_s, sp.east_m_s]), np.array([sp.north_m, sp.east_m]), plan)
        if step > MAX_VELOCITY_STEP_M_S:
            return
        verdict = self._judge(p, now_ns)
        if verdict.ok:
            self._follow(p, now_ns)
        else:
            self.pending = None
            self.counters[f"deferred_dropped_{verdict.code}"] += 1

    def _clearance(self) -> np.ndarray:
        """The newest map's clearance grid (m): one distance transform per map, not one per check."""
        assert self.latest_map is not None
        if self._latest_clearance is None:
            self._latest_clearance = clearance_map_m(self.latest_map)
        return self._latest_clearance

    def _judge(self, p: Proposals, now_ns: int) -> Verdict:
        if self.mode in (Mode.PAUSED, Mode.LAND):
            return Verdict(False, self.mode.value, f"{self.mode.value} mode: plans ignored")
        if p.chosen < 0:
            return Verdict(False, "no_choice", "the ground station found no valid proposal")
        if self.latest_map is None:
            return Verdict(False, "no_map", "no local map to check the plan against")
        if p.map_seq not in self.published:
            return Verdict(False, "unknown_map", f"plan answers map {p.map_seq}, which this drone did not publish")
        age_s = (now_ns - self.published[p.map_seq][0]) * 1e-9
        if age_s > self.cfg.max_plan_age_s:
            return Verdict(False, "stale", f"plan answers a map published {age_s:.2f} s ago")
        verdict = check_plan(
            p.waypoints_ne[p.chosen].astype(np.float64),
            self.latest_map,
            self.cfg.drone_radius_m,
            self.home_ne,
            self.cfg.geofence_radius_m,
            self._clearance(),
        )
        return verdict if verdict.ok else Verdict(False, "unsafe", str(verdict))

    # ------------------------------------------------------------------ output

    def _hold(self, mode: Mode) -> None:
        """Stop following plans. A moving setpoint brakes to a stop along the plan it was on (at max_accel: what the
        governor keeps room for in the checked free space) instead of stopping dead, which the vehicle cannot do:
        it would slide on past the setpoint by ~0.6 m at 1.8 m/s. LAND brakes the same way first (`stopped`): the
        flight controller's own landing brakes straight on from where it starts, off a plan that curves round an
        obstacle."""
        sp = self.last_setpoint
        self.hold_ne = np.array([sp.north_m, sp.east_m])
        self.pending = None
        if self.mode != mode:
            self.counters[f"enter_{mode.value}"] += 1
        self.mode = mode

    @property
    def stopped(self) -> bool:
        """No plan being flown or braked along: the setpoint stands still (LAND may be handed to the autopilot)."""
        return self.follower is None

    def setpoint(self, now_ns: int) -> Setpoint:
        """The setpoint to stream now (position + velocity at the flight height, yaw along the path)."""
        silent_s = (now_ns - self.last_link_ns) * 1e-9
        if self.mode == Mode.FOLLOW:
            if silent_s > self.cfg.link_lost_s:
                log.warning("ground station link lost: %s", self.cfg.link_lost_action)
                self._hold(Mode.LAND if self.cfg.link_lost_action == "land" else Mode.HOLD)
                self.counters["link_lost"] += 1
            elif silent_s > self.cfg.link_hold_s:
                self._hold(Mode.HOLD)
                self.counters["link_hold"] += 1
            elif (now_ns - self.last_plan_ns) * 1e-9 > self.cfg.plan_timeout_s:
                self._hold(Mode.HOLD)
                self.counters["plan_timeout"] += 1
        if self.mode == Mode.HOLD and silent_s > self.cfg.link_lost_s and self.cfg.link_lost_action == "land":
            self._hold(Mode.LAND)
            self.counters["link_lost"] += 1
        dt_s = min(MAX_STEP_S, max(0.0, (now_ns - self.last_tick_ns) * 1e-9))
        self.last_tick_ns = max(self.last_tick_ns, now_ns)
        if self.mode in (Mode.FOLLOW, Mode.HOLD):
            self._take_pending(now_ns)
        if self.follower is not None:
            f = self.follower
            reaction_s = (now_ns - self.plan_map_stamp_ns) * 1e-9
            fresh = (now_ns - self.tracking_ns) * 1e-9 <= TRACKING_FRESH_S
            f.set_tracking_error(self.tracking_m if fresh else 0.0)
            direction = f.position_at(f.s_m + YAW_LOOKAHEAD_M / 2) - f.position_at(f.s_m)
            cap = self._facing_cap_m_s(self._off_camera_rad(direction)) if direction.any() else math.inf
            if self.pending is not None or self.mode != Mode.FOLLOW:  # a sharp turn waits, or a hold: brake
                cap = min(cap, f.speed_m_s - self.cfg.max_accel_m_s2 * dt_s)
            pos, vel = f.step(dt_s, reaction_s, cap)
            acc = f.accel_ne + (self._momentum_brake_ne(vel) if fresh else 0.0)
            if self.mode != Mode.FOLLOW and f.speed_m_s <= 0.0:  # stopped: hold here
                self.hold_ne, self.follower, vel, acc = pos, None, np.zeros(2), np.zeros(2)
            ahead = f.position_at(f.s_m + max(YAW_LOOKAHEAD_M, f.speed_m_s * YAW_LOOKAHEAD_S))
            target = path_yaw_rad(pos, ahead, self.yaw_rad)
            max_turn = math.radians(self.cfg.max_yaw_rate_deg_s) * dt_s
            yaw = float(
                wrap_angle_rad(self.yaw_rad + np.clip(wrap_angle_rad(target - self.yaw_rad), -max_turn, max_turn))
            )
            if self._pending_latency_stamp_ns is not None and self.mode == Mode.FOLLOW:
                self.latencies_ms.append((now_ns - self._pending_latency_stamp_ns) * 1e-6)
                self._pending_latency_stamp_ns = None
        else:
            pos, vel, acc, yaw = self.hold_ne, np.zeros(2), np.zeros(2), self.yaw_rad
        self.yaw_rad = yaw
        self.trail_ne.append((float(pos[0]), float(pos[1])))
        self.last_setpoint = Setpoint(
            float(pos[0]),
            float(pos[1]),
            self.flight_down_m,
            float(vel[0]),
            float(vel[1]),
            yaw,
            float(acc[0]),
            float(acc[1]),
        )
        return self.last_setpoint

    def _momentum_brake_ne(self, setpoint_velocity_ne: np.ndarray) -> np.ndarray:
        """Acceleration feed-forward against the vehicle's velocity relative to its setpoint's, where that velocity
        carries it (for MOMENTUM_S: how long the autopilot's velocity loop takes to take it away) nearer an obstacle
        of the newest map than the plans may pass (`drone_radius_m`). The setpoint stays on the checked path; the
        vehicle, which a slower setpoint does not brake faster than its loop does, is braked towards it harder:
        by its relative speed / MOMENTUM_S, at most MOMENTUM_BRAKE_M_S2."""
        v = self.vehicle_velocity_ne
        if v is None or self.latest_map is None:  # a velocity is only read from positions: _positions holds some
            return np.zeros(2)
        rel = v - setpoint_velocity_ne
        speed = float(np.linalg.norm(rel))
        if speed < 0.1:
            return np.zeros(2)
        here = self._positions[-1][1]
        course = here + np.linspace(0.0, MOMENTUM_S, 6)[:, None] * rel
        clear = clearance_along_m(course, self.latest_map, self._clearance())
        if not (float(clear[1:].min()) < self.cfg.drone_radius_m and clear[-1] < clear[0]):
            return np.zeros(2)
        self.counters["momentum_brakes"] += 1
        return -rel / speed * min(MOMENTUM_BRAKE_M_S2, speed / MOMENTUM_S)

    def _off_camera_rad(self, direction_ne: np.ndarray) -> float:
        """How far (rad, 0..pi) the direction (north, east) is from where the camera looks."""
        return abs(float(wrap_angle_rad(math.atan2(direction_ne[1], direction_ne[0]) - self.yaw_rad)))

    def _facing_cap_m_s(self, off_rad: float) -> float:
        """Speed cap while the way ahead is `off_rad` from where the camera looks: full speed within
        FACING_RAD, `blind_speed_m_s` beyond BLIND_RAD, linear between."""
        frac = min(1.0, max(0.0, (off_rad - FACING_RAD) / (BLIND_RAD - FACING_RAD)))
        return self.cfg.max_speed_m_s + frac * (
            min(self.cfg.blind_speed_m_s, self.cfg.max_speed_m_s) - self.cfg.max_speed_m_s
        )
