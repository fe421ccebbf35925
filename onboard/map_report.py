"""The map-quality report of a replay: a mosaic of the whole run's occupancy in the world frame, with the
track, so a user sees at a glance whether poses and depth agree (walls drawn once and straight, not
smeared or doubled), and its counters.

Pure numpy (the picture through matplotlib). The mapper's world grid rolls with the vehicle and forgets
what falls off its edge; `Mosaic.merge` copies the observed cells of the rolling grid into a fixed
grid that grows to cover the run (newest observation wins), up to `MAX_SIDE_CELLS` a side.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

MAX_SIDE_CELLS = 4000  # 200 m at 0.05 m: two 16 MB layers


class Mosaic:
    """Occupied / free cells of a run in local NED, cell (i, j) = north i, east j from the origin cell."""

    def __init__(self, resolution_m: float) -> None:
        self.resolution_m = resolution_m
        self.occupied: NDArray[np.bool_] | None = None
        self.free: NDArray[np.bool_] | None = None
        self.origin_ij = (0, 0)  # global cell index (round(north / res), round(east / res)) of [0, 0]
        self.track_ne_m: list[tuple[float, float]] = []
        self.clipped = 0  # merges that would have grown the mosaic past MAX_SIDE_CELLS

    def merge(self, occupied: NDArray[np.bool_], free: NDArray[np.bool_], origin_ne_m: tuple[float, float]) -> None:
        """Copy the observed cells of a world grid (its cell [0, 0] at origin_ne_m) into the mosaic."""
        gi, gj = (int(round(v / self.resolution_m)) for v in origin_ne_m)
        n, m = occupied.shape
        if self.occupied is None or self.free is None:
            self.occupied, self.free, self.origin_ij = occupied.copy(), free.copy(), (gi, gj)
            return
        i0, j0 = min(gi, self.origin_ij[0]), min(gj, self.origin_ij[1])
        i1 = max(gi + n, self.origin_ij[0] + self.occupied.shape[0])
        j1 = max(gj + m, self.origin_ij[1] + self.occupied.shape[1])
        if max(i1 - i0, j1 - j0) > MAX_SIDE_CELLS:
            self.clipped += 1
            return
        if (i0, j0) != self.origin_ij or (i1 - i0, j1 - j0) != self.occupied.shape:
            occ = np.zeros((i1 - i0, j1 - j0), np.bool_)
            fr = np.zeros_like(occ)
            a, b = self.origin_ij[0] - i0, self.origin_ij[1] - j0
            occ[a : a + self.occupied.shape[0], b : b + self.occupied.shape[1]] = self.occupied
            fr[a : a + self.free.shape[0], b : b + self.free.shape[1]] = self.free
            self.occupied, self.free, self.origin_ij = occ, fr, (i0, j0)
        a, b = gi - self.origin_ij[0], gj - self.origin_ij[1]
        seen = occupied | free
        region_occ = self.occupied[a : a + n, b : b + m]
        region_free = self.free[a : a + n, b : b + m]
        region_occ[seen] = occupied[seen]
        region_free[seen] = free[seen]

    def add_pose(self, north_m: float, east_m: float) -> None:
        self.track_ne_m.append((north_m, east_m))

    def counters(self) -> dict[str, Any]:
        """Cells occupied and free, the observed extent (m) and the track's length (m)."""
        occ = 0 if self.occupied is None else int(self.occupied.sum())
        free = 0 if self.free is None else int(self.free.sum())
        track = np.asarray(self.track_ne_m).reshape(-1, 2)
        length = float(np.sum(np.linalg.norm(np.diff(track, axis=0), axis=1))) if len(track) > 1 else 0.0
        extent = [0.0, 0.0]
        if self.occupied is not None and self.free is not None:
            rows, cols = np.nonzero(self.occupied | self.free)
            if len(rows):
                extent = [
                    float(rows.max() - rows.min() + 1) * self.resolution_m,
                    float(cols.max() - cols.min() + 1) * self.resolution_m,
                ]
        return {
            "cells_occupied": occ,
            "cells_free": free,
            "observed_extent_north_east_m": extent,
            "track_length_m": round(length, 3),
            "merges_clipped": self.clipped,
        }

    def save(self, npz_path: Path, png_path: Path | None) -> None:
        """mosaic.npz (occupied, free, origin, resolution, track) and a north-up picture."""
        occ = np.zeros((1, 1), np.bool_) if self.occupied is None else self.occupied
        free = np.zeros((1, 1), np.bool_) if self.free is None else self.free
        origin_ne = (self.origin_ij[0] * self.resolution_m, self.origin_ij[1] * self.resolution_m)
        track = np.asarray(self.track_ne_m, dtype=np.float64).reshape(-1, 2)
        np.savez_compressed(
            npz_path,
            occupied=occ,
            free=free,
            origin_ne_m=np.asarray(origin_ne),
            resolution_m=self.resolution_m,
            track_ne_m=track,
        )
        if png_path is None:
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        occ, free, origin_ne = _crop(occ, free, origin_ne, track, self.resolution_m)
        rgb = np.full(occ.shape + (3,), 0.55)  # unknown grey
        rgb[free] = (1.0, 1.0, 1.0)
        rgb[occ] = (0.0, 0.0, 0.0)
        # rows are north: flip so north is up; x = east, y = north in metres
        n0, e0 = origin_ne
        extent = (e0, e0 + occ.shape[1] * self.resolution_m, n0, n0 + occ.shape[0] * self.resolution_m)
        side_in = min(12.0, max(4.0, 4.0 * math.sqrt(max(occ.shape) / 400)))
        fig, ax = plt.subplots(figsize=(side_in, side_in), dpi=100)
        ax.imshow(rgb[::-1], extent=extent, interpolation="nearest")
        if len(track):
            ax.plot(track[:, 1], track[:, 0], color=(0.2, 0.5, 1.0), lw=1.0)
            ax.plot(track[0, 1], track[0, 0], "go", ms=4)
            ax.plot(track[-1, 1], track[-1, 0], "r^", ms=5)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_aspect("equal")
        ax.set_title("occupancy of the whole run (black occupied, white free, blue track)", fontsize=8)
        fig.savefig(png_path, bbox_inches="tight")
        plt.close(fig)


def _crop(
    occ: NDArray[np.bool_],
    free: NDArray[np.bool_],
    origin_ne: tuple[float, float],
    track: NDArray[np.float64],
    res: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], tuple[float, float]]:
    """The part of the layers that was observed or flown, plus 1 m around it."""
    rows, cols = np.nonzero(occ | free)
    ti = np.floor((track[:, 0] - origin_ne[0]) / res).astype(int) if len(track) else np.zeros(0, int)
    tj = np.floor((track[:, 1] - origin_ne[1]) / res).astype(int) if len(track) else np.zeros(0, int)
    rows, cols = np.concatenate([rows, ti]), np.concatenate([cols, tj])
    if not len(rows):
        return occ, free, origin_ne
    pad = int(round(1.0 / res))
    i0, i1 = max(int(rows.min()) - pad, 0), min(int(rows.max()) + pad + 1, occ.shape[0])
    j0, j1 = max(int(cols.min()) - pad, 0), min(int(cols.max()) + pad + 1, occ.shape[1])
    if i1 <= i0 or j1 <= j0:
        return occ, free, origin_ne
    return occ[i0:i1, j0:j1], free[i0:i1, j0:j1], (origin_ne[0] + i0 * res, origin_ne[1] + j0 * res)
