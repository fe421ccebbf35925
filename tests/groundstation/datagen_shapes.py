"""Hand-made 4 x 128 x 128 scenes with a known number of choices, for the groundstation tests."""

from __future__ import annotations

import numpy as np

H = W = 128
C = 64  # the drone sits at (64.0, 64.0)
HALF = 10  # corridors are 20 cells (1 m) wide


def scene(free_boxes: list[tuple[int, int, int, int]], track_from_row: int = H, unknown_boxes=()) -> np.ndarray:
    """Occupied everywhere except `free_boxes` (r0, r1, c0, c1); unknown boxes override; track up the middle."""
    g = np.zeros((4, H, W), np.uint8)
    g[0] = 1
    for r0, r1, c0, c1 in free_boxes:
        g[0, r0:r1, c0:c1] = 0
        g[1, r0:r1, c0:c1] = 1
    for r0, r1, c0, c1 in unknown_boxes:
        g[:3, r0:r1, c0:c1] = 0
        g[2, r0:r1, c0:c1] = 1
    g[3, C:track_from_row, C] = 1  # came from behind, straight up the middle
    return g


STEM = (C - HALF, H, C - HALF, C + HALF)  # from behind (bottom edge) to just ahead of the drone


def dead_end() -> np.ndarray:
    return scene([(30, H, C - HALF, C + HALF)])


def corridor() -> np.ndarray:
    return scene([(0, H, C - HALF, C + HALF)])


def corridor_into_unknown() -> np.ndarray:
    return scene([(0, H, C - HALF, C + HALF)], unknown_boxes=[(0, 20, 0, W)])


def t_junction() -> np.ndarray:
    return scene([STEM, (C - 3 * HALF, C - HALF, 0, W), (C - 3 * HALF, C + HALF, C - HALF, C + HALF)])


def x_junction() -> np.ndarray:
    return scene([(0, H, C - HALF, C + HALF), (C - 3 * HALF, C - HALF, 0, W)])


def open_room() -> np.ndarray:
    return scene([(0, H, 0, W)])


def walls() -> np.ndarray:
    """An open room with three wall segments to go around (shortest paths bend at their ends)."""
    g = scene([(0, H, 0, W)])
    for r0, r1, c0, c1 in ((20, 110, 90, 100), (40, 50, 10, 50), (80, 90, 70, 120)):
        g[0, r0:r1, c0:c1] = 1
        g[1, r0:r1, c0:c1] = 0
    return g


def sim_scenes(n: int = 4, seed: int = 0, sensor: str = "camera") -> list[np.ndarray]:
    """Scenes flown through a generated maze with the real camera + mapper."""
    from groundstation.datagen import scenes

    world = scenes.sim_world("maze", seed)
    params = scenes.SceneParams(sensor=sensor)
    return [s.grid for s in scenes.flight_scenes(world, 0, np.random.default_rng(seed), n, params)]
