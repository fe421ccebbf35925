"""Regenerate x_junction.npz: one held-out X-junction scene for `forkpath propose` tests and demos.

corridor_X sim worlds with seeds the datasets do not use, flown with datagen's flight and
visibility sensor; the first scene whose goals are left, straight on and right is kept.
`grids` (1, 4, 128, 128) uint8 is the propose input; `exits` (3, 2) and `waypoints` (3, 16, 2)
are its ground truth (grid row, col).

    .venv/bin/python -m groundstation.examples.make_x_junction
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from groundstation.datagen import generate as datagen
from groundstation.datagen import scenes as sc
from groundstation.flight import geodesic as geo

WORLD_SEED = 424_242  # datagen seeds are seed * 1_000_003 + shard index: never these for small seeds
N_WORLDS = 20
SCENES_PER_WORLD = 200


def is_left_straight_right(goals_rc: NDArray[np.floating], size_cells: int = 128) -> bool:
    """Three goals on the window's border (corridors going on, not the edge of what the camera saw):
    one to the left, one straight on, one to the right (a way behind the drone is not 'right')."""
    g = np.asarray(goals_rc, dtype=np.float64)
    if len(g) != 3 or np.any(np.minimum(g, size_cells - g).min(axis=1) > 3.0):
        return False
    b = np.sort(np.degrees(geo.bearing_rad(g, (size_cells / 2.0, size_cells / 2.0))))
    return bool(-120 < b[0] < -60 and abs(b[1]) < 25 and 60 < b[2] < 120)


def main() -> None:
    cfg = datagen.DatagenJobConfig(n_scenes=1)
    for seed in range(WORLD_SEED, WORLD_SEED + N_WORLDS):
        world = sc.sim_world("corridor_X", seed)
        rng = np.random.default_rng(seed)
        for scene in sc.flight_scenes(world, 0, rng, SCENES_PER_WORLD, cfg.scene_params()):
            lb = datagen.label_scene(scene.grid, cfg)
            if is_left_straight_right(lb.goals):
                out = Path(__file__).with_name("x_junction.npz")
                np.savez_compressed(
                    out,
                    grids=scene.grid[None],
                    exits=lb.goals.astype(np.float32),
                    waypoints=lb.waypoints.astype(np.float32),
                )
                bearings = np.degrees(geo.bearing_rad(lb.goals, (64.0, 64.0)))
                print(f"wrote {out} (world seed {seed}): exits at bearings {bearings.round(0).tolist()} deg")
                return
    raise SystemExit("no X-junction scene found")


if __name__ == "__main__":
    main()
