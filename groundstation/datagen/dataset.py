"""Sharded training data on disk: `shard-XXXXX.npz` files plus `manifest.json`, and a torch Dataset.

Shard arrays (N samples, G_max goal slots, T waypoints; H x W grid):
- grids (N, 4, H, W) uint8: occupied, free, unknown, track
- path_masks (N, G_max, H, W) uint8: 4-connected ground-truth path to each goal
- waypoints (N, G_max, T, 2) float32: (row, col) continuous grid coordinates, drone first, goal last
- goals (N, G_max, 2) float32
- n_goals (N,) int64: valid slots (the first n_goals); unused slots are zero
- world_id (N,) int64

manifest.json: format, shards [{name, split, n, world_ids, seconds}], splits {train, val, test:
[shard names]}, counts, grid {rows, cols, resolution_m}, T, G_max, seed, labeller, config,
code_version (git describe), planned shard count, complete, generation time. Shards are written to a
temporary name and renamed, and the manifest is rewritten after every shard, so an interrupted run
leaves only whole shards behind and `forkpath datagen` with the same arguments resumes it.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

ARRAY_KEYS = ("grids", "path_masks", "waypoints", "goals", "n_goals", "world_id")
SPLITS = ("train", "val", "test")
FORMAT = "forkpath-datagen-1"


class DatasetError(ValueError):
    """A dataset directory that cannot be read or written (missing manifest, bad shard, mismatch)."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def code_version() -> str:
    """`git describe --always --dirty` of the source tree, or 'unknown' outside a checkout."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def check_arrays(arrays: Mapping[str, NDArray[Any]]) -> int:
    """Validate one shard's arrays against the format; returns N. Raises DatasetError."""
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DatasetError(f"shard lacks arrays {missing}")
    grids = arrays["grids"]
    if grids.ndim != 4 or grids.shape[1] != 4 or grids.dtype != np.uint8:
        raise DatasetError(f"grids: expected (N, 4, H, W) uint8, got {grids.shape} {grids.dtype}")
    n, _, h, w = grids.shape
    masks, wps, goals = arrays["path_masks"], arrays["waypoints"], arrays["goals"]
    if masks.ndim != 4 or masks.shape[0] != n or masks.shape[2:] != (h, w) or masks.dtype != np.uint8:
        raise DatasetError(f"path_masks: expected (N, G_max, {h}, {w}) uint8, got {masks.shape} {masks.dtype}")
    g = masks.shape[1]
    if wps.ndim != 4 or wps.shape[:2] != (n, g) or wps.shape[3] != 2 or wps.dtype != np.float32:
        raise DatasetError(f"waypoints: expected (N, {g}, T, 2) float32, got {wps.shape} {wps.dtype}")
    if goals.shape != (n, g, 2) or goals.dtype != np.float32:
        raise DatasetError(f"goals: expected ({n}, {g}, 2) float32, got {goals.shape} {goals.dtype}")
    for key in ("n_goals", "world_id"):
        if arrays[key].shape != (n,) or arrays[key].dtype != np.int64:
            raise DatasetError(f"{key}: expected ({n},) int64, got {arrays[key].shape} {arrays[key].dtype}")
    if ((arrays["n_goals"] < 0) | (arrays["n_goals"] > g)).any():
        raise DatasetError(f"n_goals: values must be in [0, {g}]")
    if not np.all(np.isfinite(wps)) or not np.all(np.isfinite(goals)):
        raise DatasetError("waypoints / goals contain NaN or inf")
    return n


def write_shard(root: Path, index: int, arrays: Mapping[str, NDArray[Any]]) -> Path:
    """Write one shard atomically (temp file, then rename). Returns its path."""
    check_arrays(arrays)
    path = root / shard_name(index)
    tmp = root / f".{shard_name(index)}.tmp.npz"
    np.savez_compressed(tmp, **{k: arrays[k] for k in ARRAY_KEYS})  # type: ignore[arg-type]
    os.replace(tmp, path)
    return path


def read_shard(path: Path) -> dict[str, NDArray[Any]]:
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise DatasetError(f"shard not found: {path}") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"shard {path} is unreadable: {exc}") from None
    check_arrays(arrays)
    return arrays


def read_manifest(root: str | Path) -> dict[str, Any]:
    path = Path(root) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"no dataset at {root} (missing manifest.json)") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path} is unreadable: {exc}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("splits"), dict):
        raise DatasetError(f"{path}: expected an object with 'splits'")
    return manifest


def write_manifest(root: Path, manifest: Mapping[str, Any]) -> None:
    tmp = root / ".manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    os.replace(tmp, root / "manifest.json")


def new_manifest(
    config: Mapping[str, Any],
    seed: int,
    labeller: str,
    planned_shards: int,
    grid: Mapping[str, Any],
    n_waypoints: int,
    g_max: int,
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "config": dict(config),
        "seed": seed,
        "labeller": labeller,
        "planned_shards": planned_shards,
        "grid": dict(grid),
        "T": n_waypoints,
        "G_max": g_max,
        "code_version": code_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "shards": [],
        "splits": {s: [] for s in SPLITS},
        "counts": {s: 0 for s in SPLITS},
        "generation_seconds": 0.0,
        "complete": False,
    }


def add_shard(
    manifest: dict[str, Any], name: str, split: str, arrays: Mapping[str, NDArray[Any]], seconds: float
) -> None:
    """Record a written shard in the manifest (kept sorted by name)."""
    n = int(arrays["grids"].shape[0])
    entry = {
        "name": name,
        "split": split,
        "n": n,
        "seconds": round(seconds, 3),
        "world_ids": sorted({int(w) for w in arrays["world_id"]}),
        "goals": int(arrays["n_goals"].sum()),
    }
    manifest["shards"] = sorted([s for s in manifest["shards"] if s["name"] != name] + [entry], key=lambda s: s["name"])
    manifest["splits"] = {s: [e["name"] for e in manifest["shards"] if e["split"] == s] for s in SPLITS}
    manifest["counts"] = {s: sum(e["n"] for e in manifest["shards"] if e["split"] == s) for s in SPLITS}
    manifest["counts"]["goals"] = sum(e["goals"] for e in manifest["shards"])


class ShardDataset:
    """torch-style Dataset over one split: item i is a dict of torch tensors for one sample.

    Keys (per sample): grids (4, H, W) uint8, path_masks (G_max, H, W) uint8, waypoints
    (G_max, T, 2) float32, goals (G_max, 2) float32, n_goals () int64, world_id () int64.
    Shards are loaded on demand; the last one read stays cached (read shards in order for speed).
    """

    def __init__(self, root: str | Path, split: str = "train") -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        if split not in self.manifest["splits"]:
            raise DatasetError(f"split {split!r} not in {sorted(self.manifest['splits'])}")
        self.split = split
        self.shards = [self.root / name for name in self.manifest["splits"][split]]
        sizes = {e["name"]: int(e["n"]) for e in self.manifest.get("shards", [])}
        counts = [sizes[p.name] if p.name in sizes else int(read_shard(p)["grids"].shape[0]) for p in self.shards]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._cache: tuple[int, dict[str, NDArray[Any]]] | None = None

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _shard(self, k: int) -> dict[str, NDArray[Any]]:
        if self._cache is None or self._cache[0] != k:
            arrays = read_shard(self.shards[k])
            expected = int(self._offsets[k + 1] - self._offsets[k])
            if arrays["grids"].shape[0] != expected:
                raise DatasetError(
                    f"{self.shards[k].name}: {arrays['grids'].shape[0]} samples, manifest says {expected}"
                )
            self._cache = (k, arrays)
        return self._cache[1]

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} samples")
        i = i % len(self)
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        arrays = self._shard(k)
        j = i - int(self._offsets[k])
        return {key: torch.from_numpy(np.array(arrays[key][j])) for key in ARRAY_KEYS}
