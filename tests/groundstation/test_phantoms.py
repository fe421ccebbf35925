"""`groundstation.flight.phantoms`: how much of a way runs along the edge of the seen space."""

import math

import numpy as np

from common.messages import GridChannel, Header, LocalMap
from groundstation.flight.phantoms import edge_share, near_unknown


def strip_map() -> LocalMap:
    """64 x 64 cells of 0.05 m, facing north: a seen free strip 0.6 m wide straight ahead, unknown beside it."""
    grid = np.zeros((4, 64, 64), np.uint8)
    grid[GridChannel.UNKNOWN] = 1
    grid[GridChannel.UNKNOWN, :, 26:38] = 0
    grid[GridChannel.FREE, :, 26:38] = 1
    return LocalMap(Header("drone1", 1, 0), grid, 0.05, 0.0, 0.0, 0.0, -1.0)


def test_a_way_down_the_seen_strip_is_seen_and_one_off_its_side_is_not() -> None:
    m = strip_map()
    near = near_unknown(m)
    ahead = np.array([[0.0, 0.0], [1.4, 0.0]])  # north, along the strip's middle (0.3 m from its edges)
    left = np.array([[0.0, 0.0], [0.0, -1.4]])  # west, into the unknown
    along_edge = np.array([[0.0, -0.25], [1.4, -0.25]])  # north, 0.05 m inside the strip's west edge
    assert edge_share(m, ahead, near) < 0.3
    assert edge_share(m, left, near) == 1.0
    assert edge_share(m, along_edge, near) == 1.0


def test_a_map_seen_everywhere_has_no_edge_and_a_way_outside_the_map_cannot_be_judged() -> None:
    m = strip_map()
    m.grid[GridChannel.UNKNOWN] = 0
    m.grid[GridChannel.FREE] = 1
    assert not near_unknown(m).any()
    assert edge_share(m, np.array([[0.0, 0.0], [0.0, -1.4]]), near_unknown(m)) == 0.0
    far = np.array([[5.0, 5.0], [6.0, 5.0]])
    assert math.isnan(edge_share(m, far, near_unknown(m)))
