"""Checking a plan (a polyline in NED at the flight height) against a local map and the geofence.

Shared by the ground station (which never proposes what it would refuse) and the onboard pilot
(which checks every plan against the newest map before flying it). Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from common.frames import GridSpec, WindowPose, ned_to_grid
from common.grid_geometry import arc_length, clearance_at, clearance_cells, polyline_points
from common.messages import GridChannel, LocalMap

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Verdict:
    """A judgement of a plan: ok, or why not (`code`: one word, for counters; `reason`: for people)."""

    ok: bool
    code: str = ""
    reason: str = ""

    def __str__(self) -> str:
        return "ok" if self.ok else f"{self.code}: {self.reason}"


ACCEPTED = Verdict(True)


def clearance_map_m(local_map: LocalMap) -> Array:
    """Distance (m) from each cell centre to the nearest occupied cell, shape (rows, cols) (inf: none)."""
    return clearance_cells(local_map.grid[GridChannel.OCCUPIED].astype(bool)) * local_map.resolution_m


ESCAPE_M = 0.5  # a plan that starts within the drone radius must leave it within this much of its length


def safe_length_m(
    waypoints_ne: Array, local_map: LocalMap, drone_radius_m: float, clearance_m: Array | None = None
) -> float:
    """Arc length (m) along the polyline (N, 2) before it first comes within the drone radius of an
    obstacle of the map (inf when it never does). Cells outside the window are not judged.

    A polyline that starts within the radius (a drone pushed there by a gust, a swing wide of a turn, the map
    shifting under it) may leave it: its first ESCAPE_M are judged by getting no closer than the cell it starts
    in until it is out. Refusing every such plan left the drone hovering next to the wall for good. No slack:
    each plan starts where the last one left the drone, so any slack would add up, plan after plan; and a plan
    can only lead a drone away from a wall it is already at, so its sender gains nothing from the exception."""
    pts = np.asarray(waypoints_ne, dtype=np.float64)
    rows, cols = local_map.grid.shape[1:]
    res = local_map.resolution_m
    spec = GridSpec(rows, cols, res)
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    dist_m = clearance_map_m(local_map) if clearance_m is None else clearance_m
    samples = polyline_points(pts, res / 2)
    clear_cells = clearance_at(ned_to_grid(samples, window, spec), dist_m / res, clip=False)
    # A cell centre within radius + half a cell diagonal of an obstacle may put the drone in it.
    near = clear_cells < drone_radius_m / res + 0.5
    arc = arc_length(samples)
    if near[0]:
        out_at_m = float(arc[int(np.argmax(~near))]) if (~near).any() else math.inf
        escape = arc < min(out_at_m, ESCAPE_M)
        closer = escape & (clear_cells < clear_cells[0])
        if closer.any():
            return float(arc[int(np.argmax(closer))])
        if out_at_m > ESCAPE_M:
            return 0.0
        near &= ~escape
    return float(arc[int(np.argmax(near))]) if near.any() else math.inf


WALL_SIDE_M = 0.15  # unknown cells this close to an occupied one are the unseen side of that obstacle


def open_unknown(local_map: LocalMap, clearance_m: Array | None = None, wall_side_m: float = WALL_SIDE_M) -> BoolArray:
    """(rows, cols) the unknown cells farther than `wall_side_m` from every occupied one (`clearance_m`: the
    caller's `clearance_map_m` of this map, if it has it). What is nearer a wall is that wall's unseen side, which
    a plan's clearance from the wall already keeps off; open unknown may hide an obstacle no camera has seen (a
    pole beside the way, outside the camera's view while it was near enough to be marked)."""
    unknown = local_map.grid[GridChannel.UNKNOWN] > 0
    dist_m = clearance_map_m(local_map) if clearance_m is None else clearance_m
    return unknown & (dist_m > wall_side_m)


def disc_offsets(radius_cells: float) -> NDArray[np.int64]:
    """(K, 2) the (row, col) offsets of the cells whose centres are closer than `radius_cells` to a cell's centre."""
    r = int(math.floor(radius_cells))
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dr**2 + dc**2 < radius_cells**2
    return np.stack([dr[keep], dc[keep]], axis=1).astype(np.int64)


NEAR_FIELD_M = 0.3  # the path's first metres beside the drone, which a forward camera facing the way cannot see


def known_free_length_m(
    waypoints_ne: Array,
    local_map: LocalMap,
    skip_m: float = NEAR_FIELD_M,
    radius_m: float = 0.0,
    clearance_m: Array | None = None,
) -> float:
    """Arc length (m) along the polyline (N, 2) that stays on cells the map has seen free: up to the first
    sample, beyond the first `skip_m` (the drone's own cell), on a cell that is not free or outside the
    window, or (with `radius_m`, the airframe's) closer than `radius_m` to open unknown (`open_unknown`;
    `clearance_m` as there): the airframe sweeps that much on either side of the path. The airframe's own
    place, `radius_m` round the first point, is not judged: the drone is in it. What a vehicle may plan to stop
    within: unknown space may hide what the map has not seen."""
    pts = np.asarray(waypoints_ne, dtype=np.float64)
    rows, cols = local_map.grid.shape[1:]
    res = local_map.resolution_m
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    samples = polyline_points(pts, res / 2)
    arc = arc_length(samples)
    rc = np.floor(ned_to_grid(samples, window, GridSpec(rows, cols, res))).astype(int)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    free = np.zeros(len(samples), dtype=bool)
    free[inside] = local_map.grid[GridChannel.FREE][rc[inside, 0], rc[inside, 1]] > 0
    if radius_m > 0:
        unseen = open_unknown(local_map, clearance_m)
        disc = disc_offsets(radius_m / res)
        here = rc[0] + disc  # the airframe's own cells
        keep = (here[:, 0] >= 0) & (here[:, 0] < rows) & (here[:, 1] >= 0) & (here[:, 1] < cols)
        unseen[here[keep, 0], here[keep, 1]] = False
        occupied = np.zeros(len(samples), dtype=bool)
        occupied[inside] = local_map.grid[GridChannel.OCCUPIED][rc[inside, 0], rc[inside, 1]] > 0
        own = np.logical_and.accumulate(np.linalg.norm(samples - samples[0], axis=1) < radius_m)  # until it leaves
        free |= own & ~occupied  # what the drone is in may be unseen, never an obstacle the map has
        near = rc[:, None, :] + disc[None]  # (M, K, 2): each sample's disc of cells
        within = (near[..., 0] >= 0) & (near[..., 0] < rows) & (near[..., 1] >= 0) & (near[..., 1] < cols)
        hit = np.zeros(within.shape, dtype=bool)
        hit[within] = unseen[near[within][:, 0], near[within][:, 1]]
        free &= ~hit.any(axis=1)
    bad = ~free & (arc > skip_m)
    return float(arc[int(np.argmax(bad))]) if bad.any() else float(arc[-1])


def truncate_polyline(points_ne: Array, length_m: float) -> Array:
    """The first `length_m` of a polyline (N, 2), resampled to the same N points."""
    pts = np.asarray(points_ne, dtype=np.float64)
    arc = arc_length(pts)
    s = np.linspace(0.0, min(length_m, float(arc[-1])), len(pts))
    return np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=1)


def check_plan(
    waypoints_ne: Array,
    local_map: LocalMap,
    drone_radius_m: float,
    home_ne: Array,
    geofence_radius_m: float,
    clearance_m: Array | None = None,
) -> Verdict:
    """Is the polyline (N, 2) in NED safe to fly on this map? Cells outside the window are not judged."""
    pts = np.asarray(waypoints_ne, dtype=np.float64)
    bounds = check_bounds(pts, home_ne, geofence_radius_m)
    if not bounds.ok:
        return bounds
    unsafe_at_m = safe_length_m(pts, local_map, drone_radius_m, clearance_m)
    if unsafe_at_m < math.inf:
        return Verdict(
            False, "obstacle", f"plan passes within {drone_radius_m:.2f} m of an obstacle {unsafe_at_m:.2f} m along it"
        )
    return ACCEPTED


def check_bounds(waypoints_ne: Array, home_ne: Array, geofence_radius_m: float) -> Verdict:
    """`check_plan` without the map: a polyline (N >= 2, 2) of finite points inside the geofence."""
    pts = np.asarray(waypoints_ne, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        return Verdict(False, "shape", f"plan has shape {pts.shape}, expected (N >= 2, 2)")
    if not np.all(np.isfinite(pts)):
        return Verdict(False, "not_finite", "plan contains NaN or inf")
    if np.any(np.linalg.norm(pts - home_ne, axis=1) > geofence_radius_m):
        return Verdict(False, "geofence", "plan leaves the geofence")
    return ACCEPTED
