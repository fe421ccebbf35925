"""The labeller as a proposer one cell off: exact at no offset, close but not exact one cell away."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.messages import GridChannel
from groundstation.datagen import generate as datagen
from groundstation.datagen.label_reference import OFFSETS_CELLS, OffsetLabeller, reference_config
from groundstation.evaluation.evaluate import scene_metrics

EXAMPLE = Path(__file__).resolve().parents[2] / "groundstation" / "examples" / "x_junction.npz"


def _example() -> tuple[np.ndarray, np.ndarray]:
    d = np.load(EXAMPLE)
    return d["grids"], d["waypoints"]


def test_no_offset_gives_the_labels_back_and_pads_to_k() -> None:
    grids, gt = _example()
    cfg = reference_config(gt[None], None)
    wps, scores, _ = OffsetLabeller(cfg, 4, (0, 0)).propose(grids)
    assert wps.shape == (1, 4, 16, 2) and wps.dtype == np.float32
    np.testing.assert_allclose(wps[0, :3], datagen.label_scene(grids[0], cfg).waypoints, atol=1e-4)
    np.testing.assert_array_equal(wps[0, 3], wps[0, 0])  # 3 ways, the spare proposal repeats the first
    assert scores[0].tolist() == [1.0, 1.0, 1.0, 0.0]


def test_one_cell_off_starts_there_and_stays_close() -> None:
    grids, gt = _example()
    cfg = reference_config(gt[None], None)
    for off in OFFSETS_CELLS:
        wps, _, _ = OffsetLabeller(cfg, 4, off).propose(grids)
        np.testing.assert_allclose(wps[0, :, 0], np.tile([64.0 + off[0], 64.0 + off[1]], (4, 1)), atol=1e-4)
        m = scene_metrics(wps[0], gt, 3, grids[0, 0], cfg.resolution_m)
        assert all(m["cov"]) and max(m["fde"]) < 0.3, (off, m["fde"])
        assert not np.allclose(wps[0, :3], gt, atol=1e-3)  # a different start, different paths


def test_a_scene_without_ways_hovers() -> None:
    grids = np.zeros((1, 4, 128, 128), np.uint8)
    grids[0, GridChannel.OCCUPIED] = 1  # all walls: nowhere to go
    wps, scores, _ = OffsetLabeller(reference_config(np.zeros((1, 4, 16, 2)), None), 4, (0, 1)).propose(grids)
    assert np.allclose(wps, [64.0, 65.0]) and not scores.any()


def test_config_follows_the_manifest() -> None:
    cfg = reference_config(
        np.zeros((1, 4, 8, 2)), {"clearance_cells": 3.0, "g_max": 2, "seed": 9, "labeller": "geodesic"}
    )
    assert cfg.clearance_cells == 3.0 and cfg.g_max == 2 and cfg.n_waypoints == 8
