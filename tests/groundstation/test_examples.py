"""The shipped X-junction example is what its script keeps: three ways, left, straight on and right."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from groundstation.datagen import generate as datagen
from groundstation.examples.make_x_junction import is_left_straight_right

EXAMPLE = Path(__file__).resolve().parents[2] / "groundstation" / "examples" / "x_junction.npz"


def test_shipped_example_is_an_x_junction_and_its_labels_are_todays() -> None:
    with np.load(EXAMPLE) as d:
        grids, exits, waypoints = d["grids"], d["exits"], d["waypoints"]
    assert grids.shape == (1, 4, 128, 128) and grids.dtype == np.uint8
    assert is_left_straight_right(exits)
    lb = datagen.label_scene(grids[0], datagen.DatagenJobConfig(n_scenes=1))
    np.testing.assert_allclose(lb.goals, exits, atol=1e-4)  # the labeller still agrees with the file
    np.testing.assert_allclose(lb.waypoints, waypoints, atol=1e-3)


def test_the_filter_refuses_what_is_not_an_x_junction() -> None:
    left, straight, right = [40.5, 0.5], [0.5, 60.5], [45.5, 127.5]
    behind = [127.5, 100.5]  # the scene a looser filter once took: a "right" way behind the drone
    assert is_left_straight_right(np.array([left, straight, right]))
    assert not is_left_straight_right(np.array([left, straight, behind]))
    assert not is_left_straight_right(np.array([left, straight]))
    assert not is_left_straight_right(np.array([left, straight, [40.5, 100.5]]))  # inside the window
