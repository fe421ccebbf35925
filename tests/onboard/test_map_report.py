"""The replay's mosaic: the rolling world grid's cells kept in one fixed grid, newest observation first."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from onboard.map_report import MAX_SIDE_CELLS, Mosaic


def layers(n: int, occupied_cells: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    occ = np.zeros((n, n), np.bool_)
    free = np.zeros((n, n), np.bool_)
    free[: n // 2] = True
    for i, j in occupied_cells:
        occ[i, j], free[i, j] = True, False
    return occ, free


def test_merges_grids_that_rolled_into_one_world_frame(tmp_path: Path) -> None:
    m = Mosaic(0.5)
    m.merge(*layers(10, [(2, 3)]), (0.0, 0.0))
    m.merge(*layers(10, [(2, 3)]), (5.0, -2.5))  # rolled 10 cells north, 5 west: a second wall cell
    assert m.occupied is not None and m.free is not None
    assert m.origin_ij == (0, -5) and m.occupied.shape == (20, 15)
    assert {tuple(int(v) for v in c) for c in np.argwhere(m.occupied)} == {(2, 8), (12, 3)}
    m.merge(*layers(10, []), (0.0, 0.0))  # seen free since: the newest observation wins
    assert {tuple(int(v) for v in c) for c in np.argwhere(m.occupied)} == {(12, 3)} and m.free[2, 8]
    m.add_pose(0.0, 0.0)
    m.add_pose(3.0, 4.0)
    c = m.counters()
    assert c["cells_occupied"] == 1 and c["track_length_m"] == 5.0
    m.save(tmp_path / "m.npz", tmp_path / "m.png")
    saved = np.load(tmp_path / "m.npz")
    assert saved["origin_ne_m"].tolist() == [0.0, -2.5] and saved["occupied"].sum() == 1
    assert (tmp_path / "m.png").stat().st_size > 1000


def test_stays_bounded() -> None:
    m = Mosaic(0.05)
    m.merge(*layers(10, []), (0.0, 0.0))
    m.merge(*layers(10, []), (MAX_SIDE_CELLS * 0.05, 0.0))  # would grow past the cap
    assert m.clipped == 1 and m.occupied is not None and m.occupied.shape == (10, 10)
