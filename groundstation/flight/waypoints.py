"""TPNet + geodesic: waypoints from a proposal by a shortest path to where the proposal leaves the map.

The paper trains TSNet on an RRT* + B-spline path from the drone to the far end of the proposal.
This module computes such a path directly (the paper's "TPNet + RRT*" baseline, with the exact
geodesic labeller instead of RRT*), with one Dijkstra from the drone per scene over cells
`clearance_cells` from obstacles (5.5 cells: a 0.2 m drone radius plus margin for segments that
cross cell corners; a narrower 3-cell pass is tried where nothing is reachable).

Where a proposal ends: a way to go leaves what the window knows, at the window's border or at
unknown space, so a proposal's end candidates are the connected patches of its confident cells
(>= `rel_threshold` of its peak, grown by `reach_cells`: heat that fades just short of an exit
still leaves through it) in that exit band. A patch ends where the goal labeller
(`groundstation.datagen.goals`) puts a goal in a cluster: among its cells of near-best clearance (the
middle of a doorway, not the side the heat leans to), the one nearest the patch's heat-weighted
bearing from the drone, farthest out on ties. One proposal often spills into a second way, and two
proposals often share one, so the ends are chosen jointly: candidates in order of probability
mass, each head takes its own best candidate that is `separation_cells` from every end already
taken; a head left without one takes the best free candidate of any head (a way another head saw
second), else its own best. With a TPNet that has an end head (`train.end_head`), the patch's bearing
is weighted by heat times the head's end map (where TPNet expects the way to end) instead of by heat
alone.
A head with no candidate ends at its farthest cell above `fallback_rel_threshold` of its peak. The
chosen ends get shortest paths, B-spline smoothed to T waypoints (all of a pass's paths in one call:
`geodesic.smooth_paths`): collision-free at that clearance
by construction; slower than TSNet (milliseconds per scene on a CPU). Proposals with no reachable
end keep the fallback waypoints. The thresholds are chosen on the validation splits only (how, and
what else was tried: docs/experiments/).

`repair_colliding` is the cheaper middle way (`planner.waypoints = 'checked'`): TSNet's waypoints
are kept where they clear every obstacle by the drone radius (`colliding`, the eval's check) and only
the others are replaced by the geodesic path in the same proposal, so the Dijkstra (and TPNet's end
head, in `Planner`) runs only in scenes where TSNet cut a corner.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.grid_geometry import collides
from common.messages import GridChannel
from groundstation.flight import geodesic as geo
from groundstation.flight import kernels
from groundstation.flight.geodesic import bearing_rad

Point = tuple[float, float]


@dataclass(frozen=True)
class EndParams:
    rel_threshold: float = 0.6  # a proposal's confident cells: at least this share of its peak
    edge_margin_cells: int = 3  # the window-border band where a way leaves the window
    unknown_ring_cells: int = 2  # cells this close to unknown space are where a way leaves the map
    # (traversable cells keep 1.5 cells off unknown, so 1 would mean the window border only; 3 picked up
    # the camera's field-of-view edges on the real maps as ends)
    reach_cells: int = 3  # confident cells this close to the exit band still reach it (real maps' heat stops short)
    min_dist_cells: float = 16.0  # ends nearer than 0.8 m of path are the camera's blind wedge, not a way
    separation_cells: float = 20.0  # two ends closer than 1 m are one way (the goal labeller merges at 1 m too)
    fallback_rel_threshold: float = 0.8  # no exit: the farthest cell above this share of the peak
    good_clearance_frac: float = 0.7  # a patch's end cells: clearance within this share of the patch's best
    clearance_cap_cells: float = 6.0  # more clearance than this does not make a better end


def exit_band(grid: NDArray[np.uint8], p: EndParams, unknown: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """(H, W) cells where a path leaves what the window knows: its border band and unknown's rim (the cells
    within `unknown_ring_cells` 8-connected steps of unknown space). unknown: the caller's
    `geodesic.effective_unknown(grid)`, if it has it."""
    _, h, w = grid.shape
    m = p.edge_margin_cells
    band = np.zeros((h, w), dtype=bool)
    band[:m, :] = band[-m:, :] = band[:, :m] = band[:, -m:] = True
    unknown = geo.effective_unknown(grid) if unknown is None else unknown
    if p.unknown_ring_cells < 1:  # scipy's meaning of iterations < 1: dilate until nothing changes
        return band | ndimage.binary_dilation(unknown, structure=np.ones((3, 3), bool), iterations=p.unknown_ring_cells)
    # r dilations by the 3 x 3 square are one by the (2r + 1) square: a separable max filter
    ring = ndimage.maximum_filter(unknown, size=2 * p.unknown_ring_cells + 1, mode="constant", cval=False)
    return band | ring


def diamond_max(a: NDArray[np.floating], radius_cells: int) -> NDArray[np.floating]:
    """(..., H, W) -> the maximum over each cell's cells within `radius_cells` 4-connected steps, inside the
    grid: a max filter with a diamond footprint (as scipy's with mode 'reflect', which for a max adds nothing
    nearer than the footprint), as `radius_cells` cross-shaped steps on array slices (~10x cheaper)."""
    out = np.array(a, copy=True)
    for _ in range(radius_cells):
        step = out.copy()
        np.maximum(step[..., 1:, :], out[..., :-1, :], out=step[..., 1:, :])
        np.maximum(step[..., :-1, :], out[..., 1:, :], out=step[..., :-1, :])
        np.maximum(step[..., :, 1:], out[..., :, :-1], out=step[..., :, 1:])
        np.maximum(step[..., :, :-1], out[..., :, 1:], out=step[..., :, :-1])
        out = step
    return out


def usable_cells(dist: NDArray[np.float64], exits: NDArray[np.bool_], p: EndParams) -> NDArray[np.bool_]:
    """(H, W) cells a way may end at: in the exit band, reachable, and not in the camera's blind wedge."""
    return np.asarray(exits & np.isfinite(dist) & (dist >= p.min_dist_cells))


def end_candidates(
    rel: NDArray[np.floating],
    dist: NDArray[np.float64],
    exits: NDArray[np.bool_],
    clearance: NDArray[np.float64],
    p: EndParams,
    end_prob: NDArray[np.floating] | None = None,
    peak: NDArray[np.floating] | None = None,
) -> list[tuple[float, int, Point]]:
    """(mass, head, end) for every patch of a head's confident cells in the exit band, largest mass first.

    rel (k, H, W): each proposal scaled to a peak of 1, or with `peak` (k,) the proposals themselves, read as
    rel / peak (the same numbers, divided only at the cells read); dist (H, W): geodesic distance from the drone;
    clearance (H, W): distance from the edge of the traversable space, in cells (read only at the
    `usable_cells`, and only up to `clearance_cap_cells`); end_prob (k, H, W): TPNet's end maps, if it has them.

    Every head's patches are found in one labelling (8-connected within a head's map, never across heads)
    and each patch's end (`geodesic.way_end_index`'s rule) in one compiled pass over all patches
    (`kernels.patch_ends`; the rule as per-patch reductions in numpy: `patch_ends_reference`)."""
    k, h, w = rel.shape
    usable = np.flatnonzero(usable_cells(dist, exits, p))  # only these cells are read, for every head
    rel = np.ascontiguousarray(rel)
    peak = np.ones(k, dtype=rel.dtype) if peak is None else np.asarray(peak, dtype=rel.dtype)
    rel_u = rel.reshape(k, -1)[:, usable] / peak[:, None]
    # cells up to reach_cells beyond a head's confident ones count, with their confident neighbour's heat
    # (within reach_cells 4-connected steps: `diamond_max`, computed only where it is read: the usable cells
    # below the threshold)
    grown = kernels.diamond_max_cells(rel, usable, p.reach_cells, p.rel_threshold, peak) if p.reach_cells else rel_u
    confident = rel_u >= p.rel_threshold
    near = (grown >= p.rel_threshold) & ~confident
    heat = np.where(near, grown, rel_u)
    head_of, at = np.nonzero(confident | near)  # head-major, raster order inside a head
    # the patches: 8-connected within a head's map, never across heads (`kernels.label_cells`, scipy's labels)
    labels, n = kernels.label_cells(head_of * (h * w) + usable[at], h, w)
    if n == 0:
        return []
    # each patch's mass, head and end in one compiled pass (`patch_ends_reference`: the rule in numpy)
    mass, heads, end_cell = kernels.patch_ends(
        labels,
        n,
        np.ascontiguousarray(head_of),
        np.ascontiguousarray(at),
        heat,
        usable,
        np.zeros(0, np.float32) if end_prob is None else np.ascontiguousarray(end_prob).reshape(-1),
        np.array([1e-12], dtype=np.float32 if end_prob is None else end_prob.dtype),  # numpy's end_prob + 1e-12
        _cell_bearings(h, w).reshape(-1),
        np.ascontiguousarray(clearance, dtype=np.float64).reshape(-1),
        np.ascontiguousarray(dist, dtype=np.float64).reshape(-1),
        p.clearance_cap_cells,
        p.good_clearance_frac,
        END_TIE_RAD,
    )
    out = [
        (float(m), int(hd), (float(c // w) + 0.5, float(c % w) + 0.5))
        for m, hd, c in zip(mass, heads, end_cell, strict=True)
    ]
    out.sort(key=lambda c: -c[0])
    return out


END_TIE_RAD = 0.02  # a patch's end ties: within ~1 cell at 50 cells of its mid bearing


def patch_ends_reference(
    labels: NDArray[np.int32],
    head_of: NDArray[np.intp],
    at: NDArray[np.intp],
    heat: NDArray[np.floating],
    usable: NDArray[np.intp],
    end_prob: NDArray[np.floating] | None,
    dist: NDArray[np.float64],
    clearance: NDArray[np.float64],
    p: EndParams,
) -> tuple[NDArray[np.float64], NDArray[np.intp], NDArray[np.intp]]:
    """`kernels.patch_ends` in numpy, per-patch reductions over all patches at once (the tests hold the kernel to
    it): labels (M,) 1..n of the cells (head_of, usable[at]) -> each patch's mass, head and end cell."""
    h, w = dist.shape
    by_patch = np.argsort(labels, kind="stable")  # by patch, raster order inside each
    head_of, at = head_of[by_patch], at[by_patch]
    cells = head_of * (h * w) + usable[at]
    patch = labels[by_patch] - 1
    starts = np.flatnonzero(np.r_[True, patch[1:] != patch[:-1]])
    pix = usable[at]
    weights = heat[head_of, at].astype(np.float64)
    bearings = _cell_bearings(h, w).reshape(-1)[pix]
    bearing_w = weights if end_prob is None else weights * (end_prob.reshape(-1)[cells] + 1e-12)
    clear = np.minimum(clearance.reshape(-1)[pix], p.clearance_cap_cells)
    good = clear >= p.good_clearance_frac * np.maximum.reduceat(clear, starts)[patch]
    gw = np.where(good, bearing_w, 0.0)
    total = np.add.reduceat(gw, starts)
    sin_mean = np.add.reduceat(gw * np.sin(bearings), starts) / total
    mid = np.arctan2(sin_mean, np.add.reduceat(gw * np.cos(bearings), starts) / total)
    off = np.where(good, np.abs((bearings - mid[patch] + math.pi) % (2 * math.pi) - math.pi), np.inf)
    tie = off <= np.minimum.reduceat(off, starts)[patch] + END_TIE_RAD
    far = np.where(tie, dist.reshape(-1)[pix], -np.inf)
    best = far == np.maximum.reduceat(far, starts)[patch]
    _, first = np.unique(patch[best], return_index=True)  # the first farthest tie of each patch, as argmax takes
    end_cell = pix[np.flatnonzero(best)[first]]
    return np.add.reduceat(weights, starts), cells[starts] // (h * w), end_cell


@functools.lru_cache(maxsize=8)
def _cell_bearings(h: int, w: int) -> NDArray[np.float64]:
    """(H, W) bearing of every cell centre from the drone at the window's centre (read-only, shared)."""
    rr, cc = np.mgrid[0:h, 0:w]
    out = bearing_rad(np.stack([rr.ravel() + 0.5, cc.ravel() + 0.5], axis=1), (h / 2.0, w / 2.0)).reshape(h, w)
    out.setflags(write=False)
    return out


def choose_ends(
    cands: list[tuple[float, int, Point]], heads: list[int], taken: list[Point], separation_cells: float
) -> dict[int, Point]:
    """One end per head from `end_candidates`, kept `separation_cells` apart where the candidates allow."""
    ends: dict[int, Point] = {}
    cand_rc = np.array([q for _, _, q in cands], dtype=np.float64).reshape(-1, 2)
    # each candidate's distance to the nearest end placed so far (the taken ones, then ours): a candidate is free
    # while that is >= separation_cells, as it is to every placed end
    nearest = np.full(len(cands), np.inf)

    def place_at(q: Point) -> None:
        np.minimum(nearest, np.hypot(q[0] - cand_rc[:, 0], q[1] - cand_rc[:, 1]), out=nearest)

    for q in taken:
        place_at(q)
    wanted = set(heads)
    for c, (_, head, q) in enumerate(cands):  # each head's own ways first, the most confident ways first
        if head in wanted and head not in ends and nearest[c] >= separation_cells:
            ends[head] = q
            place_at(q)
    for head in heads:  # a head whose ways are all taken: a way another head saw, else its own best
        if head in ends:
            continue
        free = np.flatnonzero(nearest >= separation_cells)
        own = next((q for _, h, q in cands if h == head), None)
        spare = cands[int(free[0])][2] if len(free) else own
        if spare is not None:
            ends[head] = spare
            place_at(spare)
    return ends


CLEARANCES_CELLS = (5.5, 3.0)  # the passes' path clearances (module doc)


@dataclass
class SceneSetup:
    """The goal-independent part of `geodesic_waypoints` for one grid, the same for every head and for any
    TPNet output: so a planner can compute it while the network runs (`scene_setup`).

    exits: `exit_band`; levels: (path space, smoothing space) per pass, flat; fields: per pass, once computed, the
    Dijkstra field from the drone in its path space (distances, predecessors) and the capped clearance at the
    cells `end_candidates` reads."""

    grid: NDArray[np.uint8]
    params: EndParams
    clearances_cells: tuple[float, ...]
    exits: NDArray[np.bool_]
    levels: list[NDArray[np.bool_]]
    fields: dict[int, tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]]

    def field(self, i: int) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.float64]]:
        """Pass i's (distances, predecessors, capped clearance), computed on first use."""
        if i not in self.fields:
            trav = self.levels[2 * i]
            h, w = trav.shape
            dist, pred = geo.geodesic_field(trav, (h / 2.0, w / 2.0))
            p = self.params
            # the capped clearance at the cells end_candidates reads, not a distance transform of the whole grid
            clearance = kernels.capped_clearance(trav, usable_cells(dist, self.exits, p), p.clearance_cap_cells)
            self.fields[i] = (dist, pred, clearance)
        return self.fields[i]


def scene_setup(
    grid: NDArray[np.uint8],
    clearances_cells: tuple[float, ...] = CLEARANCES_CELLS,
    params: EndParams | None = None,
    passes: int = 1,
) -> SceneSetup:
    """`SceneSetup` of grid (4, H, W) with the fields of its first `passes` passes computed (the first pass
    serves almost every head; later ones are computed when a head needs them)."""
    p = params or EndParams()
    unknown = geo.effective_unknown(grid)  # computed once for the exits and every pass
    _, h, w = grid.shape
    # every pass's spaces from one pair of distance transforms; the space smoothing may use keeps a little less
    levels = geo.scene_traversable_levels(grid, (h / 2.0, w / 2.0), tuple(_pass_clearances(clearances_cells)), unknown)
    setup = SceneSetup(grid, p, tuple(clearances_cells), exit_band(grid, p, unknown), levels, {})
    for i in range(min(passes, len(clearances_cells))):
        setup.field(i)
    return setup


def geodesic_waypoints(
    grid: NDArray[np.uint8],
    prob: NDArray[np.floating],
    fallback: NDArray[np.float32],
    clearances_cells: tuple[float, ...] = CLEARANCES_CELLS,
    params: EndParams | None = None,
    taken: list[Point] | None = None,
    end_prob: NDArray[np.floating] | None = None,
    batched: bool = False,
    setup: SceneSetup | None = None,
) -> NDArray[np.float32]:
    """grid (4, H, W) uint8, prob (k, H, W) traversable probability, fallback (k, T, 2) -> (k, T, 2) float32.

    taken: ends of other trajectories of the scene (row, col) that the chosen ends keep away from;
    end_prob (k, H, W): TPNet's end maps (None: ends by the goal labeller's rule); batched: every path smoothed in
    one call (`geodesic.smooth_paths`) instead of scipy's smoothing spline per path (`geodesic.smooth_waypoints`);
    setup: this grid's `scene_setup` with these clearances and params, if the caller made it already."""
    if setup is None:
        setup = scene_setup(grid, clearances_cells, params, passes=0)
    elif (
        not np.array_equal(setup.grid, grid)
        or setup.clearances_cells != tuple(clearances_cells)
        or setup.params != (params or EndParams())
    ):
        raise ValueError("setup: made for another grid, clearances or params")
    # each proposal scaled to a peak of 1 (rel = prob / peak), divided only at the cells read: a (k, H, W)
    # quotient would cost a pass over every map and, fresh memory, its page faults
    peak = np.maximum(prob.reshape(prob.shape[0], -1).max(axis=1), 1e-6)
    out = fallback.astype(np.float32).copy()
    todo = list(range(prob.shape[0]))
    ends: list[Point] = list(taken or [])
    for i in range(len(clearances_cells)):
        todo = _pass(prob, peak, setup, i, out, todo, ends, end_prob, batched)
        if not todo:
            break
    return out


def _pass_clearances(clearances_cells: tuple[float, ...]) -> list[float]:
    """(path clearance, smoothing clearance) per pass, flat."""
    return [c for clearance in clearances_cells for c in (clearance, clearance * 0.75)]


def _pass(
    prob: NDArray[np.floating],
    peak: NDArray[np.floating],
    setup: SceneSetup,
    i_pass: int,
    out: NDArray[np.float32],
    todo: list[int],
    ends: list[Point],
    end_prob: NDArray[np.floating] | None,
    batched: bool = False,
) -> list[int]:
    """Fill out[k] for the heads in `todo` that reach an end in pass `i_pass`'s path space (paths) and
    smoothing space at its clearance; returns the rest. prob / peak: each proposal scaled to a peak of 1."""
    trav, space = setup.levels[2 * i_pass], setup.levels[2 * i_pass + 1]
    exits, p = setup.exits, setup.params
    h, w = trav.shape
    start = (h / 2.0, w / 2.0)
    dist, pred, clearance = setup.field(i_pass)
    cands = end_candidates(
        _heads(prob, todo), dist, exits, clearance, p, None if end_prob is None else _heads(end_prob, todo), peak[todo]
    )
    chosen = choose_ends(cands, list(range(len(todo))), ends, p.separation_cells)
    goals: list[tuple[int, Point]] = [(todo[i], q) for i, q in chosen.items()]
    reachable = np.isfinite(dist)
    for i, k in enumerate(todo):
        if i in chosen:
            continue
        cand = reachable & (prob[k] / peak[k] >= p.fallback_rel_threshold)
        if cand.any():
            gi = int(np.where(cand, dist, -np.inf).reshape(-1).argmax())
            goals.append((k, (gi // w + 0.5, gi % w + 0.5)))
    if not goals:
        return todo
    done = set()
    # heads that end at the same cell get the same path and the same smoothing: computed once per end
    unique = list(dict.fromkeys(q for _, q in goals))
    paths = geo.geodesic_paths(trav, start, np.array(unique), field=(dist, pred), exact=False)
    ok: list[Point] = []
    found: list[NDArray[np.float64]] = []
    for q, path in zip(unique, paths, strict=True):
        if path is not None and len(path) >= 2:
            ok.append(q)
            found.append(path)
    if batched:  # every path's smoothing at once (`geodesic.smooth_paths`: its fits are matrix products over all paths)
        smoothed = list(geo.smooth_paths(space, found, out.shape[1]).astype(np.float32))
    else:
        smoothed = [geo.smooth_waypoints(space, path, out.shape[1]).astype(np.float32) for path in found]
    for k, q in goals:
        if q in ok:
            out[k] = smoothed[ok.index(q)]
            ends.append(q)
            done.add(k)
    return [k for k in todo if k not in done]


def _heads(maps: NDArray[np.floating], todo: list[int]) -> NDArray[np.floating]:
    """maps[todo] (todo: sorted head indices), without copying the maps where todo is every head."""
    return maps if len(todo) == len(maps) else maps[todo]


def colliding(grid: NDArray[np.uint8], waypoints: NDArray[np.float32], radius_cells: float) -> NDArray[np.bool_]:
    """grid (4, H, W), waypoints (k, T, 2) -> (k,) bool: the polyline comes within `radius_cells` of an
    occupied cell (the eval's check)."""
    clearance = ndimage.distance_transform_edt(grid[GridChannel.OCCUPIED] == 0)
    return np.array([collides(w, clearance, radius_cells) for w in waypoints], dtype=bool)


def repair_colliding(
    grid: NDArray[np.uint8],
    prob: NDArray[np.floating],
    waypoints: NDArray[np.float32],
    radius_cells: float,
    end_prob: NDArray[np.floating] | None = None,
    bad: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """grid (4, H, W), prob (k, H, W), waypoints (k, T, 2) -> (waypoints, repaired (k,) bool); end_prob as
    in `geodesic_waypoints`; bad: `colliding`'s answer, if the caller has it.

    Proposals whose polyline comes within `radius_cells` of an occupied cell get `geodesic_waypoints`
    (ends kept apart from the kept trajectories' ends; where no end is reachable the original stays,
    flagged repaired=False)."""
    if bad is None:
        bad = colliding(grid, waypoints, radius_cells)
    out = waypoints.astype(np.float32).copy()
    if bad.any():
        kept: list[Point] = [(float(w[-1, 0]), float(w[-1, 1])) for w in waypoints[~bad]]
        out[bad] = geodesic_waypoints(
            grid, prob[bad], out[bad], taken=kept, end_prob=None if end_prob is None else end_prob[bad]
        )
    repaired = bad & np.any(out != waypoints, axis=(1, 2))
    return out, repaired
