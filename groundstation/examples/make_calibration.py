"""Regenerate groundstation/weights/calibration.npz, the int8 export's calibration grids
(`groundstation.models.calibration`): validation scenes of `forkpath datagen`'s default job plan.

    .venv/bin/python -m groundstation.examples.make_calibration
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from groundstation.datagen import generate as gen
from groundstation.datagen import scenes as sc
from groundstation.models.calibration import CALIBRATION_FILE

SCENES_PER_WORLD = 4
PLAN_SCENES = 40_000  # a job plan of this size has validation shards in every sim kind's rotation and both maps


def validation_grids(scenes_per_world: int = SCENES_PER_WORLD) -> NDArray[np.uint8]:
    """Flown afresh: (N, 4, H, W) grids of every distinct validation world of datagen's default plan."""
    cfg = gen.DatagenJobConfig(n_scenes=PLAN_SCENES)
    seen: set[tuple[str, str]] = set()
    grids: list[NDArray[np.uint8]] = []
    for job in gen.plan_jobs(cfg):
        if job.split != "val" or (job.source, job.world) in seen:
            continue
        seen.add((job.source, job.world))
        rng = np.random.default_rng([cfg.seed, job.index])
        region = (job.region, sc.PGM_REGIONS) if job.region >= 0 else None
        flown = sc.flight_scenes(
            gen._world(job), job.world_id, rng, 3 * scenes_per_world, cfg.scene_params(), start_region=region
        )
        grids += [s.grid for s in list(flown)[::3][:scenes_per_world]]
    return np.array(grids, dtype=np.uint8)


def main() -> None:
    grids = validation_grids()
    np.savez_compressed(CALIBRATION_FILE, grids=grids)
    print(f"wrote {CALIBRATION_FILE}: {grids.shape}")


if __name__ == "__main__":
    main()
