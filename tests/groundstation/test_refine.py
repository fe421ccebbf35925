"""TPNet + geodesic waypoints: collision-free at the drone radius, follows the proposal, falls back cleanly;
the checked mode repairs only the waypoints that collide."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from common.grid_geometry import collides
from groundstation.flight.waypoints import (
    EndParams,
    choose_ends,
    end_candidates,
    geodesic_waypoints,
    repair_colliding,
    scene_setup,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402


@pytest.mark.parametrize("batched", [False, True])  # planner.smoothing 'spline' and 'batched'
def test_follows_each_proposal_to_its_far_end_without_collisions(batched: bool) -> None:
    scene = nf.make_scene("x", half_width=10)
    grid = scene["grids"]
    prob = np.zeros((3, 128, 128), np.float32)
    for g in range(3):  # perfect proposals: the ground-truth corridors, widened
        prob[g] = ndimage.binary_dilation(scene["path_masks"][g], iterations=3)
    fallback = np.full((3, 16, 2), 64.0, np.float32)
    wps = geodesic_waypoints(grid, prob, fallback, batched=batched)
    other = geodesic_waypoints(grid, prob, fallback, batched=not batched)
    assert not np.array_equal(wps, other)  # two smoothers, not one under two names
    clearance = ndimage.distance_transform_edt(grid[0] == 0)
    for g in range(3):
        assert np.allclose(wps[g, 0], 64.0, atol=0.6)
        assert np.linalg.norm(wps[g, -1] - scene["goals"][g]) < 8.0  # within 0.4 m of the exit
        assert not collides(wps[g], clearance, 4.0)


def test_a_scene_setup_made_ahead_gives_the_same_waypoints() -> None:
    scene = nf.make_scene("x", half_width=10)
    grid = scene["grids"]
    prob = np.stack([ndimage.binary_dilation(m, iterations=3) for m in scene["path_masks"][:3]]).astype(np.float32)
    fallback = np.full((3, 16, 2), np.nan, np.float32)
    setup = scene_setup(grid.copy())  # another array with the same cells, as a planner's thread gets
    assert list(setup.fields) == [0]  # the first pass's field; a later pass's only when a head needs it
    assert list(scene_setup(grid, passes=2).fields) == [0, 1]
    ahead = geodesic_waypoints(grid, prob, fallback, setup=setup)
    assert np.array_equal(ahead, geodesic_waypoints(grid, prob, fallback))
    assert np.isfinite(ahead).all()
    other = grid.copy()
    other[0, 70:80, 60:70] = 1
    other[1:3, 70:80, 60:70] = 0
    with pytest.raises(ValueError, match="another grid"):
        geodesic_waypoints(other, prob, fallback, setup=setup)
    with pytest.raises(ValueError, match="another grid"):
        geodesic_waypoints(grid, prob, fallback, clearances_cells=(4.0,), setup=setup)


def test_unreachable_proposal_keeps_the_fallback() -> None:
    grid = nf.make_scene("corridor")["grids"]
    prob = np.zeros((2, 128, 128), np.float32)
    prob[0, 5:20, 60:68] = 1.0  # up the corridor: reachable
    prob[1, 60:68, 5:20] = 1.0  # inside the wall region to the left: unreachable
    fallback = np.random.default_rng(0).uniform(0, 128, (2, 16, 2)).astype(np.float32)
    wps = geodesic_waypoints(grid, prob, fallback)
    assert np.array_equal(wps[1], fallback[1])
    assert wps[0, -1, 0] < 25.0


def test_faint_spill_into_another_way_does_not_move_the_end() -> None:
    scene = nf.make_scene("x", half_width=10)
    grid = scene["grids"]
    prob = np.zeros((1, 128, 128), np.float32)
    for g, level in ((1, 0.95), (0, 0.6), (2, 0.6)):  # confident straight on, faint spills into the longer side ways
        way = ndimage.binary_dilation(scene["path_masks"][g], iterations=3)
        prob[0] = np.maximum(prob[0], np.where(way, level, 0.0))
    wps = geodesic_waypoints(grid, prob, np.full((1, 16, 2), 64.0, np.float32))
    assert np.linalg.norm(wps[0, -1] - scene["goals"][1]) < 8.0


def test_two_proposals_sharing_a_way_end_in_different_ways() -> None:
    scene = nf.make_scene("x", half_width=10)
    grid = scene["grids"]
    ways = [ndimage.binary_dilation(scene["path_masks"][g], iterations=3) for g in range(3)]
    prob = np.zeros((2, 128, 128), np.float32)
    prob[0] = np.maximum(np.where(ways[0], 1.0, 0.0), np.where(ways[1], 0.6, 0.0))  # left, spilling straight on
    prob[1] = np.where(ways[0], 1.0, 0.0)  # left only
    wps = geodesic_waypoints(grid, prob, np.full((2, 16, 2), 64.0, np.float32))
    ends = wps[:, -1]
    exits = [int(np.argmin(np.linalg.norm(scene["goals"] - e, axis=1))) for e in ends]
    assert sorted(exits) == [0, 1], (ends, scene["goals"])  # left and straight on, not left twice
    assert all(np.linalg.norm(scene["goals"][x] - e) < 8.0 for x, e in zip(exits, ends, strict=True))


def _open_space_top_exit() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """dist (open space: geodesic = straight-line distance from the drone), exits (the top border band,
    3 rows) and clearance (6 cells everywhere) for end_candidates."""
    rr, cc = np.mgrid[:128, :128]
    exits = np.zeros((128, 128), bool)
    exits[:3, :] = True
    return np.hypot(rr + 0.5 - 64.0, cc + 0.5 - 64.0), exits, np.full((128, 128), 6.0)


def test_end_of_a_patch_is_where_the_labeller_would_put_a_goal() -> None:
    dist, exits, clearance = _open_space_top_exit()
    rel = np.zeros((1, 128, 128))
    rel[0, :3, 40:71] = 1.0  # one patch leaving the window, cols 40..70
    clearance[:, 40:51] = 1.0  # ... whose left part hugs a wall
    [(mass, head, end)] = end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=0))
    assert (mass, head) == (93.0, 0)
    # not the patch's centroid (row 1.5, col 55.5): the middle bearing of the cells with good clearance,
    # on the outermost row
    assert end[0] == 0.5 and abs(end[1] - 61.0) <= 1.5, end


def test_an_end_map_moves_the_end_within_the_patch() -> None:
    dist, exits, clearance = _open_space_top_exit()
    rel = np.zeros((1, 128, 128))
    rel[0, :3, 40:71] = 1.0  # one patch leaving the window, cols 40..70
    [(_, _, rule_end)] = end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=0))
    assert abs(rule_end[1] - 55.5) <= 1.5  # even heat: the patch's middle bearing
    end_prob = np.full((1, 128, 128), 1e-6)
    end_prob[0, :3, 42:47] = 0.05  # TPNet's end map: near the patch's left edge
    end_prob[0, 100, 100] = 0.2  # (outside the patch: not an end of this patch)
    [(mass, _, end)] = end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=0), end_prob)
    assert mass == 93.0  # the candidates' order still follows the heat
    assert end[0] == 0.5 and abs(end[1] - 44.5) <= 1.5, end  # outermost row, the end map's bearing
    flat = np.full((1, 128, 128), 1.0 / 128**2)  # an end map with no opinion changes nothing
    assert end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=0), flat)[0][2] == rule_end


def test_heat_that_stops_just_short_of_the_exit_still_ends_there() -> None:
    dist, exits, clearance = _open_space_top_exit()
    rel = np.zeros((1, 128, 128))
    rel[0, 5:40, 60:69] = 1.0  # up the corridor, fading out two rows before the border band
    assert end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=0)) == []
    [(_, _, end)] = end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=3))
    assert end[0] == 2.5 and abs(end[1] - 64.5) <= 1.0, end  # in the band, straight on
    rel[0, 4, 60:69] = 1.0  # one row closer: a band cell three 4-connected steps away, still no farther
    assert end_candidates(rel, dist, exits, clearance, EndParams(reach_cells=3))[0][2][0] == 1.5


def test_choose_ends_keeps_ends_apart_where_it_can() -> None:
    cands = [(5.0, 0, (10.0, 10.0)), (4.0, 1, (10.0, 12.0)), (3.0, 0, (50.0, 50.0))]
    assert choose_ends(cands, [0, 1], [], 10.0) == {0: (10.0, 10.0), 1: (50.0, 50.0)}  # head 1 takes head 0's spare way
    assert choose_ends(cands[:2], [0, 1], [], 10.0) == {0: (10.0, 10.0), 1: (10.0, 12.0)}  # nothing spare: its own
    assert choose_ends(cands, [1], [(10.0, 11.0)], 10.0) == {1: (50.0, 50.0)}  # away from ends already taken
    assert choose_ends([], [0], [], 10.0) == {}


def test_repair_replaces_only_colliding_waypoints() -> None:
    scene = nf.make_scene("x", half_width=10)
    grid = scene["grids"]
    prob = np.zeros((2, 128, 128), np.float32)
    for k, g in enumerate((1, 0)):  # straight on, left
        prob[k] = ndimage.binary_dilation(scene["path_masks"][g], iterations=3)
    clearance = ndimage.distance_transform_edt(grid[0] == 0)
    good = scene["waypoints"][1].astype(np.float32)  # ground truth straight on: clear of the walls
    cut = np.linspace([64.0, 64.0], scene["goals"][0], 16).astype(np.float32)  # to the left exit through a corner
    assert not collides(good, clearance, 4.0) and collides(cut, clearance, 4.0)
    wps, repaired = repair_colliding(grid, prob, np.stack([good, cut]), 4.0)
    assert repaired.tolist() == [False, True]
    assert np.array_equal(wps[0], good)
    assert not collides(wps[1], clearance, 4.0)
    assert np.linalg.norm(wps[1, -1] - scene["goals"][0]) < 8.0  # still the way the proposal goes


@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 3),
    st.integers(1, 9),
    st.integers(1, 9),
    st.integers(0, 4),
    st.integers(0, 2**31 - 1),
)
def test_diamond_max_is_scipy_max_filter_with_a_diamond(k: int, h: int, w: int, radius: int, seed: int) -> None:
    from groundstation.flight.waypoints import diamond_max

    a = np.random.default_rng(seed).random((k, h, w)).astype(np.float32)
    want = a
    if radius:
        diamond = ndimage.iterate_structure(ndimage.generate_binary_structure(2, 1), radius)
        want = ndimage.maximum_filter(a, footprint=diamond[None])
    assert np.array_equal(diamond_max(a, radius), want)


def test_end_candidates_of_unscaled_proposals_with_their_peaks() -> None:
    """end_candidates(prob, ..., peak=peak) reads prob / peak only where it looks: the scaled maps' answer exactly."""
    dist, exits, clearance = _open_space_top_exit()
    rng = np.random.default_rng(3)
    prob = np.zeros((3, 128, 128), np.float32)
    prob[:, :12, 30:90] = rng.random((3, 12, 60), dtype=np.float32)  # several patches per head, near the border
    prob[:, :, 50:58] = prob[:, :, 70:78] = 0.0  # gaps wider than the reach: three patches a head
    prob[1] *= 0.3  # a faint head: its confident cells only after scaling to its peak
    peak = np.maximum(prob.reshape(3, -1).max(axis=1), 1e-6)
    for reach in (0, 3):
        want = end_candidates(prob / peak[:, None, None], dist, exits, clearance, EndParams(reach_cells=reach))
        assert len({h for _, h, _ in want}) == 3 and len(want) > 3
        assert end_candidates(prob, dist, exits, clearance, EndParams(reach_cells=reach), peak=peak) == want
