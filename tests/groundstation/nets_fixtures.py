"""A tiny hand-made dataset for the network tests: corridors and junctions with known exits.

Scenes are built directly (no datagen): free corridors, walls two cells thick around them,
unknown beyond; the track runs back down the corridor the drone came from. Each exit gets a
path centre -> junction -> exit, rasterised densely and resampled to T waypoints. Same array
layout as a `forkpath datagen` shard.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import ndimage

H = W = 128
T = 16
G_MAX = 8
KINDS = ("x", "t", "corridor", "left", "right")


def _polyline_mask(pts: np.ndarray) -> np.ndarray:
    mask = np.zeros((H, W), dtype=np.uint8)
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = int(np.ceil(np.abs(b - a).sum() * 2)) + 2
        for t in np.linspace(0.0, 1.0, n):
            r, c = (a + t * (b - a)).astype(int)
            mask[min(max(r, 0), H - 1), min(max(c, 0), W - 1)] = 1
    return mask


def _resample(pts: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, pts[:, 0]), np.interp(u, s, pts[:, 1])], axis=1)


def make_scene(kind: str, half_width: int = 10, junction_row: int = 40, offset: int = 0) -> dict[str, np.ndarray]:
    """One scene: grids (4,H,W) uint8, path_masks (G_MAX,H,W) uint8, waypoints (G_MAX,T,2), goals, n_goals."""
    c0 = W // 2 + offset
    corridor = np.zeros((H, W), dtype=bool)
    top = 0 if kind in ("x", "corridor") else junction_row - half_width
    corridor[top:, c0 - half_width : c0 + half_width] = True
    if kind in ("x", "t", "left"):
        corridor[junction_row - half_width : junction_row + half_width, :c0] = True
    if kind in ("x", "t", "right"):
        corridor[junction_row - half_width : junction_row + half_width, c0:] = True
    wall = ndimage.binary_dilation(corridor, iterations=2) & ~corridor
    grids = np.zeros((4, H, W), dtype=np.uint8)
    grids[0] = wall
    grids[1] = corridor
    grids[2] = ~(corridor | wall)
    grids[3, H // 2 :, c0 - 1 : c0 + 1] = 1  # the way the drone came
    start = np.array([H / 2, W / 2])
    junction = np.array([junction_row + 0.5, c0 + 0.5])
    exits = {
        "forward": [start, np.array([start[0], c0 + 0.5]), np.array([2.5, c0 + 0.5])],
        "left": [start, junction, np.array([junction[0], 2.5])],
        "right": [start, junction, np.array([junction[0], W - 2.5])],
    }
    names = {
        "x": ["left", "forward", "right"],
        "t": ["left", "right"],
        "corridor": ["forward"],
        "left": ["left"],
        "right": ["right"],
    }[kind]
    masks = np.zeros((G_MAX, H, W), dtype=np.uint8)
    wps = np.zeros((G_MAX, T, 2), dtype=np.float32)
    goals = np.zeros((G_MAX, 2), dtype=np.float32)
    for g, name in enumerate(names):
        pts = np.array(exits[name], dtype=np.float64)
        masks[g] = _polyline_mask(pts)
        wps[g] = _resample(pts, T)
        goals[g] = pts[-1]
    return {"grids": grids, "path_masks": masks, "waypoints": wps, "goals": goals, "n_goals": np.int64(len(names))}


def make_arrays(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n random scenes stacked as dataset arrays (N, ...)."""
    rng = np.random.default_rng(seed)
    scenes = [
        make_scene(KINDS[i % len(KINDS)], int(rng.integers(7, 13)), int(rng.integers(30, 48)), int(rng.integers(-4, 5)))
        for i in range(n)
    ]
    out = {k: np.stack([s[k] for s in scenes]) for k in scenes[0]}
    out["world_id"] = np.arange(n, dtype=np.int64)
    return out


def write_dataset(root: Path, n_train: int = 32, n_val: int = 8, n_test: int = 8, seed: int = 0) -> Path:
    """Shards + manifest.json in the datagen layout (one shard per split)."""
    root.mkdir(parents=True, exist_ok=True)
    splits = {}
    for i, (split, n) in enumerate((("train", n_train), ("val", n_val), ("test", n_test))):
        name = f"{split}-00000.npz"
        np.savez_compressed(root / name, **make_arrays(n, seed + i))
        splits[split] = [name]
    manifest = {"splits": splits, "grid": {"rows": H, "cols": W, "resolution_m": 0.05}, "T": T, "G_max": G_MAX}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root
