"""`forkpath bench flights`: full closed-loop flights (`forkpath demo`'s four nodes) over seeded worlds of
every kind, several in parallel, and a report per kind.

Worlds: the eight generated kinds (`sim.world_gen.KINDS`), `pgm` (a generated maze drawn as a floor-plan
image and read back through `sim.world.world_from_pgm`), and `real_intel` / `real_willow` (windows cut
from the real maps in ../shared/data/real-maps, with a route along the shortest path between two points
of the building found on the map). Each world is flown along its own route by `sim.demo.fly_world` in a
worker process of its own (its own ports, its own child nodes); `--load N` runs N busy processes beside
the flights, as a loaded ground-station laptop would.

Outputs in --out: flights.json (every flight's report and the per-kind table), flights.md (the table),
contact_sheet.png (every flight's picture), and one folder per flight with its logs and report.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.frames import PoseNED
from common.messages import RouteChoice
from sim.world import World, WorldError, read_pgm_occupancy, world_from_pgm
from sim.world_gen import KINDS, generate_world

PGM_KIND = "pgm"
REAL_MAPS = {"real_intel": "intel.pgm", "real_willow": "willow-full-0.05.pgm"}
ALL_KINDS = (*KINDS, PGM_KIND, *REAL_MAPS)
REAL_RES_M = 0.05  # both real maps: 5 cm a pixel (see their README)
CUT_M = 16.0  # side of the window cut from a real map
MAP_ROUTE_CLEARANCES_M = (0.6, 0.45, 0.35)  # a --map map's route keeps the first of these from walls that fits
GOALS = {"completed": 0.96, "junctions": 0.98, "mean_speed_m_s": 1.0, "collisions": 0}
LOADED_GOALS = {"completed": 0.90, "collisions": 0}


@dataclass(frozen=True)
class FlightJob:
    name: str
    kind: str
    seed: int
    out: str
    timeout_s: float
    overrides: tuple[str, ...]
    real_maps: str
    lockstep_ms: float | None = None  # fly in one process on a simulated clock, the ground station this slow
    maps: tuple[tuple[str, str], ...] = ()  # (kind, map_server YAML path) of the maps given with --map


class BenchFlightError(ValueError):
    """A benchmark that cannot be set up (bad kind, missing map)."""


# --------------------------------------------------------------------------- worlds


def _pgm_floor_plan(seed: int, folder: Path) -> World:
    """A generated maze drawn as a floor-plan PGM (black walls, white floor) and read back from it."""
    from PIL import Image

    gen = generate_world("maze", seed=seed, n_junctions=2)
    occ, (origin_n, origin_e) = gen.occupancy(1.0, 0.05)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"floor-plan-{seed}.pgm"
    Image.fromarray(np.where(occ[::-1], 0, 254).astype(np.uint8), mode="L").save(path)
    world = world_from_pgm(path, 0.05, origin_ne_m=(origin_n, origin_e))
    world.name, world.kind, world.seed = f"pgm-{seed}", PGM_KIND, seed
    world.start, world.junctions, world.route, world.centerline_ne = (
        gen.start,
        gen.junctions,
        gen.route,
        gen.centerline_ne,
    )
    return world


def _bfs_path(passable: NDArray[np.bool_], start: tuple[int, int]) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
    """Breadth-first distances (cells, 8-connected counted as 1) and predecessors over `passable`."""
    rows, cols = passable.shape
    dist = np.full(passable.shape, -1, dtype=np.int32)
    pred = np.full(passable.shape, -1, dtype=np.int64)
    dist[start] = 0
    queue = deque([start])
    steps = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]
    while queue:
        i, j = queue.popleft()
        for di, dj in steps:
            a, b = i + di, j + dj
            if 0 <= a < rows and 0 <= b < cols and passable[a, b] and dist[a, b] < 0:
                dist[a, b] = dist[i, j] + 1
                pred[a, b] = i * cols + j
                queue.append((a, b))
    return dist, pred


def route_to_goal(path_ne: NDArray[np.float64], margin_m: float = 2.0) -> NDArray[np.float64]:
    """The route centre-line of a path (N, 2) whose last point is the goal: `sim.flight_report.mission_goal_ne`
    puts the mission's end `margin_m` (at most half the last leg) before a centre-line's end, so the line
    goes on past the goal, straight from the last point at least `margin_m` before it, by exactly that much.

    The goal was chosen for its clearance and the path to it for the drone's: a mission end pushed past it
    lands in the clutter beside it (a wall or a slot the drone cannot enter)."""
    goal = path_ne[-1]
    far = np.linalg.norm(path_ne[:-1] - goal, axis=1) >= margin_m
    last = int(np.flatnonzero(far)[-1]) if far.any() else 0  # the start, on a path that stays near its goal
    keep = path_ne[: last + 1]
    leg = goal - keep[-1]
    length = float(np.linalg.norm(leg))
    if length < 1e-9:
        raise BenchFlightError("route: the goal is the start")
    # the last leg runs back through the goal; mission_goal_ne steps back min(margin, half the leg) from its end
    extend = min(margin_m, length)
    return np.concatenate([keep, [goal + leg / length * extend]])


def map_kind(path: str | Path) -> str:
    """The world kind of a map given with --map: `map_` and the YAML's name (its folder's, for a map.yaml)."""
    p = Path(path)
    stem = p.parent.name if p.stem == "map" and p.parent.name else p.stem
    return "map_" + "".join(c if c.isalnum() or c in "-_" else "_" for c in stem)


def _map_solid(path: Path) -> NDArray[np.bool_]:
    """A map_server map's solid cells (occupied or unknown) on REAL_RES_M cells, in image orientation."""
    from sim.ros_map import RosMapError, read_ros_map, resample

    try:
        m = read_ros_map(path)
    except RosMapError as exc:
        raise BenchFlightError(str(exc)) from None
    return resample(m.solid(), m.resolution_m, REAL_RES_M)


def _real_cut(kind: str, seed: int, maps_dir: Path, folder: Path, map_file: str | None = None) -> World:
    """A CUT_M window of a real map (or of a map_server map: `map_file`) around a random free point; the route is
    the shortest path (kept 0.6 m from walls; a `map_file`'s as near as MAP_ROUTE_CLEARANCES_M allow) from the
    window's free point nearest its centre to a point 6-11 m of path away with 0.2 m more room
    around it, where the mission ends (`route_to_goal`). The start is the NED origin."""
    from scipy import ndimage

    if map_file is not None:
        path = Path(map_file)
        occ_img = _map_solid(path)
    else:
        path = maps_dir / REAL_MAPS[kind]
        if not path.is_file():
            raise BenchFlightError(f"{kind}: real map {path} not found (give --real-maps DIR)")
        occ_img = read_pgm_occupancy(path)
    rng = np.random.default_rng(seed)
    side = int(CUT_M / REAL_RES_M)
    coarse = 2  # paths are searched at 10 cm
    clearance = ndimage.distance_transform_edt(~occ_img) * REAL_RES_M
    # the shipped maps' routes keep 0.6 m from walls; a map given with --map may be a home or a lab whose doors
    # that rules out, so its route may come as near as 0.35 m (0.1 m beside a 0.25 m drone) where none is wider
    for route_clear_m in (0.6,) if map_file is None else MAP_ROUTE_CLEARANCES_M:
        world = _cut_window(kind, seed, path, folder, occ_img, clearance, rng, side, coarse, route_clear_m)
        if world is not None:
            return world
    raise BenchFlightError(f"{kind}: no window with a 6-11 m route found for seed {seed}")


def _cut_window(
    kind: str,
    seed: int,
    path: Path,
    folder: Path,
    occ_img: NDArray[np.bool_],
    clearance: NDArray[np.float64],
    rng: np.random.Generator,
    side: int,
    coarse: int,
    route_clear_m: float,
) -> World | None:
    """One try of `_real_cut` with routes `route_clear_m` from walls: the world, or None where 60 windows gave none."""
    from PIL import Image
    from scipy import ndimage

    candidates = np.argwhere(clearance > route_clear_m + 0.2)
    for _attempt in range(60):
        ci, cj = candidates[int(rng.integers(len(candidates)))]
        i0, j0 = max(0, ci - side // 2), max(0, cj - side // 2)
        crop = np.ones((side, side), dtype=bool)  # a map smaller than the window is solid around it
        part = occ_img[i0 : i0 + side, j0 : j0 + side]
        crop[: part.shape[0], : part.shape[1]] = part
        if part.shape != (side, side) and min(occ_img.shape) >= side:
            continue
        crop[[0, -1], :] = True  # the window is closed: nothing flies out of the cut
        crop[:, [0, -1]] = True
        clear = ndimage.distance_transform_edt(~crop[::-1]) * REAL_RES_M  # grid rows grow northwards
        passable = clear[::coarse, ::coarse] > route_clear_m
        centre = np.array(passable.shape) // 2
        free = np.argwhere(passable & (clear[::coarse, ::coarse] > route_clear_m + 0.1))
        if not len(free):
            continue
        s = tuple(free[np.argmin(np.linalg.norm(free - centre, axis=1))])
        dist, pred = _bfs_path(passable, (int(s[0]), int(s[1])))
        cells_m = coarse * REAL_RES_M
        roomy = clear[::coarse, ::coarse] > route_clear_m + 0.2
        goal_ok = np.argwhere((dist * cells_m >= 6.0) & (dist * cells_m <= 11.0) & roomy)
        if not len(goal_ok):
            continue
        g = goal_ok[int(rng.integers(len(goal_ok)))]
        chain = [int(g[0]) * passable.shape[1] + int(g[1])]
        while pred.flat[chain[-1]] >= 0:
            chain.append(int(pred.flat[chain[-1]]))
        cells = np.array([divmod(c, passable.shape[1]) for c in chain[::-1]], dtype=np.float64)
        # the take-off point is the NED origin, as in the generated worlds: a VIO's frame starts where it was
        # switched on, and its heading drift turns the map about that point (sim.vio rotates about the origin:
        # a start 11 m from it turned the map under the drone by 0.1-0.3 m within a minute)
        offset = (cells[0] + 0.5) * cells_m
        line = (cells + 0.5) * cells_m - offset
        keep = np.unique(np.concatenate([np.arange(0, len(line), 10), [len(line) - 1]]))
        folder.mkdir(parents=True, exist_ok=True)
        img_path = folder / f"{kind}-{seed}.pgm"
        Image.fromarray(np.where(crop, 0, 254).astype(np.uint8), mode="L").save(img_path)
        world = world_from_pgm(img_path, REAL_RES_M, origin_ne_m=(-float(offset[0]), -float(offset[1])))
        first = line[min(10, len(line) - 1)] - line[0]
        world.start = PoseNED.from_yaw(
            float(line[0, 0]), float(line[0, 1]), world.start.down_m, math.atan2(float(first[1]), float(first[0]))
        )
        world.centerline_ne = route_to_goal(line[keep])
        world.name, world.kind, world.seed = f"{kind}-{seed}", kind, seed
        world.extras.update(
            {"cut_from": str(path), "cut_rows_cols": [int(i0), int(j0)], "route_clearance_m": route_clear_m}
        )
        return world
    return None


def make_world(kind: str, seed: int, folder: Path, maps_dir: Path, maps: Sequence[tuple[str, str]] = ()) -> World:
    given = dict(maps)
    if kind in given:
        return _real_cut(kind, seed, maps_dir, folder, given[kind])
    if kind in KINDS:
        return generate_world(kind, seed=seed)
    if kind == PGM_KIND:
        return _pgm_floor_plan(seed, folder)
    if kind in REAL_MAPS:
        return _real_cut(kind, seed, maps_dir, folder)
    raise BenchFlightError(f"unknown world kind {kind!r} (known: {', '.join(ALL_KINDS)})")


def quick_worlds() -> list[World]:
    """Two tiny worlds for CI: an L corridor and a short dead end."""
    return [
        generate_world("corridor_L", seed=4, route=["left"], width_range_m=(1.8, 2.0), segment_range_m=(5.0, 5.5)),
        generate_world("dead_end", seed=1, width_range_m=(1.6, 2.0)),
    ]


# --------------------------------------------------------------------------- flights


def _fly(job: FlightJob, world: World | None = None) -> dict[str, Any]:
    """One flight in this (worker) process; never raises for a failed flight, only records it."""
    from sim.demo import FlightOptions, fly_world

    out = Path(job.out)
    # Ctrl-C is let in only during a flight (it stops the flight's nodes, which write its report); between flights
    # the worker waits on the pool's queue, and an interrupt there broke the queue and hung the benchmark's stop
    signal.signal(signal.SIGINT, _interrupt_once)
    try:
        if _stopping:  # the stop came before this flight (the pool hands a worker its next job early): not flown
            raise KeyboardInterrupt
        world = world or make_world(job.kind, job.seed, out, Path(job.real_maps), job.maps)
        route: list[RouteChoice] = list(world.route)  # type: ignore[arg-type]
        if job.lockstep_ms is not None:
            report = _fly_lockstep(world, job, out)
        else:
            report = fly_world(world, route, out, FlightOptions(job.overrides, job.timeout_s))
    except (WorldError, BenchFlightError, OSError) as exc:
        report = {"failure": f"setup: {exc}", "mission_completed": False, "passed": False, "collisions": 0}
    except Exception as exc:  # noqa: BLE001 - one broken flight is a recorded failure, not a lost benchmark
        report = {"failure": f"error: {exc!r}", "mission_completed": False, "passed": False, "collisions": 0}
    finally:
        signal.signal(signal.SIGINT, _note_stop)
    report["name"], report["kind"], report["seed"], report["out"] = job.name, job.kind, job.seed, job.out
    return report


_stopping = False  # this worker was told to stop (Ctrl-C from run_flights or the terminal): it flies nothing more


def _interrupt_once(signum: int, frame: object) -> None:
    """Ctrl-C in a flight: KeyboardInterrupt once, the rest ignored (the terminal's and the benchmark's both come,
    and a second one would cut the flight's own cleanup short)."""
    _note_stop(signum, frame)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def _note_stop(signum: int, frame: object) -> None:
    """Ctrl-C between flights: noted, not raised (raised there, it broke the pool's queue)."""
    global _stopping
    _stopping = True


def _worker_init() -> None:
    """A flight worker notes Ctrl-C until a flight starts (`_fly`), and ignores SIGTERM: the benchmark stops its
    workers itself (`run_flights`)."""
    signal.signal(signal.SIGINT, _note_stop)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _fly_lockstep(world: World, job: FlightJob, out: Path) -> dict[str, Any]:
    from common.config import load_config
    from groundstation.evaluation.lockstep import fly
    from sim.demo import DEMO_DEFAULTS

    assert job.lockstep_ms is not None
    report = fly(world, load_config(None, [*DEMO_DEFAULTS, *job.overrides]), job.lockstep_ms * 1e-3, job.timeout_s, out)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    return report


class FlightsStopped(Exception):
    """The benchmark was stopped (Ctrl-C, SIGTERM): the reports of the flights that ended (in the jobs' order), and
    the signal's exception, for the caller to write what was flown and then exit as that signal asks."""

    def __init__(self, reports: list[dict[str, Any]], signal_exc: KeyboardInterrupt) -> None:
        super().__init__(f"stopped after {len(reports)} flights")
        self.reports, self.signal_exc = reports, signal_exc


STOP_GRACE_S = 30.0  # a stopped benchmark's flights have this long to stop their nodes and write their reports


def _busy(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        pass


def start_load(n: int, duration_s: float) -> list[Any]:
    """N processes that keep a core busy each (stopped by their PID when the benchmark ends)."""
    procs = [
        multiprocessing.get_context("spawn").Process(target=_busy, args=(time.monotonic() + duration_s,), daemon=True)
        for _ in range(n)
    ]
    for p in procs:
        p.start()
    return procs


def run_flights(
    jobs: Sequence[FlightJob],
    workers: int,
    load: int = 0,
    worlds: dict[str, World] | None = None,
    show_progress: bool = True,
) -> list[dict[str, Any]]:
    from tqdm import tqdm

    order = {j.name: i for i, j in enumerate(jobs)}

    def in_job_order(rs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return sorted(rs, key=lambda r: order[r["name"]])

    load_procs = start_load(load, 24 * 3600.0) if load else []
    reports: list[dict[str, Any]] = []
    futures: dict[Any, FlightJob] = {}  # bound before the try: a signal while the jobs are submitted reads it too
    pool = ProcessPoolExecutor(
        max_workers=max(1, workers), mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init
    )
    try:
        for j in jobs:
            futures[pool.submit(_fly, j, (worlds or {}).get(j.name))] = j
        bar = tqdm(total=len(jobs), desc="flights", unit="flight", disable=not show_progress)
        for fut in as_completed(futures):
            r = fut.result()
            reports.append(r)
            bar.set_postfix_str(f"{r['name']}: {'ok' if r.get('passed') else 'FAIL'}")
            bar.update()
        bar.close()
        pool.shutdown()
    except KeyboardInterrupt as stop:
        # Ctrl-C or SIGTERM: no new flights (the jobs a worker already holds are refused by it: `_fly`); each
        # worker's flight stops its nodes and writes its report, within STOP_GRACE_S, or its worker is killed (its
        # nodes die with it: their parent-death signal). Later signals are ignored: one that came while the pool's
        # own exit hook joined its threads left the benchmark hung
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        workers_alive = list((getattr(pool, "_processes", None) or {}).values())
        for proc in workers_alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGINT)
        pool.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in workers_alive:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        # the flights that ended, also in the grace (a flight stopped in the air ends in the signal's exception: it
        # is not one of them; a real one writes its own report in its folder)
        seen = {r["name"] for r in reports}
        for f in futures:
            if f.done() and not f.cancelled() and f.exception() is None and f.result()["name"] not in seen:
                reports.append(f.result())
        raise FlightsStopped(in_job_order(reports), stop) from None
    finally:
        for p in load_procs:
            if p.pid is not None and p.is_alive():
                os.kill(p.pid, signal.SIGTERM)
            p.join(5)
    return in_job_order(reports)


# --------------------------------------------------------------------------- report


def _median(xs: list[float]) -> float:
    return float(np.median(xs)) if xs else math.nan


def summarise(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Figures over a set of flight reports (one kind, or all)."""
    junctions = [j for r in reports for j in r.get("junctions", [])]
    lat = [r["latency_ms"] for r in reports if r.get("latency_ms")]
    ratio = [r["distance_m"] / r["route_length_m"] for r in reports if r.get("route_length_m")]
    return {
        "flights": len(reports),
        "completed": sum(bool(r.get("mission_completed")) for r in reports),
        "passed": sum(bool(r.get("passed")) for r in reports),
        "collisions": sum(int(r.get("collisions", 0)) for r in reports),
        "junctions_as_asked": sum(j["taken"] == j["asked"] for j in junctions),
        "junctions": len(junctions),
        "mean_speed_m_s": round(_median([r["mean_speed_m_s"] for r in reports if "mean_speed_m_s" in r]), 3),
        "airborne_s": round(_median([r["airborne_s"] for r in reports if "airborne_s" in r]), 1),
        "latency_p50_ms": round(_median([x["median"] for x in lat]), 1),
        "latency_p95_ms": round(_median([x["p95"] for x in lat]), 1),
        "distance_over_route": round(_median(ratio), 2),
        "min_clearance_m": round(
            min((r["min_clearance_m"] for r in reports if "min_clearance_m" in r), default=math.nan), 3
        ),
    }


def overall_speed_m_s(reports: Sequence[dict[str, Any]]) -> float:
    """Distance over airborne time, all flights together."""
    dist = sum(r.get("distance_m", 0.0) for r in reports)
    time_s = sum(r.get("airborne_s", 0.0) for r in reports)
    return round(dist / time_s, 3) if time_s > 0 else 0.0


def table(reports: Sequence[dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    kinds = list(dict.fromkeys(r["kind"] for r in reports))
    per_kind = {k: summarise([r for r in reports if r["kind"] == k]) for k in kinds}
    total = summarise(reports)
    total["mean_speed_all_m_s"] = overall_speed_m_s(reports)
    head = (
        "| kind | flights | completed | collisions | junctions as asked | mean speed (m/s, median) | airborne (s, "
        "median) | latency p50 / p95 (ms, median) | distance / route | min clearance (m) |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for name, s in [*per_kind.items(), ("**all**", total)]:
        rows.append(
            f"| {name} | {s['flights']} | {s['completed']} | {s['collisions']} | {s['junctions_as_asked']}/"
            f"{s['junctions']} | {s['mean_speed_m_s']:.2f} | {s['airborne_s']:.0f} | {s['latency_p50_ms']:.0f} / "
            f"{s['latency_p95_ms']:.0f} | {s['distance_over_route']:.2f} | {s['min_clearance_m']:.2f} |"
        )
    return head + "\n".join(rows) + "\n", {"per_kind": per_kind, "all": total}


def goals_met(summary: dict[str, Any], loaded: bool) -> dict[str, bool]:
    s = summary["all"]
    n = max(1, s["flights"])
    met = {"collisions": s["collisions"] == 0, "completed": s["completed"] / n >= (0.90 if loaded else 0.96)}
    if not loaded:
        met["junctions"] = s["junctions_as_asked"] >= GOALS["junctions"] * s["junctions"]
        met["mean_speed"] = s["mean_speed_all_m_s"] >= GOALS["mean_speed_m_s"]
    return met


def contact_sheet(reports: Sequence[dict[str, Any]], path: Path) -> None:
    """Every flight's picture in one grid, titled with its name and outcome (none without flights: a benchmark
    stopped before its first flight ended)."""
    if not reports:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pics = [(r, Path(r["out"]) / "report.png") for r in reports]
    cols = min(6, max(1, len(pics)))
    rows = math.ceil(len(pics) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (r, pic) in zip(axes.flat, pics, strict=False):
        if pic.is_file():
            ax.imshow(plt.imread(pic))
        verdict = "pass" if r.get("passed") else (r.get("failure") or "fail")[:30]
        ax.set_title(f"{r['name']}: {verdict}", fontsize=7, color="black" if r.get("passed") else "tab:red")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write_outputs(reports: Sequence[dict[str, Any]], out: Path, meta: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    md, summary = table(reports)
    met = goals_met(summary, bool(meta.get("load")))
    summary["goals_met"] = met
    lines = [
        f"# Flight benchmark: {len(reports)} flights, load {meta.get('load', 0)}, {meta.get('workers')} in parallel",
        "",
        f"Command: `{meta.get('command', '')}`",
        "",
        *(
            [f"**Stopped** (Ctrl-C or SIGTERM) after {len(reports)} of {meta.get('flights_planned')} flights.", ""]
            if meta.get("stopped")
            else []
        ),
        *(
            [
                "Flown in lockstep (one process, simulated clock), the ground station answering in "
                f"{meta['lockstep_ms']:g} ms.",
                "",
            ]
            if meta.get("lockstep_ms") is not None
            else []
        ),
        md,
        f"Mean speed over all flights (distance / airborne time): {summary['all']['mean_speed_all_m_s']:.2f} m/s. "
        f"Goals: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in met.items()),
        "",
        "Failures: "
        + (
            "; ".join(
                f"{r['name']}: {r.get('failure') or 'junction/collision'}" for r in reports if not r.get("passed")
            )
            or "none"
        ),
        "",
    ]
    text = "\n".join(lines)
    (out / "flights.md").write_text(text)
    (out / "flights.json").write_text(
        json.dumps({"meta": meta, "summary": summary, "flights": list(reports)}, indent=2)
    )
    contact_sheet(reports, out / "contact_sheet.png")
    return text, summary


def make_jobs(
    kinds: Sequence[str],
    per_kind: int,
    seed: int,
    out: Path,
    timeout_s: float,
    overrides: Sequence[str],
    real_maps: Path,
    lockstep_ms: float | None = None,
    map_files: Sequence[str] = (),
) -> list[FlightJob]:
    """The flights: `per_kind` seeds of each kind, and of each map_server map in `map_files` (kind `map_kind`)."""
    maps = tuple((map_kind(p), str(p)) for p in map_files)
    known = (*ALL_KINDS, *(k for k, _ in maps))
    bad = [k for k in kinds if k not in known]
    if bad:
        raise BenchFlightError(f"unknown world kind(s) {', '.join(bad)} (known: {', '.join(known)})")
    if len({k for k, _ in maps}) < len(maps):
        raise BenchFlightError(f"--map: two maps with the same name ({', '.join(k for k, _ in maps)})")
    kinds = [*kinds, *(k for k, _ in maps if k not in kinds)]
    return [
        FlightJob(
            f"{k}-{s}", k, s, str(out / f"{k}-{s}"), timeout_s, tuple(overrides), str(real_maps), lockstep_ms, maps
        )
        for k in kinds
        for s in range(seed, seed + per_kind)
    ]
