"""The ground-truth labeller as a proposer, with the drone one cell off: a reference for `forkpath eval`.

Coverage counts a goal as reached within 0.3 m, but where the labeller (`groundstation.datagen.goals`)
puts a goal depends on where the drone is: in an open hall a goal is the middle of a sector of the
hall's border, and the sectors follow the drone. This proposer runs the labeller that made the
dataset (`datagen.label_scene`, same config) on each scene with the drone moved by one cell (0.05 m)
forward, back, left and right, and offers its paths as the k proposals. Its scores are what a
proposer as good as the labeller itself, up to a 5 cm pose error, would get: a ceiling to read
the networks' coverage and minFDE against, not a planner (it needs no network, and it is slow).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.datagen import generate as datagen

OFFSETS_CELLS: tuple[tuple[int, int], ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))  # forward, back, left, right


class OffsetLabeller:
    """propose(grids) like `inference.Planner`: the labeller's paths from start + offset_rc, padded to k."""

    def __init__(self, cfg: datagen.DatagenJobConfig, k: int, offset_rc: tuple[int, int]) -> None:
        self.cfg, self.k, self.offset_rc = cfg, k, offset_rc
        self.resolution_m = cfg.resolution_m

    def propose(self, grids: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32], None]:
        """grids (N, 4, H, W) -> waypoints (N, k, T, 2) float32, scores (N, k) (1 = a labelled way), None."""
        n, _, h, w = grids.shape
        t = self.cfg.n_waypoints
        start = (h / 2.0 + self.offset_rc[0], w / 2.0 + self.offset_rc[1])
        out = np.empty((n, self.k, t, 2), np.float32)
        scores = np.zeros((n, self.k), np.float32)
        out[:] = np.asarray(start, np.float32)  # no way to go: hover
        for i in range(n):
            paths = datagen.label_scene(grids[i], self.cfg, start_rc=start).waypoints[: self.k]
            if len(paths):
                out[i, : len(paths)] = paths
                out[i, len(paths) :] = paths[0]  # spare proposals repeat the first way
                scores[i, : len(paths)] = 1.0
        return out, scores, None


def reference_config(data_waypoints: NDArray[Any], manifest_config: dict[str, Any] | None) -> datagen.DatagenJobConfig:
    """The labeller settings of the data being evaluated: the dataset manifest's, else datagen's defaults."""
    keys = ("labeller", "clearance_cells", "g_max", "rows", "cols", "resolution_m")
    given = {k: manifest_config[k] for k in keys if manifest_config and k in manifest_config}
    given["n_waypoints"] = int(data_waypoints.shape[2])
    return datagen.DatagenJobConfig(n_scenes=1, **given)
