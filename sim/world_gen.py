"""Procedural, seeded indoor worlds: corridors with L/T/X junctions, rooms joined by doors, halls with
pillars, clutter, dead ends, and a maze-like mix of junctions (see `generate_world`).

Corridor worlds are built as free rectangles (segments and junction nodes) on axis-aligned headings,
rasterised at 5 cm and extruded by `sim.world.world_from_grid`; pillars and furniture are added as
exact boxes. The same (kind, seed, parameters) always gives the same world. Headings follow NED yaw:
0 = north, +pi/2 = east; "left" is a quarter turn anticlockwise seen from above (yaw - pi/2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.frames import PoseNED
from sim.world import Junction, World, WorldError, world_from_grid

KINDS = ("corridor_L", "corridor_T", "corridor_X", "rooms", "hall_pillars", "clutter", "dead_end", "maze")
BUILD_RES_M = 0.05  # raster step of generated walls: widths and lengths snap to 5 cm
_TURN = {"left": -math.pi / 2, "straight": 0.0, "right": math.pi / 2}


@dataclass(frozen=True)
class GenParams:
    """Knobs shared by all kinds; defaults give the issue's ranges."""

    wall_height_m: float = 2.6
    flight_height_m: float = 1.0
    width_range_m: tuple[float, float] = (0.9, 4.0)
    segment_range_m: tuple[float, float] = (4.0, 8.0)
    n_junctions: int = 3


def _dir(heading_rad: float) -> np.ndarray:
    """Unit (north, east) vector of a heading, exact on the four axes."""
    return np.array([round(math.cos(heading_rad), 12), round(math.sin(heading_rad), 12)])


def _snap(x: float) -> float:
    return round(x / BUILD_RES_M) * BUILD_RES_M


Rect = tuple[float, float, float, float]  # north_min, north_max, east_min, east_max


def _seg_rect(p0: np.ndarray, p1: np.ndarray, width_m: float, back_m: float = 0.0) -> Rect:
    """Free rectangle of an axis-aligned corridor segment p0 -> p1 (extended back by back_m)."""
    d = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-9)
    a = p0 - back_m * d
    h = width_m / 2
    n0, n1 = sorted((a[0], p1[0]))
    e0, e1 = sorted((a[1], p1[1]))
    if abs(d[0]) > 0.5:  # runs north-south
        return n0, n1, e0 - h, e1 + h
    return n0 - h, n1 + h, e0, e1


def _overlap(a: Rect, b: Rect, margin: float) -> bool:
    return not (a[1] + margin <= b[0] or b[1] + margin <= a[0] or a[3] + margin <= b[2] or b[3] + margin <= a[2])


def _raster_world(free_rects: list[Rect], params: GenParams, margin_m: float = 0.5, **kwargs: Any) -> World:
    """Everything within the rectangles' bounds (+margin) that no free rectangle covers is solid."""
    r = np.asarray(free_rects)
    origin_n = math.floor((r[:, 0].min() - margin_m) / BUILD_RES_M) * BUILD_RES_M
    origin_e = math.floor((r[:, 2].min() - margin_m) / BUILD_RES_M) * BUILD_RES_M
    rows = math.ceil((r[:, 1].max() + margin_m - origin_n) / BUILD_RES_M)
    cols = math.ceil((r[:, 3].max() + margin_m - origin_e) / BUILD_RES_M)
    free = np.zeros((rows, cols), dtype=bool)
    for n0, n1, e0, e1 in free_rects:
        i0 = max(0, math.ceil((n0 - origin_n) / BUILD_RES_M - 0.5 - 1e-9))
        i1 = math.floor((n1 - origin_n) / BUILD_RES_M - 0.5 + 1e-9) + 1
        j0 = max(0, math.ceil((e0 - origin_e) / BUILD_RES_M - 0.5 - 1e-9))
        j1 = math.floor((e1 - origin_e) / BUILD_RES_M - 0.5 + 1e-9) + 1
        free[i0:i1, j0:j1] = True
    return world_from_grid(~free, BUILD_RES_M, params.wall_height_m, (origin_n, origin_e), **kwargs)


# --------------------------------------------------------------------------- corridor networks


def _corridor_network(
    rng: np.random.Generator,
    exits_per_junction: list[tuple[str, ...]],
    route: Sequence[str] | None,
    params: GenParams,
    kind: str,
    seed: int,
) -> World:
    """A route through junctions; exits not taken become dead-end side branches."""
    w_lo, w_hi = params.width_range_m
    s_lo, s_hi = params.segment_range_m
    for _attempt in range(200):
        pos = np.zeros(2)
        heading = 0.0
        width = _snap(rng.uniform(w_lo, w_hi))
        segs: list[tuple[np.ndarray, np.ndarray, float, float]] = []  # p0, p1, width, heading
        nodes: list[tuple[np.ndarray, list[tuple[float, float]]]] = []  # centre, [(width, heading)] meeting
        junctions: list[Junction] = []
        choices: list[str] = []
        centre = [pos.copy()]
        for k, exits in enumerate(exits_per_junction):
            length = _snap(rng.uniform(s_lo, s_hi))
            p1 = pos + length * _dir(heading)
            segs.append((pos, p1, width, heading))
            choice = route[k] if route is not None else str(rng.choice(sorted(exits)))
            meeting = [(width, heading)]
            new_width = _snap(rng.uniform(w_lo, w_hi))
            for ex in exits:
                h = heading + _TURN[ex]
                if ex == choice:
                    meeting.append((new_width, h))
                    continue
                stub_w = _snap(rng.uniform(w_lo, w_hi))
                stub = _snap(rng.uniform(2.5, 5.0))
                segs.append((p1, p1 + stub * _dir(h), stub_w, h))
                meeting.append((stub_w, h))
            nodes.append((p1, meeting))
            junctions.append(Junction(float(p1[0]), float(p1[1]), float(heading), tuple(exits), choice, float(width)))
            choices.append(choice)
            heading = heading + _TURN[choice]
            pos, width = p1, new_width
            centre.append(p1.copy())
        length = _snap(rng.uniform(s_lo, s_hi))
        end = pos + length * _dir(heading)
        segs.append((pos, end, width, heading))
        centre.append(end - 0.6 * _dir(heading))  # the route stops short of the closing wall
        rects = [_seg_rect(p0, p1, w, back_m=1.0 if i == 0 else 0.0) for i, (p0, p1, w, _h) in enumerate(segs)]
        # segments touching the same node are expected to meet; any other contact is a self-crossing
        ends = [(tuple(np.round(p0, 6)), tuple(np.round(p1, 6))) for p0, p1, _w, _h in segs]
        crossing = any(
            _overlap(rects[a], rects[b], 0.6) and not (set(ends[a]) & set(ends[b]))
            for a in range(len(rects))
            for b in range(a + 1, len(rects))
        )
        if crossing:
            continue
        node_rects = []
        for c, meeting in nodes:
            ns = [w for w, h in meeting if abs(_dir(h)[1]) > 0.5]  # widths of east-west corridors: north extent
            es = [w for w, h in meeting if abs(_dir(h)[0]) > 0.5]  # widths of north-south corridors: east extent
            hn, he = max(ns, default=0.0) / 2, max(es, default=0.0) / 2
            node_rects.append((c[0] - hn, c[0] + hn, c[1] - he, c[1] + he))
        start = PoseNED.from_yaw(0.0, 0.0, -params.flight_height_m, 0.0)
        dead_ends = [p1.tolist() for p0, p1, _w, _h in segs[1:] if not any(np.allclose(p1, c) for c in centre[:-1])]
        return _raster_world(
            rects + node_rects,
            params,
            name=f"{kind}-{seed}",
            kind=kind,
            seed=seed,
            start=start,
            junctions=junctions,
            route=choices,
            centerline_ne=np.asarray(centre),
            extras={"dead_ends_ne": dead_ends},
        )
    raise WorldError(f"could not lay out a non-crossing {kind} for seed {seed}; try another seed")


# --------------------------------------------------------------------------- rooms, halls, clutter


def _rooms(rng: np.random.Generator, params: GenParams, seed: int) -> World:
    nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))  # rooms along north, along east
    wall = 0.2
    north_edges = np.concatenate([[0.0], np.cumsum([_snap(rng.uniform(3.0, 6.0)) for _ in range(nx)])]) - 1.5
    east_edges = np.concatenate([[0.0], np.cumsum([_snap(rng.uniform(3.0, 6.0)) for _ in range(ny)])])
    east_edges -= _snap(east_edges[1] / 2)  # first room roughly centred on east = 0
    rooms = {
        (a, b): (
            north_edges[a] + wall / 2,
            north_edges[a + 1] - wall / 2,
            east_edges[b] + wall / 2,
            east_edges[b + 1] - wall / 2,
        )
        for a in range(nx)
        for b in range(ny)
    }
    # random spanning tree over the room lattice (randomised Prim), so every room is reachable
    tree: dict[tuple[int, int], tuple[int, int] | None] = {(0, 0): None}
    frontier = [((0, 0), n) for n in ((1, 0), (0, 1))]
    doors: dict[frozenset[tuple[int, int]], np.ndarray] = {}
    free = list(rooms.values())
    while frontier:
        src, dst = frontier.pop(int(rng.integers(len(frontier))))
        if dst in tree or not (0 <= dst[0] < nx and 0 <= dst[1] < ny):
            continue
        tree[dst] = src
        dw = _snap(rng.uniform(0.9, 1.2))
        if dst[0] != src[0]:  # wall at a north edge
            edge_n = north_edges[max(dst[0], src[0])]
            lo, hi = east_edges[dst[1]] + wall + dw / 2 + 0.2, east_edges[dst[1] + 1] - wall - dw / 2 - 0.2
            e = _snap(rng.uniform(lo, hi))
            free.append((edge_n - wall, edge_n + wall, e - dw / 2, e + dw / 2))
            doors[frozenset((src, dst))] = np.array([edge_n, e])
        else:
            edge_e = east_edges[max(dst[1], src[1])]
            lo, hi = north_edges[dst[0]] + wall + dw / 2 + 0.2, north_edges[dst[0] + 1] - wall - dw / 2 - 0.2
            n = _snap(rng.uniform(lo, hi))
            free.append((n - dw / 2, n + dw / 2, edge_e - wall, edge_e + wall))
            doors[frozenset((src, dst))] = np.array([n, edge_e])
        frontier += [(dst, (dst[0] + da, dst[1] + db)) for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1))]

    def centre_of(room: tuple[int, int]) -> np.ndarray:
        r = rooms[room]
        return np.array([(r[0] + r[1]) / 2, (r[2] + r[3]) / 2])

    def chain(room: tuple[int, int]) -> list[tuple[int, int]]:
        out = [room]
        while (parent := tree[out[-1]]) is not None:
            out.append(parent)
        return out[::-1]

    far = max(tree, key=lambda r: (len(chain(r)), r))
    path = chain(far)
    centre = [np.array([0.0, 0.0])]
    for a, b in zip(path[:-1], path[1:], strict=True):
        centre += [doors[frozenset((a, b))], centre_of(b)]
    c0 = centre_of((0, 0))
    start = PoseNED.from_yaw(float(c0[0]), float(c0[1]), -params.flight_height_m, 0.0)
    centre[0] = c0
    return _raster_world(
        free,
        params,
        margin_m=0.3,
        name=f"rooms-{seed}",
        kind="rooms",
        seed=seed,
        start=start,
        centerline_ne=np.asarray(centre),
        extras={"doors_ne": [d.tolist() for d in doors.values()], "rooms": [nx, ny]},
    )


def _hall_pillars(rng: np.random.Generator, params: GenParams, seed: int) -> World:
    length, width = _snap(rng.uniform(12.0, 20.0)), _snap(rng.uniform(8.0, 14.0))
    spacing = _snap(rng.uniform(2.5, 4.0))
    hall = (-1.0, length, -width / 2, width / 2)
    pillars = []
    for n in np.arange(1.5, length - 1.0, spacing):
        # columns at +-spacing/2 ...: the lane e=0 stays open
        for e in np.arange(spacing / 2, width / 2 - 0.5, spacing):
            for sign in (-1.0, 1.0):
                side = _snap(rng.uniform(0.3, 0.6))
                cn = n + rng.uniform(-0.3, 0.3)
                ce = sign * e + rng.uniform(-0.15, 0.15)
                pillars.append([cn - side / 2, cn + side / 2, ce - side / 2, ce + side / 2, -params.wall_height_m, 0.0])
    lane = np.array([[0.0, 0.0], [length - 1.0, 0.0]])
    return _furnished_hall(hall, pillars, params, "hall_pillars", seed, lane, {"pillar_spacing_m": spacing})


def _furnished_hall(
    hall: tuple[float, float, float, float],
    furniture: list[list[float]],
    params: GenParams,
    kind: str,
    seed: int,
    lane: np.ndarray,
    extras: dict[str, Any] | None = None,
) -> World:
    """One hall flown straight along `lane` from the origin, with free-standing boxes in it."""
    world = _raster_world(
        [hall],
        params,
        name=f"{kind}-{seed}",
        kind=kind,
        seed=seed,
        start=PoseNED.from_yaw(0.0, 0.0, -params.flight_height_m, 0.0),
        route=["straight"],
        centerline_ne=lane,
        extras=extras or {},
    )
    world.boxes = np.concatenate([world.boxes, np.asarray(furniture).reshape(-1, 6)])
    return world


def _lane_distance(points: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """Distance of points (N, 2) to a polyline lane (M, 2)."""
    best = np.full(len(points), np.inf)
    for a, b in zip(lane[:-1], lane[1:], strict=True):
        ab = b - a
        t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return best


def _clutter(rng: np.random.Generator, params: GenParams, seed: int) -> World:
    length, width = _snap(rng.uniform(10.0, 18.0)), _snap(rng.uniform(3.0, 8.0))
    hall = (-1.0, length, -width / 2, width / 2)
    # a wiggling lane kept clear of furniture so the world always has a way through
    lane_n = np.linspace(0.0, length - 1.0, 5)
    lane_e = np.concatenate([[0.0], rng.uniform(-width / 2 + 0.9, width / 2 - 0.9, 3), [0.0]])
    lane = np.column_stack([lane_n, lane_e])
    boxes: list[list[float]] = []
    target = int(rng.integers(10, 25))
    for _ in range(400):
        if len(boxes) >= target:
            break
        sn, se = rng.uniform(0.3, 1.2, 2)
        cn, ce = rng.uniform(0.5, length - 0.5), rng.uniform(-width / 2, width / 2)
        height = rng.uniform(0.3, 2.0)
        corners = np.array([[cn + a * sn / 2, ce + b * se / 2] for a in (-1, 0, 1) for b in (-1, 0, 1)])
        if _lane_distance(corners, lane).min() < 0.7:
            continue
        boxes.append([cn - sn / 2, cn + sn / 2, ce - se / 2, ce + se / 2, -height, 0.0])
    return _furnished_hall(hall, boxes, params, "clutter", seed, lane)


def _dead_end(rng: np.random.Generator, params: GenParams, seed: int) -> World:
    """A corridor that narrows or widens halfway and then ends in a wall."""
    w_lo, w_hi = params.width_range_m
    l1, l2 = _snap(rng.uniform(3.0, 6.0)), _snap(rng.uniform(3.0, 6.0))
    w1, w2 = _snap(rng.uniform(w_lo, w_hi)), _snap(rng.uniform(w_lo, w_hi))
    a, b, c = np.zeros(2), np.array([l1, 0.0]), np.array([l1 + l2, 0.0])
    rects = [_seg_rect(a, b, w1, back_m=1.0), _seg_rect(b, c, w2)]
    return _raster_world(
        rects,
        params,
        name=f"dead_end-{seed}",
        kind="dead_end",
        seed=seed,
        start=PoseNED.from_yaw(0.0, 0.0, -params.flight_height_m, 0.0),
        route=["straight"],
        centerline_ne=np.array([a, b, c - [0.6, 0.0]]),
        extras={"dead_ends_ne": [c.tolist()], "widths_m": [w1, w2]},
    )


# --------------------------------------------------------------------------- entry point

_JUNCTION_EXITS: dict[str, list[tuple[str, ...]]] = {
    "L": [("left",), ("right",)],
    "T": [("left", "right"), ("left", "straight"), ("straight", "right")],
    "X": [("left", "straight", "right")],
}


def generate_world(kind: str, seed: int = 0, route: Sequence[str] | None = None, **overrides: Any) -> World:
    """A procedural world of `kind` (see KINDS) from `seed`; same inputs -> same world.

    `route` (corridor kinds and maze only) forces the choice at each junction, e.g. ["left", "straight"];
    for a maze its length sets the number of junctions, and each junction offers its choice plus others.
    `overrides` set `GenParams` fields (wall_height_m, flight_height_m, width_range_m, segment_range_m,
    n_junctions).
    """
    if kind not in KINDS:
        raise WorldError(f"unknown world kind {kind!r} (known: {', '.join(KINDS)})")
    try:
        params = GenParams(**overrides)
    except TypeError as exc:
        raise WorldError(f"bad world parameter: {exc}") from None
    if not 0.5 <= params.width_range_m[0] <= params.width_range_m[1]:
        raise WorldError(f"width_range_m {params.width_range_m} must be increasing and at least 0.5 m")
    if route is not None and any(c not in _TURN for c in route):
        raise WorldError(f"route {route} must contain only {tuple(_TURN)}")
    rng = np.random.default_rng(seed)
    if kind in ("corridor_L", "corridor_T", "corridor_X"):
        letter = kind[-1]
        options = _JUNCTION_EXITS[letter]
        if route is not None:
            if len(route) != 1:
                raise WorldError(f"{kind} has one junction; route must have one choice, got {route}")
            options = [e for e in options if route[0] in e]
            if not options:
                raise WorldError(f"an {letter} junction cannot be passed with {route[0]!r}")
        exits = options[int(rng.integers(len(options)))]
        return _corridor_network(rng, [exits], route, params, kind, seed)
    if kind == "maze":
        n = len(route) if route is not None else params.n_junctions
        exits_list = []
        for k in range(n):
            letter = str(rng.choice(["L", "T", "X"]))
            options = _JUNCTION_EXITS[letter]
            if route is not None:
                options = [e for e in options if route[k] in e] or _JUNCTION_EXITS["X"]
            exits_list.append(options[int(rng.integers(len(options)))])
        return _corridor_network(rng, exits_list, route, params, kind, seed)
    builders = {"rooms": _rooms, "hall_pillars": _hall_pillars, "clutter": _clutter, "dead_end": _dead_end}
    return builders[kind](rng, params, seed)
