"""Scoring a simulated flight against its world: collisions, clearance, distance, junction decisions.

Pure code over the true vehicle states (from the mock autopilot) and the proposals seen during the
flight; the picture is drawn with matplotlib (Agg, headless).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.frames import turn_class
from common.messages import Proposals, VehicleState
from sim.world import World

GOAL_RADIUS_M = 0.5  # within this of the goal point: reached
GATE_HALF_M = 1.0  # ... or across the goal line within this of the goal point (and no wall between)


@dataclass(frozen=True)
class GoalGate:
    """The end of a route: its goal point and the line across the way through it, perpendicular to the
    route's last leg, as far as the walls or GATE_HALF_M on each side. A drone that crosses the line has
    reached the end of the route even when it flies 0.6 m beside the centre-line in a 2 m corridor; a
    disc of 0.5 m round one point of a wide way is narrower than the way."""

    goal_ne: NDArray[np.float64]
    a_ne: NDArray[np.float64]  # the line's two ends
    b_ne: NDArray[np.float64]

    def reached(self, p_ne: NDArray[np.float64], q_ne: NDArray[np.float64]) -> bool:
        """Did the move p -> q come within GOAL_RADIUS_M of the goal or cross the line?"""
        if float(np.linalg.norm(q_ne - self.goal_ne)) < GOAL_RADIUS_M:
            return True
        return _segments_cross(p_ne, q_ne, self.a_ne, self.b_ne)


def _cross2(u: NDArray[np.float64], v: NDArray[np.float64]) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _segments_cross(
    p: NDArray[np.float64], q: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> bool:
    """Do the segments p-q and a-b intersect (touching counts)?"""
    d1, d2 = _cross2(b - a, p - a), _cross2(b - a, q - a)
    d3, d4 = _cross2(q - p, a - p), _cross2(q - p, b - p)
    return d1 * d2 <= 0.0 and d3 * d4 <= 0.0 and (d1 != d2 or d3 != d4)


def goal_gate(world: World, height_m: float = 1.0, half_m: float = GATE_HALF_M) -> GoalGate:
    """The route's goal line (see GoalGate), cut where it meets a wall of the world's slice at `height_m`."""
    goal = mission_goal_ne(world)
    line = world.centerline_ne
    leg = line[-1] - line[-2]
    normal = np.array([-leg[1], leg[0]]) / max(float(np.linalg.norm(leg)), 1e-9)
    res = 0.05
    occ, (origin_n, origin_e) = world.occupancy(height_m, res)
    ends = []
    for sign in (1.0, -1.0):
        reach = 0.0
        for s in np.arange(res / 2, half_m + 1e-9, res / 2):
            p = goal + sign * s * normal
            i, j = int((p[0] - origin_n) / res), int((p[1] - origin_e) / res)
            if not (0 <= i < occ.shape[0] and 0 <= j < occ.shape[1]) or occ[i, j]:
                break
            reach = float(s)
        ends.append(goal + sign * reach * normal)
    return GoalGate(goal, ends[0], ends[1])


@dataclass
class FlightLog:
    """True states and a few proposals, appended from transport threads. With a `gate`, whether the track
    has reached it is kept as the states arrive (no crossing between two looks is missed)."""

    stamps_ns: list[int] = field(default_factory=list)
    positions_ned_m: list[NDArray[np.float64]] = field(default_factory=list)
    velocities_ned_m_s: list[NDArray[np.float64]] = field(default_factory=list)
    proposals: list[Proposals] = field(default_factory=list)
    gate: GoalGate | None = None
    reached_gate: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _last_proposal_ns: int = 0

    def on_state(self, s: VehicleState) -> None:
        self.on_position(s.header.stamp_ns, s.position_ned_m, s.velocity_ned_m_s)

    def on_position(self, stamp_ns: int, position_ned_m: Any, velocity_ned_m_s: Any) -> None:
        with self._lock:
            if self.gate is not None and self.positions_ned_m and not self.reached_gate:
                p, q = self.positions_ned_m[-1][:2], np.asarray(position_ned_m[:2], dtype=np.float64)
                self.reached_gate = self.gate.reached(p, q)
            self.stamps_ns.append(stamp_ns)
            self.positions_ned_m.append(np.array(position_ned_m, dtype=np.float64))
            self.velocities_ned_m_s.append(np.array(velocity_ned_m_s, dtype=np.float64))

    def on_proposals(self, p: Proposals) -> None:
        with self._lock:  # keep one every 3 s for the picture
            if p.header.stamp_ns - self._last_proposal_ns > 3_000_000_000:
                self.proposals.append(p)
                self._last_proposal_ns = p.header.stamp_ns

    def track(self) -> NDArray[np.float64]:
        with self._lock:
            return np.array(self.positions_ned_m).reshape(-1, 3)

    def times_s(self) -> NDArray[np.float64]:
        with self._lock:
            return (np.array(self.stamps_ns, dtype=np.float64) - (self.stamps_ns[0] if self.stamps_ns else 0)) * 1e-9

    def speed_m_s(self) -> float:
        """Newest horizontal speed."""
        with self._lock:
            return float(np.linalg.norm(self.velocities_ned_m_s[-1][:2])) if self.velocities_ned_m_s else math.inf

    def distance_flown_m(self) -> float:
        track = self.track()
        return float(np.sum(np.linalg.norm(np.diff(track[:, :2], axis=0), axis=1))) if len(track) > 1 else 0.0

    def save(self, path: Path) -> None:
        """The true track as an .npz (t_s, position (N, 3), velocity (N, 3)) for a closer look after the flight."""
        with self._lock:
            positions = np.array(self.positions_ned_m).reshape(-1, 3)
            velocities = np.array(self.velocities_ned_m_s).reshape(-1, 3)
        np.savez_compressed(path, t_s=self.times_s(), position_ned_m=positions, velocity_ned_m_s=velocities)

    def distance_to(self, point_ne: NDArray[np.float64]) -> float:
        with self._lock:
            if not self.positions_ned_m:
                return math.inf
            return float(np.linalg.norm(self.positions_ned_m[-1][:2] - point_ne))


def mission_goal_ne(world: World, short_m: float = 2.0) -> NDArray[np.float64]:
    """Where the route's mission ends: `short_m` before the end of the centre-line (its end is a wall,
    and proposals stop short of walls by the drone radius plus a margin)."""
    line = world.centerline_ne
    if len(line) < 2:
        raise ValueError(f"world {world.name} has no route centre-line to fly")
    last = line[-1] - line[-2]
    return line[-1] - last / np.linalg.norm(last) * min(short_m, 0.5 * float(np.linalg.norm(last)))


def clearance_along(
    world: World, track_ne: NDArray[np.float64], height_m: float, resolution_m: float = 0.02
) -> NDArray[np.float64]:
    """Distance (m) from each track point to the nearest wall in the world's slice at `height_m`."""
    occ, (origin_n, origin_e) = world.occupancy(height_m, resolution_m)
    dist = ndimage.distance_transform_edt(~occ) * resolution_m
    i = np.clip(((track_ne[:, 0] - origin_n) / resolution_m).astype(int), 0, occ.shape[0] - 1)
    j = np.clip(((track_ne[:, 1] - origin_e) / resolution_m).astype(int), 0, occ.shape[1] - 1)
    return dist[i, j]


def score_flight(world: World, flight: FlightLog, collision_radius_m: float, height_m: float) -> dict[str, Any]:
    track = flight.track()
    t = flight.times_s()
    airborne = track[:, 2] < -0.5 * height_m if len(track) else np.zeros(0, bool)
    air = track[airborne]
    if len(air) < 2:
        return {
            "collisions": 0,
            "min_clearance_m": math.nan,
            "distance_m": 0.0,
            "mean_speed_m_s": 0.0,
            "airborne_s": 0.0,
            "samples": int(len(track)),
        }
    clearance = clearance_along(world, air[:, :2], height_m)
    touching = clearance < collision_radius_m
    # count contacts, not samples: a collision is a run of touching samples
    collisions = int(np.count_nonzero(np.diff(np.concatenate([[0], touching.astype(int)])) == 1))
    distance = float(np.sum(np.linalg.norm(np.diff(air[:, :2], axis=0), axis=1)))
    air_t = t[airborne]
    duration = float(air_t[-1] - air_t[0])
    return {
        "collisions": collisions,
        "min_clearance_m": round(float(clearance.min()), 3),
        "distance_m": round(distance, 2),
        "mean_speed_m_s": round(distance / duration, 3) if duration > 0 else 0.0,
        "airborne_s": round(duration, 1),
        "samples": int(len(track)),
    }


def route_length_m(world: World) -> float:
    """Length of the route's centre-line from the start to the mission goal."""
    line = world.centerline_ne
    if len(line) < 2:
        return 0.0
    pts = np.concatenate([[[world.start.north_m, world.start.east_m]], line[1:-1], [mission_goal_ne(world)]])
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


def _node_radius_m(world: World, centre: NDArray[np.float64], height_m: float, search_m: float = 2.5) -> float:
    """Half-diagonal of a junction's free square: sqrt(2) x the widest free half-width met within
    `search_m` of its centre (a junction is as wide as the widest corridor meeting there)."""
    res = 0.05
    occ, (origin_n, origin_e) = world.occupancy(height_m, res)
    dist = ndimage.distance_transform_edt(~occ) * res
    i0, j0 = int((centre[0] - origin_n) / res), int((centre[1] - origin_e) / res)
    k = int(search_m / res)
    patch = dist[max(0, i0 - k) : i0 + k + 1, max(0, j0 - k) : j0 + k + 1]
    return math.sqrt(2.0) * float(patch.max()) if patch.size else 0.0


def junction_decisions(world: World, flight: FlightLog, height_m: float = 1.0) -> list[dict[str, Any]]:
    """For each junction of the world's route: the exit asked for and the exit the drone really took.

    A junction is reached when the track comes within its free square (the widest corridor meeting
    there sets its size, not only the arriving one). The exit taken is the direction, relative to the
    route's arrival heading at that junction (the frame the choice is asked in, whichever arm the drone
    came from), of the first point of the track that is out of the square and into an arm after the
    track's closest approach to the centre; a flight that ends out of the square but short of that
    distance, or that reached its goal line on its way out, is judged by its last point, and one that crossed
    its goal line before it was on its way out (still nearing the centre, or within 5 cm of its closest approach)
    by the goal line's side."""
    track = flight.track()[:, :2]
    out = []
    centres = [np.array([j.north_m, j.east_m]) for j in world.junctions]
    for k, j in enumerate(world.junctions):
        centre = centres[k]
        node_m = max(0.5 * j.width_m, _node_radius_m(world, centre, height_m))
        gap_m = min((float(np.linalg.norm(c - centre)) for i, c in enumerate(centres) if i != k), default=math.inf)
        reach_m = max(0.5 * j.width_m + 0.3, node_m)
        leave_m = max(0.5 * j.width_m + 1.0, min(node_m + 0.5, 0.6 * gap_m))
        d = np.linalg.norm(track - centre, axis=1) if len(track) else np.zeros(0)
        inside = np.flatnonzero(d < reach_m)
        taken = "not reached"
        if len(inside):
            # the exit is looked for from the track's closest approach to the centre on that visit, not
            # from where it first came within reach (a wide junction's reach starts in the arriving arm)
            beyond = np.flatnonzero((d > max(leave_m, reach_m) + 0.5) & (np.arange(len(d)) > inside[0]))
            visit_end = int(beyond[0]) if len(beyond) else len(d)
            closest = inside[0] + int(np.argmin(d[inside[0] : visit_end]))
            later = np.arange(len(d)) > closest
            after = np.flatnonzero((d > leave_m) & later)
            if len(after):
                v = track[after[0]] - centre
            elif later[-1] and (d[-1] > 0.5 * j.width_m or (flight.reached_gate and d[-1] > d[closest] + 0.05)):
                # a mission that ends soon after the turn (its goal line inside a wide junction's reach) is judged
                # by where it ended, once it is on its way out
                v = track[-1] - centre
            elif flight.reached_gate and flight.gate is not None:
                # the mission crossed its goal line while still nearing the centre, or just past its closest
                # approach (a wide corner cut close inside, the goal line within the junction's reach): it left by
                # the goal line's exit
                v = 0.5 * (flight.gate.a_ne + flight.gate.b_ne) - centre
            else:
                v = None
            taken = turn_class(math.atan2(v[1], v[0]) - j.heading_in_rad) if v is not None else "not left"
        out.append({"junction": k, "north_m": j.north_m, "east_m": j.east_m, "asked": j.choice, "taken": taken})
    return out


def write_picture(world: World, flight: FlightLog, path: Path, height_m: float) -> None:
    """World slice, flown path, junctions and the proposals at a few moments, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = 0.05
    occ, (origin_n, origin_e) = world.occupancy(height_m, res)
    fig, ax = plt.subplots(figsize=(8, 8))
    extent = (origin_e, origin_e + occ.shape[1] * res, origin_n, origin_n + occ.shape[0] * res)
    ax.imshow(occ, cmap="Greys", origin="lower", extent=extent, interpolation="nearest")
    colours = ["tab:red", "tab:green", "tab:orange", "tab:blue", "tab:purple", "tab:brown"]
    for p in flight.proposals:
        for i, wp in enumerate(p.waypoints_ne):
            ax.plot(wp[:, 1], wp[:, 0], color=colours[i % len(colours)], lw=2.5 if i == p.chosen else 0.8, alpha=0.8)
    line = world.centerline_ne
    if len(line) >= 2:
        goal = mission_goal_ne(world)
        ax.plot(line[:, 1], line[:, 0], ":", color="tab:gray", lw=1.0, label="route")
        ax.plot(goal[1], goal[0], "*", color="tab:green", ms=12, label="mission goal")
        if flight.gate is not None:
            g = flight.gate
            ax.plot([g.a_ne[1], g.b_ne[1]], [g.a_ne[0], g.b_ne[0]], "-", color="tab:green", lw=1.5, label="goal line")
    track = flight.track()
    if len(track):
        ax.plot(track[:, 1], track[:, 0], color="black", lw=1.5, label="flown path")
    for k, j in enumerate(world.junctions):
        ax.plot(j.east_m, j.north_m, "s", color="tab:cyan", ms=8)
        ax.annotate(f"J{k}: {j.choice}", (j.east_m, j.north_m), textcoords="offset points", xytext=(6, 6))
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"forkpath demo: {world.name} (proposals every 3 s, chosen bold)")
    ax.set_aspect("equal")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
