"""What one `policy.choose` call did to a drone's route, as lines for the ground station's log.

Every event that turns the heading or changes the route is logged, not only a junction taken: a bend, a 'straight'
given back, a retreat out of a dead end and a way back turn a flight round too, and without them its log cannot be
read afterwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.frames import turn_class, wrap_angle_rad
from common.messages import LocalMap
from groundstation.flight.policy import PolicyState

TURNED_RAD = math.radians(1.0)  # a heading change below this is not an event (bends and retreats turn far more)


@dataclass(frozen=True)
class RouteSnapshot:
    """The parts of a `PolicyState` an event changes, before a `choose` call."""

    decisions: int
    route: tuple[str, ...]
    desired_yaw_rad: float | None
    stuck: int
    retreats: int
    going_back: bool

    @staticmethod
    def of(state: PolicyState) -> RouteSnapshot:
        return RouteSnapshot(
            len(state.decisions),
            tuple(state.route),
            state.desired_yaw_rad,
            state.stuck,
            state.retreats,
            going_back(state),
        )


def going_back(state: PolicyState) -> bool:
    """Whether the way last chosen leads back, seen from the desired heading (route mode only: the last resort
    where no other way is valid, which a flight can follow a long way, the camera turning with it)."""
    path = state.last_path_ne
    if not state.route_given or path is None or state.desired_yaw_rad is None or len(path) < 2:
        return False
    d = path[-1] - path[0]
    if float(d @ d) < 1e-6:
        return False
    return turn_class(math.atan2(float(d[1]), float(d[0])) - state.desired_yaw_rad) == "back"


def route_events(before: RouteSnapshot, state: PolicyState, local_map: LocalMap) -> list[str]:
    """Lines for what changed since `before`: a junction taken, a choice given back to the route, a retreat, the
    heading turned without either (a bend, or the way out of a place given up), or a way back taken (route mode).
    Exploring (no route, no goal heading), the heading drifts with every way chosen: only retreats are events there."""
    at = f"at ({local_map.window_north_m:.1f}, {local_map.window_east_m:.1f}) N/E"
    heading = "none" if state.desired_yaw_rad is None else f"{math.degrees(state.desired_yaw_rad):.0f} deg"
    if len(state.decisions) > before.decisions:
        d = state.decisions[-1]
        return [f"junction at ({d.north_m:.1f}, {d.east_m:.1f}) N/E: took {d.choice}, heading {heading}"]
    lines = []
    if len(state.route) > len(before.route):
        lines.append(f"{at}: {state.route[0]!r} given back (that junction was none), route {list(state.route)}")
    if state.retreats > before.retreats and not lines:
        lines.append(f"{at}: no way on for {before.stuck + 1} maps: backing out, heading {heading}")
    elif (
        (state.route_given or state.goal_heading_rad is not None)
        and before.desired_yaw_rad is not None
        and state.desired_yaw_rad is not None
        and not lines
    ):
        turned = float(wrap_angle_rad(state.desired_yaw_rad - before.desired_yaw_rad))
        if abs(turned) >= TURNED_RAD:
            lines.append(f"{at}: heading turned {math.degrees(turned):+.0f} deg to {heading} (no route choice used)")
    if going_back(state) and not before.going_back and not lines:
        lines.append(f"{at}: the way chosen leads back (no valid way on), heading {heading}")
    return lines
