"""`forkpath bench planners`: a --quick run end to end, its pieces, bad input; two pytest benchmarks."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.cli import main as cli_main
from common.messages import GridChannel
from groundstation.datagen.scenes import REAL_MAPS_DIR
from groundstation.evaluation import bench_planners as bp
from groundstation.evaluation import bench_report as br
from groundstation.flight import geodesic as geo
from groundstation.flight.planner import Planner
from groundstation.models import checkpoints
from groundstation.models.tpnet import TPNet, TPNetConfig
from groundstation.models.tsnet import TSNet, TSNetConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402

GRID = {"rows": 128, "cols": 128, "resolution_m": 0.05}


def write_random_weights(root: Path) -> Path:
    """Untrained TPNet + TSNet checkpoints: the real networks' cost, meaningless proposals."""
    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    for kind, cfg, model in (
        ("tpnet", TPNetConfig(), TPNet(TPNetConfig())),
        ("tsnet", TSNetConfig(), TSNet(TSNetConfig())),
    ):
        checkpoints.save(
            root / f"{kind}.pt",
            {
                "format": checkpoints.FORMAT,
                "kind": kind,
                "grid": GRID,
                "model_config": checkpoints.model_config_dict(cfg),
                "state_dict": model.state_dict(),
            },
        )
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_random_weights(tmp_path_factory.mktemp("weights"))


@pytest.fixture(scope="module")
def planner(weights: Path) -> Planner:
    return Planner(weights)


@pytest.fixture(scope="module")
def quick_run(weights: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    out = tmp_path_factory.mktemp("bench")
    real = "1" if (REAL_MAPS_DIR / "intel.pgm").is_file() else "0"
    code = cli_main(
        [
            "bench",
            "planners",
            "--quick",
            "--out",
            str(out),
            "--weights",
            str(weights),
            "--real-scenes",
            real,
            "--no-progress",
        ]
    )
    return code, out


def _finite_positive(v: float) -> bool:
    return isinstance(v, float) and math.isfinite(v) and v > 0


class TestQuickRun:
    def test_writes_the_three_outputs(self, quick_run: tuple[int, Path]) -> None:
        code, out = quick_run
        assert code == 0
        md = (out / "bench.md").read_text()
        for title in ("Table 1", "Table 2", "Ablations", "number of choices k", "Targets"):
            assert title in md
        for label in br.LABELS.values():
            assert label in md
        assert (out / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def test_times_are_positive_and_finite(self, quick_run: tuple[int, Path]) -> None:
        data = json.loads((quick_run[1] / "bench.json").read_text())
        times = data["summary"]["times"]
        assert set(times) == set(bp.TIME_METHODS)
        for method in bp.TIME_METHODS:
            assert _finite_positive(times[method]["all"]["median_ms"]), method
            assert times[method]["all"]["p95_ms"] >= times[method]["all"]["median_ms"]
        scaling = data["result"]["scaling_s"]
        n_scenes = len(data["result"]["scenes"])
        for method in bp.TIME_METHODS:
            assert sorted(int(k) for k in scaling[method]) == list(range(1, 9))
            for per_scene in scaling[method].values():
                assert len(per_scene) == n_scenes and all(_finite_positive(t) for t in per_scene)

    def test_lengths_and_collision_free_shares(self, quick_run: tuple[int, Path]) -> None:
        data = json.loads((quick_run[1] / "bench.json").read_text())
        lengths = data["summary"]["lengths"]
        assert set(lengths) == set(br.path_methods(data["result"]))
        for method, entry in lengths.items():
            assert 0.0 <= entry["found"] <= 1.0, method
            if entry["found"] > 0:
                assert _finite_positive(entry["mean_m"]), method
                assert 0.0 <= entry["collision_free"] <= 1.0, method
        # the grid-geodesic optimum is never longer than what a sampling planner finds on the same goals
        for r in data["result"]["paths"]:
            assert r["length_m"] is None or (math.isfinite(r["length_m"]) and r["length_m"] > 0)
        by_goal: dict[tuple[str, int], dict[str, float]] = {}
        for r in data["result"]["paths"]:
            if r["length_m"] is not None:
                by_goal.setdefault((r["scene"], r["goal"]), {})[r["method"]] = r["length_m"]
        for lens in by_goal.values():
            for m in ("rrtstar/T-PL", "bitstar/T-PL"):
                if m in lens:
                    assert lens["geodesic"] <= lens[m] * 1.05

    def test_targets_are_reported_with_values(self, quick_run: tuple[int, Path]) -> None:
        data = json.loads((quick_run[1] / "bench.json").read_text())
        targets = data["summary"]["targets"]
        assert set(targets) == {"time_ratio", "length_ratio", "k_ratio"}
        # issue 22's goals: <= 0.5 x BIT* T-PL, within 1.01 x Informed-RRT* over the goals reached, t(8)/t(1) <= 1.25
        assert {k: t["bound"] for k, t in targets.items()} == {"time_ratio": 0.5, "length_ratio": 1.01, "k_ratio": 1.25}
        assert "BIT*" in targets["time_ratio"]["what"] and "reaches" in targets["length_ratio"]["what"]
        for t in targets.values():
            assert isinstance(t["met"], bool) and t["value"] is not None and t["value"] > 0

    def test_the_length_target_compares_paths_with_the_same_end(self, quick_run: tuple[int, Path]) -> None:
        """forkpath's trajectory ends near a goal (within COVERAGE_M), not at it: its length is held against the
        reference planner's, and the grid geodesic's, planned to forkpath's own end, on every goal it reached."""
        data = json.loads((quick_run[1] / "bench.json").read_text())
        result, summary = data["result"], data["summary"]
        planned, exact = bp.own_end_methods(result["options"]["budgets_s"])
        by_goal: dict[tuple[str, int], dict[str, dict]] = {}
        for r in result["paths"]:
            by_goal.setdefault((r["scene"], r["goal"]), {})[r["method"]] = r
        reached = {k for k, recs in by_goal.items() if (recs["forkpath"]["end_error_m"] or 99.0) <= br.COVERAGE_M}
        assert reached, "random weights reach no goal: nothing is compared"
        assert {k for k, recs in by_goal.items() if exact in recs} == reached
        pairs = []
        for k in reached:
            recs = by_goal[k]
            assert recs[exact]["length_m"] is not None  # forkpath got there, so the optimum does
            if recs[planned]["length_m"] is not None:
                assert recs[exact]["length_m"] <= recs[planned]["length_m"] * 1.001  # nothing beats the optimum
                # both end where forkpath's trajectory ends, so both are as far from the goal as it is
                assert abs(recs[planned]["end_error_m"] - recs["forkpath"]["end_error_m"]) <= 0.1
                pairs.append((recs["forkpath"]["length_m"], recs[planned]["length_m"]))
        target = summary["targets"]["length_ratio"]
        assert target["value"] == pytest.approx(sum(a for a, _ in pairs) / sum(b for _, b in pairs))
        assert f"{len(pairs)} goals" in target["what"] and "same start and end" in target["what"]

    def test_from_json_renders_the_same_tables(self, quick_run: tuple[int, Path], tmp_path: Path) -> None:
        out = quick_run[1]
        assert cli_main(["bench", "planners", "--from-json", str(out / "bench.json"), "--out", str(tmp_path)]) == 0
        assert (tmp_path / "bench.md").read_text() == (out / "bench.md").read_text()
        assert (tmp_path / "scaling.png").is_file()


def test_an_end_is_moved_into_the_reachable_space_like_a_goal() -> None:
    grid = np.zeros((4, 40, 40), np.uint8)
    grid[GridChannel.FREE] = 1
    grid[GridChannel.FREE, :, 30:] = 0
    grid[GridChannel.OCCUPIED, :, 30:] = 1  # a wall from column 30 on
    scene = bp.BenchScene(
        "s", "synthetic", grid, (20.0, 10.0), np.array([[20.5, 20.5]]), np.zeros((40, 40), bool), [], 0.0
    )
    scene.space = geo.scene_traversable(grid, scene.start_rc, 4.0)
    snap = bp.space_snapper(scene)
    inside = snap(np.array([20.3, 12.7]))
    assert inside is not None and np.array_equal(inside, [20.3, 12.7])  # reachable already: unchanged
    near_wall = snap(np.array([20.5, 27.5]))  # within the drone radius of the wall
    assert near_wall is not None and scene.space[int(near_wall[0]), int(near_wall[1])]
    assert np.linalg.norm(near_wall - [20.5, 27.5]) <= bp.GOAL_SNAP_CELLS
    assert snap(np.array([20.5, 38.5])) is None  # deep in the wall: no end to plan to
    assert snap(np.array([-3.0, 5.0])) is None  # off the grid


def test_from_json_of_another_file_is_a_user_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"result": {"scenes": []}}))
    for path in (other, tmp_path / "missing.json"):
        assert cli_main(["bench", "planners", "--from-json", str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "--from-json" in err and "Traceback" not in err


class TestPieces:
    def test_planner_with_k_keeps_the_trunk_and_changes_the_heads(self, planner: Planner) -> None:
        same, trained = bp.planner_with_k(planner, planner.k)
        assert same is planner and trained
        other, trained = bp.planner_with_k(planner, 7)
        assert not trained and other.k == 7 and planner.k == 4
        wps, scores, props = other.propose(nf.make_arrays(1)["grids"])
        assert wps.shape == (1, 7, planner.n_waypoints, 2) and props.shape == (1, 7, 128, 128)
        base, new = planner.tpnet.state_dict(), other.tpnet.state_dict()
        kept = [n for n, t in new.items() if n in base and base[n].shape == t.shape]
        assert set(new) == set(base) and len(kept) > len(new) // 2
        assert all(torch.equal(new[n], base[n]) for n in kept)
        assert any(base[n].shape != t.shape for n, t in new.items() if n in base)  # the k-sized heads

    def test_prepare_scene_puts_goals_inside_the_planning_space(self) -> None:
        grid = nf.make_scene("t")["grids"]
        scene = bp.prepare_scene(grid, "t", "synthetic", bp.BenchOptions(repeats=1), 0.05)
        assert scene is not None and len(scene.goals) == 2  # a T junction: left and right
        for goal, path in zip(scene.goals, scene.geodesic, strict=True):
            assert scene.space[int(goal[0]), int(goal[1])]
            assert np.allclose(path[-1], goal)
        assert scene.detect_s > 0

    def test_dead_end_gives_no_scene(self) -> None:
        grid = nf.make_scene("corridor")["grids"]
        grid[1, :40], grid[0, :40], grid[2, :40] = 0, 1, 0  # wall off the corridor ahead
        assert bp.prepare_scene(grid, "dead", "synthetic", bp.BenchOptions(repeats=1), 0.05) is None

    def test_proposal_problem_goes_to_the_far_end_of_the_proposal(self) -> None:
        grid = nf.make_scene("left")["grids"]
        scene = bp.prepare_scene(grid, "left", "synthetic", bp.BenchOptions(repeats=1), 0.05)
        assert scene is not None
        prob = grid[1].astype(np.float32)  # the whole corridor as one proposal
        problem = bp.proposal_problem(prob, scene)
        assert problem is not None
        region, goal, length = problem
        assert goal[1] < 20 and abs(goal[0] - scene.goals[0][0]) < 12  # at the left exit
        assert region[int(goal[0]), int(goal[1])] and length > 40
        assert bp.proposal_problem(np.zeros_like(prob), scene) is None  # an empty proposal leads nowhere

    def test_timed_plan_reports_a_path_and_a_time(self) -> None:
        grid = nf.make_scene("corridor")["grids"]
        scene = bp.prepare_scene(grid, "c", "synthetic", bp.BenchOptions(repeats=1), 0.05)
        assert scene is not None
        from groundstation.datagen.ompl_planners import PlanRequest

        path, seconds = bp.timed_plan(PlanRequest(scene.space, scene.start_rc, tuple(scene.goals[0]), "bitstar", 1.0))
        assert path is not None and np.allclose(path[-1], scene.goals[0]) and 0 < seconds < 1.5


class TestAblations:
    def test_nested_eval_json_becomes_tables(self, tmp_path: Path) -> None:
        path = tmp_path / "eval.json"
        path.write_text(
            json.dumps(
                {
                    "synthetic": {
                        "full": {"coverage": 0.9, "head_wins": [1, 2]},
                        "no_skips": {"coverage": 0.7, "head_wins": [3, 0]},
                    }
                }
            )
        )
        text = br.ablation_tables(path)
        assert "| full | 0.9 |" in text and "| no_skips | 0.7 |" in text and "head_wins" not in text

    def test_missing_or_corrupt_file_is_said(self, tmp_path: Path) -> None:
        assert "No ablation results" in br.ablation_tables(None)
        bad = tmp_path / "bad.json"
        bad.write_text("{not json")
        assert "unreadable" in br.ablation_tables(bad)
        assert br.find_ablations(tmp_path) is None
        assert br.find_ablations(tmp_path, str(bad)) == bad


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--budgets", "2,x"], "--budgets"),
        (["--scenes", "0"], "at least one"),
        (["--data", "/nonexistent/dataset"], "no dataset"),
        (["--workers", "0"], "workers"),
    ],
)
def test_bad_options_are_one_line_errors(
    weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    code = cli_main(["bench", "planners", "--quick", "--out", str(tmp_path), "--weights", str(weights), *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_missing_weights_are_a_user_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli_main(["bench", "planners", "--quick", "--out", str(tmp_path), "--weights", str(tmp_path / "none")])
    assert code == 2 and "not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- benchmarks (`forkpath bench all`)


@pytest.fixture(scope="module")
def t_scene() -> bp.BenchScene:
    scene = bp.prepare_scene(nf.make_scene("x")["grids"], "x", "synthetic", bp.BenchOptions(repeats=1), 0.05)
    assert scene is not None
    return scene


@pytest.mark.bench
def test_bench_forkpath_four_trajectories(benchmark, planner: Planner, t_scene: bp.BenchScene) -> None:  # type: ignore[no-untyped-def]
    torch.set_num_threads(1)
    wps, _, _ = benchmark(planner.propose, t_scene.grid[None])
    assert wps.shape == (1, 4, planner.n_waypoints, 2)


@pytest.mark.bench
def test_bench_bitstar_four_goals_tpl(benchmark, t_scene: bp.BenchScene) -> None:  # type: ignore[no-untyped-def]
    from groundstation.datagen import goals as goals_mod
    from groundstation.datagen.ompl_planners import plan

    def four() -> int:
        goals_mod.detect_goals(t_scene.grid)
        found = 0
        for i in range(4):
            j = i % len(t_scene.goals)
            threshold = 2.0 * geo.path_length(t_scene.geodesic[j])
            found += (
                plan(t_scene.space, t_scene.start_rc, tuple(t_scene.goals[j]), "bitstar", 2.0, threshold) is not None
            )
        return found

    assert benchmark(four) == 4


def test_bench_latency_flies_the_demo_with_the_config_it_was_given(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--set` and `--config` reach the flight (they were dropped: an A/B of a setting flew the defaults twice)."""
    from groundstation.evaluation import bench

    ran: list[list[str]] = []
    monkeypatch.setattr(bench, "run_in_foreground", lambda cmd, cwd: ran.append(cmd) or 1)
    config = tmp_path / "c.toml"
    config.write_text("[map]\npose_extrapolate_s = 0.0\n")
    args = ["bench", "latency", "--out", str(tmp_path), "--config", str(config), "--set", "pilot.max_speed_m_s=1.0"]
    assert cli_main(args) == 2  # no report: a user error, one line
    cmd = ran[0]
    assert cmd[cmd.index("--config") + 1] == str(config)
    assert cmd[cmd.index("--set") + 1] == "pilot.max_speed_m_s=1.0"
