"""Checking a plan (a polyline in NED at the flight height) against a local map and the geofence.

Shared by the ground station (which never proposes what it would refuse) and the onboard pilot
(which checks every plan against the newest map before flying it). Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.frames import GridSpec, WindowPose, ned_to_grid
from common.messages import LocalMap

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""


def clearance_map_m(local_map: LocalMap) -> Array:
    """Distance (m) from each cell centre to the nearest occupied cell, shape (rows, cols)."""
    occupied = local_map.grid[0].astype(bool)
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    return ndimage.distance_transform_edt(~occupied) * local_map.resolution_m


def polyline_samples(points_ne: Array, step_m: float) -> Array:
    """Points along a polyline (N, 2) at most `step_m` apart, endpoints included."""
    out = [points_ne[:1]]
    for a, b in zip(points_ne[:-1], points_ne[1:], strict=True):
        n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / step_m)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)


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
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        return Verdict(False, f"plan has shape {pts.shape}, expected (N >= 2, 2)")
    if not np.all(np.isfinite(pts)):
        return Verdict(False, "plan contains NaN or inf")
    if np.any(np.linalg.norm(pts - home_ne, axis=1) > geofence_radius_m):
        return Verdict(False, "plan leaves the geofence")
    rows, cols = local_map.grid.shape[1:]
    spec = GridSpec(rows, cols, local_map.resolution_m)
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    dist = clearance_map_m(local_map) if clearance_m is None else clearance_m
    rc = ned_to_grid(polyline_samples(pts, local_map.resolution_m / 2), window, spec)
    idx = np.floor(rc).astype(int)
    inside = (idx[:, 0] >= 0) & (idx[:, 0] < rows) & (idx[:, 1] >= 0) & (idx[:, 1] < cols)
    idx = idx[inside]
    # A cell centre within radius + half a cell diagonal of an obstacle may put the drone in it.
    margin = drone_radius_m + 0.5 * local_map.resolution_m
    near = dist[idx[:, 0], idx[:, 1]] < margin
    if near.any():
        first = rc[inside][int(np.argmax(near))]
        return Verdict(False, f"plan passes within {drone_radius_m:.2f} m of an obstacle at cell ({first[0]:.0f}, {first[1]:.0f})")
    return Verdict(True)
