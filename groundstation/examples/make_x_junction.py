"""Regenerate x_junction.npz: one held-out X-junction scene for `forkpath propose` tests and demos.

A corridor_X sim world with a seed the datasets do not use, flown with datagen's flight and
visibility sensor; the first scene whose goals are left, straight on and right is kept.
`grids` (1, 4, 128, 128) uint8 is the propose input; `exits` (3, 2) and `waypoints` (3, 16, 2)
are its ground truth (grid row, col).

    .venv/bin/python -m groundstation.examples.make_x_junction
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from groundstation import datagen
from groundstation import goals as goals_mod
from groundstation import scenes as sc

WORLD_SEED = 424_242  # datagen seeds are seed * 1_000_003 + shard index: never this for small seeds


def main() -> None:
    cfg = datagen.DatagenJobConfig(n_scenes=1)
    world = sc.sim_world("corridor_X", WORLD_SEED)
    rng = np.random.default_rng(WORLD_SEED)
    for scene in sc.flight_scenes(world, 0, rng, 200, cfg.scene_params()):
        lb = datagen.label_scene(scene.grid, cfg)
        if len(lb.goals) != 3:
            continue
        bearings = np.degrees(goals_mod.bearing_rad(lb.goals, (64.0, 64.0)))
        if bearings.min() < -60 and bearings.max() > 60 and np.abs(bearings).min() < 25:
            out = Path(__file__).with_name("x_junction.npz")
            np.savez_compressed(out, grids=scene.grid[None], exits=lb.goals.astype(np.float32),
                                waypoints=lb.waypoints.astype(np.float32))
            print(f"wrote {out}: exits at bearings {bearings.round(0).tolist()} deg")
            return
    raise SystemExit("no X-junction scene found")


if __name__ == "__main__":
    main()
