"""Shard format, manifest, ShardDataset and the tiny CI dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from groundstation.datagen import dataset as ds
from groundstation.datagen.generate import make_tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n=32, seed=0)


def arrays(n: int = 3, g: int = 8, t: int = 16, h: int = 16) -> dict[str, np.ndarray]:
    return {
        "grids": np.zeros((n, 4, h, h), np.uint8),
        "path_masks": np.zeros((n, g, h, h), np.uint8),
        "waypoints": np.zeros((n, g, t, 2), np.float32),
        "goals": np.zeros((n, g, 2), np.float32),
        "n_goals": np.ones(n, np.int64),
        "world_id": np.zeros(n, np.int64),
    }


class TestShardDataset:
    def test_splits_sizes_and_types(self, tiny: Path) -> None:
        sizes = {s: len(ds.ShardDataset(tiny, s)) for s in ds.SPLITS}
        assert sum(sizes.values()) == 32 and all(v > 0 for v in sizes.values())
        item = ds.ShardDataset(tiny, "train")[0]
        assert set(item) == set(ds.ARRAY_KEYS)
        assert item["grids"].shape == (4, 128, 128) and item["grids"].dtype == torch.uint8
        g_max = ds.read_manifest(tiny)["G_max"]
        assert g_max == 4  # datagen.g_max: the k = 4 largest ways to go
        assert item["path_masks"].shape == (g_max, 128, 128) and item["path_masks"].dtype == torch.uint8
        assert item["waypoints"].shape == (g_max, 16, 2) and item["waypoints"].dtype == torch.float32
        assert item["goals"].shape == (g_max, 2) and item["goals"].dtype == torch.float32
        assert item["n_goals"].dtype == torch.int64 and 1 <= int(item["n_goals"]) <= g_max

    def test_worlds_never_shared_between_splits(self, tiny: Path) -> None:
        worlds = {
            s: {int(ds.ShardDataset(tiny, s)[i]["world_id"]) for i in range(len(ds.ShardDataset(tiny, s)))}
            for s in ds.SPLITS
        }
        assert not worlds["train"] & worlds["val"] and not worlds["train"] & worlds["test"]
        assert not worlds["val"] & worlds["test"]

    def test_works_with_a_torch_dataloader(self, tiny: Path) -> None:
        loader = torch.utils.data.DataLoader(ds.ShardDataset(tiny, "train"), batch_size=4)
        batch = next(iter(loader))
        assert batch["grids"].shape == (4, 4, 128, 128)

    def test_index_errors(self, tiny: Path) -> None:
        d = ds.ShardDataset(tiny, "val")
        with pytest.raises(IndexError):
            d[len(d)]
        assert torch.equal(d[-1]["grids"], d[len(d) - 1]["grids"])

    def test_unknown_split_and_missing_root(self, tiny: Path, tmp_path: Path) -> None:
        with pytest.raises(ds.DatasetError):
            ds.ShardDataset(tiny, "holdout")
        with pytest.raises(ds.DatasetError, match="manifest"):
            ds.ShardDataset(tmp_path, "train")

    def test_corrupt_manifest_and_shard(self, tiny: Path, tmp_path: Path) -> None:
        (tmp_path / "manifest.json").write_text("{not json")
        with pytest.raises(ds.DatasetError):
            ds.ShardDataset(tmp_path, "train")
        manifest = json.loads((tiny / "manifest.json").read_text())
        name = manifest["splits"]["train"][0]
        (tmp_path / "manifest.json").write_text(json.dumps(manifest))
        (tmp_path / name).write_bytes((tiny / name).read_bytes()[:1000])  # truncated copy
        with pytest.raises(ds.DatasetError, match="unreadable"):
            ds.ShardDataset(tmp_path, "train")[0]

    def test_tiny_dataset_is_fixed(self, tiny: Path, tmp_path: Path) -> None:
        again = make_tiny_dataset(tmp_path, n=32, seed=0)
        for s in ds.SPLITS:
            a, b = ds.ShardDataset(tiny, s), ds.ShardDataset(again, s)
            assert len(a) == len(b)
            for i in range(len(a)):
                assert torch.equal(a[i]["path_masks"], b[i]["path_masks"])
                assert torch.equal(a[i]["waypoints"], b[i]["waypoints"])


class TestCheckArrays:
    def test_valid(self) -> None:
        assert ds.check_arrays(arrays()) == 3

    @pytest.mark.parametrize(
        "key, value",
        [
            ("grids", np.zeros((3, 3, 16, 16), np.uint8)),
            ("grids", np.zeros((3, 4, 16, 16), np.float32)),
            ("path_masks", np.zeros((3, 8, 15, 16), np.uint8)),
            ("waypoints", np.zeros((3, 8, 16, 3), np.float32)),
            ("goals", np.zeros((3, 7, 2), np.float32)),
            ("n_goals", np.array([1, 2, 9], np.int64)),
            ("world_id", np.zeros(3, np.int32)),
        ],
    )
    def test_invalid(self, key: str, value: np.ndarray) -> None:
        bad = arrays()
        bad[key] = value
        with pytest.raises(ds.DatasetError):
            ds.check_arrays(bad)

    def test_nan_and_missing(self) -> None:
        bad = arrays()
        bad["waypoints"][0, 0, 0, 0] = np.nan
        with pytest.raises(ds.DatasetError, match="NaN"):
            ds.check_arrays(bad)
        del bad["goals"]
        with pytest.raises(ds.DatasetError, match="goals"):
            ds.check_arrays(bad)

    def test_write_is_atomic_and_readable(self, tmp_path: Path) -> None:
        path = ds.write_shard(tmp_path, 7, arrays())
        assert path.name == "shard-00007.npz" and [p.name for p in tmp_path.iterdir()] == [path.name]
        assert ds.read_shard(path)["grids"].shape == (3, 4, 16, 16)
        with pytest.raises(ds.DatasetError):
            ds.write_shard(tmp_path, 8, {**arrays(), "n_goals": np.full(3, -1, np.int64)})
