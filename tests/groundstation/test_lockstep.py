"""`groundstation.evaluation.lockstep`: a flight in one process on a simulated clock (the same every time)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.cli import main
from common.config import load_config
from groundstation.evaluation.lockstep import fly
from sim.demo import DEMO_DEFAULTS
from sim.world_gen import generate_world


def test_an_l_turn_at_speed_is_flown_clear_of_its_walls(tmp_path: Path) -> None:
    # corridor_L seed 0: a 90 deg turn from a 2 m corridor at up to 1.8 m/s, where the pilot before 2026-12-21
    # (new plans joined with a corner, the vehicle's distance off its setpoints unseen) slid into the far wall
    report = fly(generate_world("corridor_L", seed=0), load_config(None, DEMO_DEFAULTS), 0.15, 60.0, tmp_path)
    assert report["mission_completed"]
    assert report["collisions"] == 0
    assert report["min_clearance_m"] >= 0.25  # the airframe's 0.15 m and 0.1 m to spare
    assert [j["taken"] for j in report["junctions"]] == ["right"]
    assert report["tracking_m"]["p95"] <= 0.3
    # beside its path, what the clearance pays for: <= 0.25 m on the AVX-512 cores this was written on, 0.274 m on
    # AVX2 ones (0.254 m there with float32 or torch), 0.20-0.35 m on seeds 1-6 (each with >= 0.31 m clearance);
    # the old pilot's slide into the far wall is what the collision and clearance lines above catch
    assert report["off_path_max_m"] <= 0.3
    assert (tmp_path / "report.png").stat().st_size > 0


def test_bench_flights_in_lockstep_writes_its_report_and_refuses_a_bad_latency(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["bench", "flights", "--quick", "--lockstep-ms", "150", "--out", str(tmp_path), "--no-progress"])
    out = capsys.readouterr().out
    summary = json.loads((tmp_path / "flights" / "flights.json").read_text())
    reports = summary["flights"]
    assert len(reports) == 2 and all("tracking_m" in r for r in reports)
    assert "Flown in lockstep" in out
    assert code == (0 if all(summary["summary"]["goals_met"].values()) else 1)
    assert main(["bench", "flights", "--quick", "--lockstep-ms", "-5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--lockstep-ms" in err[0]


def test_the_camera_noise_follows_sim_seed_and_nothing_else() -> None:
    # the benchmark's spread between noise draws (docs/experiments) is measured with sim.seed: the same seed
    # flies the same flight, another seed another one
    world = generate_world("corridor_L", seed=0)

    def flown(seed: int) -> tuple[float, float]:
        r = fly(world, load_config(None, [*DEMO_DEFAULTS, f"sim.seed={seed}"]), 0.15, 4.0, None)
        return r["distance_m"], r["min_clearance_m"]

    first = flown(0)
    assert flown(0) == first
    assert flown(1) != first


REAL_MAPS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real-maps"


def test_a_goal_in_a_seen_pocket_of_a_real_map_is_reached(tmp_path: Path) -> None:
    # real_intel-5: the goal 1 m inside a pocket of the lab's map that the camera had seen whole; no proposal led
    # into it, and before the goal way (2026-12-24) the drone turned back there and wandered 109 m in 150 s
    if not REAL_MAPS.is_dir():
        pytest.skip("real maps not present")
    from groundstation.evaluation.bench_flights import make_world

    world = make_world("real_intel", 5, tmp_path, REAL_MAPS)
    report = fly(world, load_config(None, [*DEMO_DEFAULTS, "sim.seed=1"]), 0.12, 30.0)
    assert report["mission_completed"] and report["collisions"] == 0
    assert report["distance_m"] <= 1.5 * report["route_length_m"]
