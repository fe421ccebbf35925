"""`forkpath bench flights`: the world set (every kind builds, routes lie in free space) and a --quick run of
two tiny closed-loop flights (four real nodes each, real Zenoh and MAVSDK), as CI runs it."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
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


def _rooms_and_corridors_pgm(path: Path) -> None:
    """A 24 m map of 2 m rooms on a 3.5 m pitch joined by 1.4 m corridors: only a room's middle has 0.8 m of
    clearance, so a mission end moved off the chosen goal lands in a corridor or a wall."""
    from PIL import Image

    res = 0.05
    free = np.zeros((480, 480), dtype=bool)
    for c in np.arange(1.75, 24.0, 3.5):
        lo, hi = int((c - 1.0) / res), int((c + 1.0) / res)
        wlo, whi = int((c - 0.7) / res), int((c + 0.7) / res)
        free[wlo:whi, :] = True  # corridors along rows ...
        free[:, wlo:whi] = True  # ... and columns
        for c2 in np.arange(1.75, 24.0, 3.5):
            lo2, hi2 = int((c2 - 1.0) / res), int((c2 + 1.0) / res)
            free[lo:hi, lo2:hi2] = True  # rooms
    free[[0, -1], :] = free[:, [0, -1]] = False
    Image.fromarray(np.where(free, 254, 0).astype(np.uint8), mode="L").save(path)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_real_cut_mission_ends_at_its_chosen_goal_where_the_drone_has_room(tmp_path, monkeypatch, seed):
    from scipy import ndimage

    from sim.flight_report import mission_goal_ne

    _rooms_and_corridors_pgm(tmp_path / "rooms.pgm")
    monkeypatch.setitem(bf.REAL_MAPS, "real_intel", "rooms.pgm")
    world = bf.make_world("real_intel", seed, tmp_path / "cut", tmp_path)
    occ, (origin_n, origin_e) = world.occupancy(1.0, 0.05)
    clearance = ndimage.distance_transform_edt(~occ) * 0.05
    goal = mission_goal_ne(world)
    at_goal = clearance[int((goal[0] - origin_n) / 0.05), int((goal[1] - origin_e) / 0.05)]
    assert at_goal > 0.75  # the cut chose its goal with 0.8 m of room (one cell of rounding)
    assert np.linalg.norm(goal - world.centerline_ne[-2]) >= 1.99  # the last leg runs on through the goal
    # the drone takes off at the NED origin, where its VIO frame starts (and about which sim.vio turns its drift)
    assert abs(world.start.north_m) < 1e-9 and abs(world.start.east_m) < 1e-9
    assert world.is_free(0.0, 0.0, 1.0, radius_m=0.4)


def test_route_to_goal_puts_the_mission_end_on_the_goal_whatever_the_path_near_it():
    from sim.flight_report import mission_goal_ne
    from sim.world import World

    for path in (
        np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 3.0], [5.5, 3.5]]),  # a bend 0.7 m before the goal
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]),  # a path that never gets 2 m from its goal
        np.array([[0.0, 0.0], [10.0, 0.0]]),
    ):
        world = World(boxes=np.zeros((0, 6)))
        world.centerline_ne = bf.route_to_goal(path)
        assert np.allclose(mission_goal_ne(world), path[-1])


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


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_sigterm_stops_the_benchmark_and_its_workers_mid_flight(tmp_path):
    # two workers: a short dead end and a long maze in lockstep; SIGTERM once the dead end is done, while the maze
    # still flies and the other worker waits on the pool's queue (an interrupt there broke the queue: a hang)
    cmd = [sys.executable, "-m", "common.cli", "bench", "flights", "--kinds", "dead_end,maze", "--per-kind", "1"]
    cmd += ["--seed", "2", "--lockstep-ms", "150", "--workers", "2", "--no-progress", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(tmp_path.glob("flights/dead_end-*/report.json")):
            time.sleep(0.2)
        workers = [p for p in _children(proc.pid) if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text()]
        assert len(workers) == 2 and not list(tmp_path.glob("flights/maze-*/report.json"))  # the maze in the air
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)  # a second one, while it stops (one in the pool's exit hook hung it)
        output, _ = proc.communicate(timeout=bf.STOP_GRACE_S + 20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, output
    assert "Traceback" not in output and "Exception ignored" not in output, output
    assert not [p for p in workers if Path(f"/proc/{p}").exists()]  # the workers went with it
    # what was flown is written, marked stopped: the dead end (the maze, stopped in the air, ended in the signal)
    data = json.loads((tmp_path / "flights" / "flights.json").read_text())
    assert data["meta"]["stopped"] and data["meta"]["flights_planned"] == 2
    assert [f["name"] for f in data["flights"]] == ["dead_end-2"] and data["flights"][0]["mission_completed"]
    assert "**Stopped**" in (tmp_path / "flights" / "flights.md").read_text()


def test_a_stopped_benchmark_flies_none_of_the_jobs_its_workers_already_hold(tmp_path):
    # one worker: a dead end, a maze, a corridor. Once the dead end is done the pool has handed the worker both the
    # others, so cancelling the queue does not reach the corridor; flown after the stop, it was counted as flown and
    # kept the stop waiting (a real flight's nodes, started then, were killed only at the grace's end)
    kinds = "dead_end,maze,corridor_L"
    cmd = [sys.executable, "-m", "common.cli", "bench", "flights", "--kinds", kinds, "--per-kind", "1", "--seed", "2"]
    cmd += ["--lockstep-ms", "150", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(tmp_path.glob("flights/dead_end-*/report.json")):
            time.sleep(0.2)
        time.sleep(1.0)  # the maze in the air
        assert not list(tmp_path.glob("flights/maze-*/report.json"))
        proc.send_signal(signal.SIGTERM)
        stopped_at = time.monotonic()
        output, _ = proc.communicate(timeout=bf.STOP_GRACE_S + 20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, output
    assert time.monotonic() - stopped_at < 15.0, output  # not the grace: the worker left once its flight stopped
    assert not list(tmp_path.glob("flights/corridor_L-*/report.json")), output  # never flown
    data = json.loads((tmp_path / "flights" / "flights.json").read_text())
    assert [f["name"] for f in data["flights"]] == ["dead_end-2"] and data["meta"]["flights_planned"] == 3


def _doorway_map(folder: Path, door_m: float, res_m: float = 0.025) -> Path:
    """A map_server map (PNG + YAML) of two 5 x 7 m rooms joined by one door `door_m` wide, at `res_m` a cell."""
    from PIL import Image

    n = int(round(12.0 / res_m))
    free = np.zeros((n, n), dtype=bool)
    a, b = int(0.5 / res_m), int(5.5 / res_m)
    free[a:b, int(0.5 / res_m) : int(7.5 / res_m)] = True
    free[int(6.5 / res_m) : int(11.5 / res_m), int(0.5 / res_m) : int(7.5 / res_m)] = True
    mid = int(4.0 / res_m)
    half = int(round(door_m / 2 / res_m))
    free[b : int(6.5 / res_m), mid - half : mid + half] = True
    Image.fromarray(np.where(free, 254, 0).astype(np.uint8)).save(folder / "rooms.png")
    (folder / "map.yaml").write_text(f"image: rooms.png\nresolution: {res_m}\norigin: [0.0, 0.0, 0.0]\n")
    return folder / "map.yaml"


def test_a_map_server_map_is_flown_as_its_own_kind_with_routes_through_its_narrow_door(tmp_path):
    folder = tmp_path / "lab"
    folder.mkdir()
    path = _doorway_map(folder, door_m=1.0)  # 1.0 m door at 2.5 cm cells: no route keeps 0.6 m from its walls
    jobs = bf.make_jobs([], 2, 7, tmp_path / "out", 60.0, [], REAL_MAPS, 150.0, [str(path)])
    assert [j.name for j in jobs] == ["map_lab-7", "map_lab-8"] and jobs[0].maps == (("map_lab", str(path)),)
    world = bf.make_world("map_lab", 7, tmp_path / "cut", REAL_MAPS, jobs[0].maps)
    assert world.kind == "map_lab" and world.extras["route_clearance_m"] == 0.45
    assert route_length_m(world) > 5.0
    assert all(world.is_free(n, e, 1.0, radius_m=0.4) for n, e in world.centerline_ne[:-1])
    with pytest.raises(bf.BenchFlightError, match="unknown world kind"):
        bf.make_jobs(["map_other"], 1, 0, tmp_path, 60.0, [], REAL_MAPS, None, [str(path)])
    with pytest.raises(bf.BenchFlightError, match="two maps with the same name"):
        bf.make_jobs([], 1, 0, tmp_path, 60.0, [], REAL_MAPS, None, [str(path), str(path)])


def test_a_map_with_no_route_or_a_broken_yaml_is_one_recorded_setup_failure(tmp_path):
    folder = tmp_path / "tight"
    folder.mkdir()
    path = _doorway_map(folder, door_m=0.5)  # each room alone has no 6 m route, and the door is too narrow
    with pytest.raises(bf.BenchFlightError, match="no window with a 6-11 m route"):
        bf.make_world("map_tight", 0, tmp_path / "cut", REAL_MAPS, (("map_tight", str(path)),))
    (folder / "map.yaml").write_text("image: rooms.png\nresolution: -1\n")
    job = bf.make_jobs([], 1, 0, tmp_path / "out", 60.0, [], REAL_MAPS, 150.0, [str(path)])[0]
    report = bf._fly(job)
    assert report["failure"].startswith("setup: ") and "'resolution'" in report["failure"]
    assert report["passed"] is False and "\n" not in report["failure"]
