"""`forkpath bench flights`: the world set (every kind builds, routes lie in free space) and a --quick run of
two tiny closed-loop flights (four real nodes each, real Zenoh and MAVSDK), as CI runs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.evaluation import bench_flights as bf
from sim.flight_report import route_length_m

REAL_MAPS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real-maps"


@pytest.mark.parametrize("kind", ["pgm", "real_intel", "real_willow"])
def test_file_and_real_map_worlds_have_a_route_through_free_space(tmp_path, kind):
    if kind.startswith("real") and not REAL_MAPS.is_dir():
        pytest.skip("real maps not present")
    world = bf.make_world(kind, 3, tmp_path, REAL_MAPS)
    assert world.kind == kind and world.name == f"{kind}-3"
    assert route_length_m(world) > 5.0
    line = world.centerline_ne[:-1]  # the last point is the mission goal margin past the end
    assert all(world.is_free(n, e, 1.0, radius_m=0.3) for n, e in line)
    assert world.is_free(world.start.north_m, world.start.east_m, 1.0, radius_m=0.4)
    assert bf.make_world(kind, 3, tmp_path, REAL_MAPS).boxes.shape == world.boxes.shape  # seeded


def test_unknown_kind_is_a_clear_error(tmp_path):
    with pytest.raises(bf.BenchFlightError, match="unknown world kind"):
        bf.make_jobs(["towers"], 1, 0, tmp_path, 10.0, [], REAL_MAPS)


def test_table_counts_per_kind_and_goals():
    def flight(kind, passed, collisions=0, speed=1.2):
        return {
            "name": f"{kind}-{speed}",
            "kind": kind,
            "passed": passed,
            "mission_completed": passed,
            "collisions": collisions,
            "junctions": [{"asked": "left", "taken": "left" if passed else "right"}],
            "mean_speed_m_s": speed,
            "airborne_s": 10.0,
            "distance_m": 10.0 * speed,
            "route_length_m": 10.0,
            "min_clearance_m": 0.5,
            "latency_ms": {"median": 50.0, "p95": 80.0, "n": 10},
        }

    reports = [flight("maze", True), flight("maze", False, 1, 0.8), flight("rooms", True)]
    md, summary = bf.table(reports)
    assert "| maze | 2 | 1 | 1 | 1/2 |" in md and "| rooms | 1 | 1 | 0 | 1/1 |" in md
    met = bf.goals_met(summary, loaded=False)
    assert not met["collisions"] and not met["completed"] and met["mean_speed"]
    assert abs(summary["all"]["mean_speed_all_m_s"] - (12 + 8 + 12) / 30) < 1e-3


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_quick_benchmark_flies_two_tiny_worlds(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "bench", "flights", "--quick", "--no-progress", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=380,
    )
    out = tmp_path / "flights"
    data = json.loads((out / "flights.json").read_text())
    assert [f["kind"] for f in data["flights"]] == ["corridor_L", "dead_end"], proc.stdout + proc.stderr
    for f in data["flights"]:
        assert f["collisions"] == 0, f
        assert f["mission_completed"], f["failure"]
        assert f["latency_ms"]["n"] > 0
    assert data["summary"]["all"]["junctions_as_asked"] == 1
    assert "| corridor_L | 1 | 1 | 0 | 1/1 |" in (out / "flights.md").read_text()
    assert (out / "contact_sheet.png").stat().st_size > 10_000
