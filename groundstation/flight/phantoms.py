"""Phantom junctions: a way that is only the edge of what the camera has seen.

At take-off the map is one wedge of seen space in the unknown, and the network proposes ways along the wedge's
edges as well as down the corridor: to the policy that is a junction, and the route's next choice goes to it
(lockstep pgm-13, maze-10: 'straight' used in the first second, 4-7 m before the first real junction, which then
took the choice after it). A real junction's side way runs through seen free space; a phantom runs along the unseen
edge. The measure here is the share of a way's points (past its first `SKIP_M`, inside the map) within
`NEAR_UNKNOWN_M` of an unknown cell: over the recorded route decisions the phantoms' side ways 0.5-1.0, every real
junction's 0-0.47 (docs/experiments/flight-benchmark-2026-12-24.md). Judging a junction by it before choosing
delayed real ones (and the phantoms moved to the first map it let through); the policy instead takes the choice as
before and, 1.5 m on, gives a 'straight' choice back to the route if none of the ways it left runs through seen
space and still opens by then (policy `_recheck_phantom`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.frames import GridSpec, WindowPose, ned_to_grid
from common.grid_geometry import polyline_points
from common.messages import GridChannel, LocalMap

NEAR_UNKNOWN_M = 0.2  # a point this close to an unknown cell is on the edge of the seen space
SKIP_M = 0.3  # a way's first points are beside the drone, in seen space either way


def near_unknown(local_map: LocalMap) -> NDArray[np.bool_]:
    """Cells within NEAR_UNKNOWN_M of an unknown cell (unknown ones included)."""
    unknown = local_map.grid[GridChannel.UNKNOWN] != 0
    if not unknown.any():
        return unknown
    return ndimage.distance_transform_edt(~unknown) * local_map.resolution_m <= NEAR_UNKNOWN_M


def edge_share(local_map: LocalMap, way_ne: NDArray[np.floating], near: NDArray[np.bool_]) -> float:
    """Share of the way's points past SKIP_M from its start, of those inside the map, that are near unknown space;
    NaN where none is inside (nothing to judge it by)."""
    pts = polyline_points(np.asarray(way_ne, dtype=np.float64), local_map.resolution_m)
    pts = pts[np.linalg.norm(pts - pts[0], axis=1) >= SKIP_M]
    rows, cols = near.shape
    window = WindowPose(local_map.window_north_m, local_map.window_east_m, local_map.window_yaw_rad)
    rc = np.floor(ned_to_grid(pts, window, GridSpec(rows, cols, local_map.resolution_m))).astype(int)
    inside = (rc >= 0).all(axis=1) & (rc[:, 0] < rows) & (rc[:, 1] < cols)
    if not inside.any():
        return float("nan")
    return float(near[rc[inside, 0], rc[inside, 1]].mean())
