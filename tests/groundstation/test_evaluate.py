"""Quality metrics: collisions against inflated obstacles, minADE/minFDE, coverage, diversity, head wins."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from groundstation.evaluation.evaluate import (
    markdown_table,
    scene_metrics,
    summarise,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402


def _line(a: tuple[float, float], b: tuple[float, float], t: int = 16) -> np.ndarray:
    return np.linspace(a, b, t).astype(np.float32)


class TestSceneMetrics:
    def test_known_values(self) -> None:
        occ = np.zeros((64, 64), np.uint8)
        gt = np.zeros((8, 16, 2), np.float32)
        gt[0] = _line((32, 32), (2, 32))  # forward
        gt[1] = _line((32, 32), (32, 2))  # left
        pred = np.stack([_line((32, 32), (2, 34)), _line((32, 32), (32, 62)), _line((32, 32), (60, 32))])
        m = scene_metrics(pred, gt, 2, occ, 0.05)
        assert m["fde"][0] == pytest.approx(2 * 0.05, abs=1e-6)  # head 0 ends 2 cells from the forward goal
        assert m["wins"] == [0, 2]  # the left goal: the backward line is nearer on average than the forward one
        assert m["cov"] == [True, False] and m["cov_end"] == [True, False]
        assert m["collisions"] == [False, False, False]
        ends = pred[:, -1]
        want = np.mean([np.linalg.norm(ends[i] - ends[j]) for i, j in ((0, 1), (0, 2), (1, 2))]) * 0.05
        assert m["diversity_m"] == pytest.approx(want, rel=1e-6)

    def test_summary_and_table(self) -> None:
        per = [
            {
                "ade": [0.1],
                "fde": [0.2],
                "cov": [True],
                "cov_end": [False],
                "wins": [1],
                "collisions": [False, True],
                "gt_collisions": [True],
                "diversity_m": 1.0,
            },
            {
                "ade": [0.3, 0.5],
                "fde": [0.4, 0.6],
                "cov": [False, True],
                "cov_end": [True, True],
                "wins": [1, 0],
                "collisions": [False, False],
                "gt_collisions": [False, False],
                "diversity_m": 2.0,
            },
        ]
        s = summarise(per, 2)
        assert s["coverage_bound"] == pytest.approx(1.0) and s["coverage_G_le_k"] == pytest.approx(2 / 3)
        assert summarise(per, 1)["coverage_bound"] == pytest.approx(2 / 3)  # 1 head: one goal per scene at most
        assert s["minADE_k_m"] == pytest.approx(0.3) and s["minFDE_k_m"] == pytest.approx(0.4)
        assert s["coverage"] == pytest.approx(2 / 3) and s["coverage_end"] == pytest.approx(2 / 3)
        assert s["collision_rate"] == pytest.approx(0.25) and s["diversity_m"] == pytest.approx(1.5)
        assert s["head_wins"] == [1, 2] and s["gt_paths"] == 3 and s["gt_collision_rate"] == pytest.approx(1 / 3)
        table = markdown_table({"a": s, "b": s})
        assert table.splitlines()[0] == "| metric | a | b |" and "| head_wins | [1, 2] | [1, 2] |" in table


def test_eval_cli_on_a_tiny_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = nf.write_dataset(tmp_path / "data", n_train=2, n_val=2, n_test=6)
    out = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--data",
                str(data),
                "--real-scenes",
                "0",
                "--out",
                str(out),
                "--waypoints",
                "tsnet",
                "--also-waypoints",
                "checked",
            ]
        )
        == 0
    )
    res = json.loads((out / "eval.json").read_text())
    assert list(res["synthetic"]) == ["shipped+tsnet", "shipped+checked"]  # --waypoints first
    assert res["synthetic"]["shipped+checked"]["collision_rate"] <= res["synthetic"]["shipped+tsnet"]["collision_rate"]
    s = res["synthetic"]["shipped+tsnet"]
    assert s["scenes"] == 6 and 0.0 <= s["coverage"] <= 1.0 and 0.0 <= s["collision_rate"] <= 1.0
    assert sum(s["head_wins"]) == s["gt_paths"]
    assert "| minFDE_k_m |" in (out / "eval.md").read_text()
    assert (
        main(["eval", "--data", str(data), "--real-scenes", "0", "--out", str(out), "--reference", "--max-test", "2"])
        == 0
    )
    ref = json.loads((out / "eval.json").read_text())["synthetic"]["labeller, drone 1 cell off"]
    assert ref["scenes"] == 2 * 4 and ref["k"] == 4  # each scene from 4 offsets
    assert main(["eval", "--data", str(tmp_path / "none"), "--real-scenes", "0", "--out", str(out)]) == 2
    assert main(["eval", "--data", str(data), "--compare", "oops", "--real-scenes", "0"]) == 2
    assert "NAME=TPNET.pt" in capsys.readouterr().err
    assert main(["eval", "--data", str(data), "--also-waypoints", "tsnet,astar", "--real-scenes", "0"]) == 2
    assert "unknown mode(s) astar" in capsys.readouterr().err
    assert main(["eval", "--no-synthetic", "--real-scenes", "0"]) == 2
    assert "leaves nothing to evaluate" in capsys.readouterr().err


def test_eval_takes_a_map_server_map_of_a_building_it_never_saw(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from groundstation.evaluation.evaluate import map_file_set

    pgm = Path(__file__).resolve().parents[3] / "shared" / "data" / "real-maps" / "intel.pgm"
    if not pgm.is_file():
        pytest.skip("real maps not present")
    path = tmp_path / "intel.yaml"
    path.write_text(f"image: {pgm}\nresolution: 0.05\norigin: [0, 0, 0]\n")
    data = map_file_set(str(path), 3)
    assert data.grids.shape == (3, 4, 128, 128) and data.name == f"map {path}"
    assert (data.n_goals >= 1).all()  # labelled as the test splits are: each scene has its ways to go
    assert main(["eval", "--no-synthetic", "--real-scenes", "0", "--map", str(path)]) == 2
    assert "--map needs --real-scenes > 0" in capsys.readouterr().err
    assert main(["eval", "--no-synthetic", "--real-scenes", "2", "--map", str(tmp_path / "none.yaml")]) == 2
    err = capsys.readouterr().err
    assert "map file not found" in err and "Traceback" not in err
