"""`forkpath datagen`: determinism, local vs Dask, resume, splits by world, CLI errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from common.cli import main as cli_main
from groundstation.datagen import dataset as ds
from groundstation.datagen.generate import DatagenJobConfig, generate, label_scene, make_shard, plan_jobs

CFG = DatagenJobConfig(n_scenes=12, seed=3, source="mixed", pgm_every=3, shard_size=4)


def shard_arrays(root: Path) -> dict[str, dict[str, np.ndarray]]:
    manifest = ds.read_manifest(root)
    return {e["name"]: ds.read_shard(root / e["name"]) for e in manifest["shards"]}


def assert_same(a: dict[str, dict[str, np.ndarray]], b: dict[str, dict[str, np.ndarray]]) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        for key in ds.ARRAY_KEYS:
            np.testing.assert_array_equal(a[name][key], b[name][key], err_msg=f"{name}:{key}")


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("local")
    generate(root, CFG, workers=2, progress=False)
    return root


class TestPlan:
    def test_splits_are_by_world(self) -> None:
        jobs = plan_jobs(DatagenJobConfig(n_scenes=2000, shard_size=64))
        split_of: dict[int, str] = {}
        for job in jobs:
            assert split_of.setdefault(job.world_id, job.split) == job.split  # one world, one split
        assert {j.split for j in jobs} == {"train", "val", "test"}
        assert sum(j.n for j in jobs) == 2000
        assert {j.source for j in jobs} == {"sim", "pgm"}

    def test_pure_function_of_config(self) -> None:
        assert plan_jobs(CFG) == plan_jobs(dataclasses.replace(CFG))
        assert plan_jobs(CFG) != plan_jobs(dataclasses.replace(CFG, seed=4))


class TestGenerate:
    def test_manifest_and_counts(self, local_run: Path) -> None:
        m = ds.read_manifest(local_run)
        assert m["complete"] and m["seed"] == 3 and m["labeller"] == "geodesic"
        assert (
            m["T"] == 16
            and m["G_max"] == CFG.g_max == 4
            and m["grid"] == {"rows": 128, "cols": 128, "resolution_m": 0.05}
        )
        assert sum(m["counts"][s] for s in ds.SPLITS) == 12
        assert m["code_version"] and m["config"] == dataclasses.asdict(CFG)
        names = sorted(n for s in ds.SPLITS for n in m["splits"][s])
        assert names == [f"shard-{i:05d}.npz" for i in range(3)]

    def test_samples_are_labelled_and_collision_free(self, local_run: Path) -> None:
        for arrays in shard_arrays(local_run).values():
            for i in range(len(arrays["grids"])):
                g = int(arrays["n_goals"][i])
                grid = arrays["grids"][i]
                assert g >= 1
                assert (grid[:3].sum(axis=0) == 1).all()  # one-hot occupied / free / unknown
                for k in range(g):
                    mask = arrays["path_masks"][i, k].astype(bool)
                    wps = arrays["waypoints"][i, k]
                    assert mask[64, 64] and not (mask & (grid[0] > 0)).any()
                    np.testing.assert_allclose(wps[0], (64.0, 64.0))
                    np.testing.assert_allclose(wps[-1], arrays["goals"][i, k])
                    goal_cell = np.floor(arrays["goals"][i, k]).astype(int)
                    assert mask[goal_cell[0], goal_cell[1]]
                assert not arrays["path_masks"][i, g:].any() and not arrays["waypoints"][i, g:].any()

    def test_waypoints_keep_the_eval_drone_radius(self, local_run: Path) -> None:
        """Targets keep 0.2 m (4 cells) from walls outside the start footprint: eval's collision check."""
        from scipy import ndimage

        from common.grid_geometry import collides

        checked = 0
        for arrays in shard_arrays(local_run).values():
            for i in range(len(arrays["grids"])):
                clearance = ndimage.distance_transform_edt(arrays["grids"][i, 0] == 0)
                for k in range(int(arrays["n_goals"][i])):
                    assert not collides(arrays["waypoints"][i, k], clearance, 4.0), (i, k)
                    checked += 1
        assert checked >= 12

    def test_deterministic_for_a_seed(self, local_run: Path, tmp_path: Path) -> None:
        generate(tmp_path, CFG, workers=0, progress=False)  # in-process this time
        assert_same(shard_arrays(local_run), shard_arrays(tmp_path))

    def test_other_seed_other_samples(self) -> None:
        job = plan_jobs(CFG)[0]
        a, _ = make_shard(job, CFG)
        b, _ = make_shard(job, dataclasses.replace(CFG, seed=4))
        assert not np.array_equal(a["grids"], b["grids"])

    def test_dask_cluster_gives_the_same_samples(self, local_run: Path, tmp_path: Path) -> None:
        from distributed import LocalCluster

        with LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None, protocol="tcp"
        ) as cluster:
            assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
            generate(tmp_path, CFG, scheduler=cluster.scheduler_address, progress=False)
        assert_same(shard_arrays(local_run), shard_arrays(tmp_path))

    def test_resume_after_interruption(self, local_run: Path, tmp_path: Path) -> None:
        calls: list[int] = []

        def stop_after_first(job, stats):  # type: ignore[no-untyped-def]
            calls.append(job.index)
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            generate(tmp_path, CFG, workers=0, progress=False, on_shard=stop_after_first)
        partial = ds.read_manifest(tmp_path)
        assert len(partial["shards"]) == 1 and not partial["complete"]
        redone: list[int] = []
        generate(tmp_path, CFG, workers=0, progress=False, on_shard=lambda job, stats: redone.append(job.index))
        assert calls[0] not in redone and len(redone) == 2  # only the missing shards were made
        assert_same(shard_arrays(local_run), shard_arrays(tmp_path))

    def test_resume_with_other_config_refused(self, local_run: Path) -> None:
        with pytest.raises(ds.DatasetError, match="another config"):
            generate(local_run, dataclasses.replace(CFG, seed=9), workers=0, progress=False)

    def test_rrtstar_labeller(self) -> None:
        cfg = dataclasses.replace(CFG, labeller="rrtstar", rrt_time_s=0.2)
        job = dataclasses.replace(plan_jobs(cfg)[0], n=1)
        arrays, stats = make_shard(job, cfg)
        assert arrays["n_goals"][0] >= 1 and stats["labels"] >= 1
        grid = arrays["grids"][0]
        for k in range(int(arrays["n_goals"][0])):
            assert not (arrays["path_masks"][0, k].astype(bool) & (grid[0] > 0)).any()

    def test_bad_config(self, tmp_path: Path) -> None:
        for bad in (dict(n_scenes=0), dict(labeller="astar"), dict(source="web"), dict(sensor="lidar")):
            with pytest.raises(ds.DatasetError):
                generate(tmp_path, dataclasses.replace(CFG, **bad), workers=0, progress=False)

    def test_label_scene_bad_grid(self) -> None:
        from groundstation.flight.geodesic import GridPathError

        with pytest.raises(GridPathError):
            label_scene(np.zeros((2, 8, 8), np.uint8), CFG)


class TestCli:
    def test_datagen_command(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "d"
        rc = cli_main(
            [
                "datagen",
                "--out",
                str(out),
                "--scenes",
                "3",
                "--seed",
                "1",
                "--source",
                "sim",
                "--sensor",
                "visibility",
                "--shard-size",
                "2",
                "--workers",
                "0",
                "--no-progress",
            ]
        )
        assert rc == 0
        m = json.loads((out / "manifest.json").read_text())
        assert m["complete"] and sum(m["counts"][s] for s in ds.SPLITS) == 3
        assert "3 samples" not in capsys.readouterr().err

    def test_unreachable_scheduler_is_a_clean_error(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        import socket

        with socket.socket() as s:  # a free port nobody listens on
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        rc = cli_main(
            [
                "datagen",
                "--out",
                str(tmp_path / "x"),
                "--scenes",
                "2",
                "--scheduler",
                f"tcp://127.0.0.1:{port}",
                "--scheduler-timeout-s",
                "2",
                "--no-progress",
            ]
        )
        assert rc == 2
        err = capsys.readouterr().err
        assert "error" in err and "Traceback" not in err

    def test_bad_value_is_a_clean_error(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        rc = cli_main(["datagen", "--out", str(tmp_path / "y"), "--scenes", "0", "--no-progress"])
        assert rc == 2
        assert "scenes" in capsys.readouterr().err
