"""The paper's planner benchmark: forkpath (TPNet + TSNet) against TPNet + RRT*, RRT*, Informed-RRT*, BIT*.

On the same scenes and the same goal points, in one run on one machine:
- time to produce 4 trajectories per scene (median, p95). Sampling planners pay for goal detection
  (`groundstation.datagen.goals.detect_goals`, the paper counts it) plus one plan per goal in the paper's
  T-PL mode: stop at the first solution whose length is within a loose threshold
  (`tpl_cost_factor` x the grid-geodesic length to that goal), capped at `tpl_time_limit_s`.
  forkpath's time is one `Planner.propose` call (TPNet + TSNet for the k trajectories in one batch);
  TPNet + RRT* is TPNet, then per proposal: its goal (the geodesically farthest high-probability
  cell) and RRT* restricted to the proposal's cells;
- path length to each goal (the scene's first `n_goals` goals): OMPL planners in T-PL mode and with
  the PL budgets (`budgets_s`, the paper's 2 s and 5 s); forkpath and TPNet + RRT*: the trajectory
  whose end is nearest the goal. Means are over the goals every method reached with a path; the
  share of collision-free paths is checked against the occupied cells inflated by the drone radius.
  forkpath's trajectory ends near a goal, not at it (within `evaluate.COVERAGE_M` where it reaches it), so
  its length to the goal compares paths to two ends. Like for like: where it reaches a goal, Informed-RRT*
  with the largest PL budget (and the grid geodesic) also plan to forkpath's own end (`own_end_methods`);
- scaling: time per scene against k = 1..max_k. OMPL planners plan k goals (the scene's goals in
  turn, repeated when the scene has fewer); forkpath runs a TPNet with k heads (random-initialised
  heads where no checkpoint has k heads: same cost, meaningless output, timing only).

Timing rules: forkpath and the per-proposal preparation run in this process with the OMPL workers
idle, on `torch_threads` threads (default 1: one core, like each OMPL worker); OMPL runs in worker
processes (its solve() holds the GIL), each plan timed inside its worker. Every planner plans in
the same space: free space at least the drone radius from occupied cells and clear of unknown
(`labellers.scene_traversable`), plus the drone's own neighbourhood; goals are snapped into it.
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import importlib.metadata
import math
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.grid_geometry import collides
from common.messages import GridChannel
from common.processes import pool_worker_ignores_ctrl_c, stop_pool
from groundstation.datagen import goals as goals_mod
from groundstation.datagen import ompl_planners
from groundstation.flight import geodesic as geo

FloatArray = NDArray[np.float64]
BoolGrid = NDArray[np.bool_]

OMPL_METHODS = ("rrtstar", "informed", "bitstar")
LABELS = {
    "forkpath": "forkpath (TPNet + TSNet)",
    "tpnet_rrtstar": "TPNet + RRT*",
    "rrtstar": "RRT*",
    "informed": "Informed-RRT*",
    "bitstar": "BIT*",
    "geodesic": "grid geodesic (optimum, reference)",
}
TIME_METHODS = ("forkpath", "tpnet_rrtstar", *OMPL_METHODS)
SOURCES = ("synthetic", "real")
PROPOSAL_THRESHOLD = 0.5  # a cell belongs to a proposal above this traversable probability
GOAL_SNAP_CELLS = 6.0  # detected goals this close to the planning space are moved into it
OWN_END_PLANNER = "informed"  # plans to forkpath's own ends, with the largest PL budget


def own_end_methods(budgets_s: Sequence[float]) -> tuple[str, str]:
    """The path records of the plans to forkpath's own end: the reference planner's, the grid geodesic's."""
    return f"{OWN_END_PLANNER}/PL {max(budgets_s):g} s, forkpath's end", "geodesic/forkpath's end"


class BenchError(ValueError):
    """Bad benchmark options or inputs (no scenes, unusable weights)."""


@dataclass(frozen=True)
class BenchOptions:
    synthetic_scenes: int = 12
    real_scenes: int = 8
    workers: int = 2
    budgets_s: tuple[float, ...] = (2.0, 5.0)  # PL mode: fixed planning time per goal
    tpl_time_limit_s: float = 2.0  # T-PL mode: cap on the search for a first good-enough solution
    tpl_cost_factor: float = 2.0  # T-PL loose threshold, x the grid-geodesic length to the goal
    max_k: int = 8
    n_goals: int = 4  # trajectories per scene in the time and length tables (the paper's 4)
    repeats: int = 3  # forkpath / detection timings: median of this many calls
    torch_threads: int = 1
    drone_radius_m: float = 0.2
    seed: int = 0

    def check(self) -> None:
        if self.synthetic_scenes < 0 or self.real_scenes < 0 or self.synthetic_scenes + self.real_scenes < 1:
            raise BenchError("scenes: need at least one synthetic or real scene")
        if self.workers < 1 or self.max_k < 1 or self.n_goals < 1 or self.repeats < 1 or self.torch_threads < 1:
            raise BenchError("workers, max_k, n_goals, repeats and torch_threads must be >= 1")
        if self.max_k < self.n_goals:
            raise BenchError(f"max_k ({self.max_k}) must be >= n_goals ({self.n_goals})")
        times = (*self.budgets_s, self.tpl_time_limit_s)
        if not self.budgets_s or not all(t > 0 and math.isfinite(t) for t in times):
            raise BenchError("budgets_s and tpl_time_limit_s must be positive")
        if not self.tpl_cost_factor >= 1.0:
            raise BenchError(f"tpl_cost_factor must be >= 1, got {self.tpl_cost_factor}")


# --------------------------------------------------------------------------- scenes


@dataclass
class BenchScene:
    """One benchmark problem. grid (4, H, W); goals (G, 2) (row, col) inside `space`, 1 <= G."""

    name: str
    source: str  # "synthetic" | "real"
    grid: NDArray[np.uint8]
    start_rc: tuple[float, float]
    goals: FloatArray
    space: BoolGrid  # where every planner may be
    geodesic: list[FloatArray]  # grid-optimal path to each goal (reference and T-PL threshold)
    detect_s: float  # goal detection time (median of repeats)
    clearance_cells: FloatArray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))


def _median_time(repeats: int, fn: Callable[..., Any], *args: Any) -> tuple[float, Any]:
    """Median wall time of `repeats` calls fn(*args), and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def prepare_scene(
    grid: NDArray[np.uint8], name: str, source: str, opts: BenchOptions, resolution_m: float
) -> BenchScene | None:
    """Detect (and time) the goals, build the planning space, snap goals into it; None if no goal is reachable."""
    g = geo.check_grid(grid)
    _, h, w = g.shape
    start = (h / 2.0, w / 2.0)
    detect_s, detected = _median_time(opts.repeats, goals_mod.detect_goals, g, start)
    radius_cells = opts.drone_radius_m / resolution_m
    space = geo.scene_traversable(g, start, radius_cells)
    dist, _ = geo.geodesic_field(space, start)
    reach = np.isfinite(dist)
    if not reach.any() or len(detected) == 0:
        return None
    snap = snapper(reach)  # a detected goal may sit closer to a wall than the radius
    goals: list[FloatArray] = []
    for goal in detected:
        snapped = snap(np.asarray(goal, float))
        if snapped is not None and all(np.linalg.norm(snapped - q) > 1.0 for q in goals):
            goals.append(snapped)
    if not goals:
        return None
    goal_arr = np.array(goals)
    geodesic = geo.geodesic_paths(space, start, goal_arr)
    keep = [(i, p) for i, p in enumerate(geodesic) if p is not None and geo.path_length(p) > 1.0]
    if not keep:
        return None
    clearance = ndimage.distance_transform_edt(g[GridChannel.OCCUPIED] == 0)
    return BenchScene(
        name, source, g, start, goal_arr[[i for i, _ in keep]], space, [p for _, p in keep], detect_s, clearance
    )


def snapper(reach: BoolGrid) -> Callable[[FloatArray], FloatArray | None]:
    """A function moving a point (row, col) into `reach` (H, W): unchanged where its cell is reachable, else to the
    nearest reachable cell's centre; None off the grid or farther than GOAL_SNAP_CELLS. The goals are moved so, and
    forkpath's ends before the plans to them."""
    far, (near_r, near_c) = ndimage.distance_transform_edt(~reach, return_indices=True)

    def snap(point: FloatArray) -> FloatArray | None:
        r, c = int(point[0]), int(point[1])
        if not (0 <= r < reach.shape[0] and 0 <= c < reach.shape[1]) or far[r, c] > GOAL_SNAP_CELLS:
            return None
        return (
            np.asarray(point, dtype=np.float64)
            if far[r, c] == 0
            else np.array([near_r[r, c] + 0.5, near_c[r, c] + 0.5])
        )

    return snap


def space_snapper(scene: BenchScene) -> Callable[[FloatArray], FloatArray | None]:
    """`snapper` into the part of a scene's planning space the drone reaches."""
    dist, _ = geo.geodesic_field(scene.space, scene.start_rc)
    return snapper(np.isfinite(dist))


def _spread(n_available: int, n: int) -> list[int]:
    """Up to n indices spread evenly over range(n_available)."""
    if n <= 0 or n_available <= 0:
        return []
    return sorted({int(i) for i in np.linspace(0, n_available - 1, min(n, n_available)).round()})


def dataset_grids(root: str | Path, split: str = "test") -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """All grids (N, 4, H, W) and world ids (N,) of one split of a `forkpath datagen` dataset."""
    from groundstation.datagen.dataset import ShardDataset, read_shard

    shards = [read_shard(p) for p in ShardDataset(root, split).shards]
    if not shards:
        return np.zeros((0, 4, 0, 0), np.uint8), np.zeros(0, np.int64)
    return np.concatenate([s["grids"] for s in shards]), np.concatenate([s["world_id"] for s in shards])


def generated_grids(source: str, n: int, seed: int, rows: int, cols: int, resolution_m: float) -> NDArray[np.uint8]:
    """Scene grids flown afresh: held-out sim worlds (seeds no dataset uses) or the real maps' test regions."""
    from common.frames import GridSpec
    from groundstation.datagen import generate as datagen
    from groundstation.datagen import scenes as sc

    params = sc.SceneParams(spec=GridSpec(rows, cols, resolution_m))
    out: list[NDArray[np.uint8]] = []
    worlds: list[tuple[str, Any, tuple[int, int] | None]]
    if source == "real":
        worlds = [(name, sc.pgm_world(name), (datagen.PGM_TEST_REGION, sc.PGM_REGIONS)) for name in sc.PGM_MAPS]
    else:
        worlds = [(kind, sc.sim_world(kind, 900_000 + seed * 101 + i), None) for i, kind in enumerate(sc.SIM_KINDS)]
    per_world = -(-n // len(worlds))
    for i, (_, world, region) in enumerate(worlds):
        rng = np.random.default_rng([seed, 77, i])
        # take every 3rd scene of a flight: neighbours 0.5 m apart look alike
        flown = list(sc.flight_scenes(world, i, rng, 3 * per_world, params, start_region=region))
        out += [s.grid for s in flown[::3]]
    return np.array(out[:n], dtype=np.uint8).reshape(-1, 4, rows, cols)


def load_scenes(
    opts: BenchOptions,
    data: str | Path | None,
    rows: int,
    cols: int,
    resolution_m: float,
    log: Callable[[str], None] = print,
) -> list[BenchScene]:
    """Synthetic test-split scenes and real-map scenes with at least one reachable goal.

    With `data` (a datagen dataset), its test split gives both (sim worlds, and real-map regions by
    world id); otherwise scenes are flown afresh on held-out sim worlds and the real maps' test regions.
    """
    from groundstation.evaluation.evaluate import REAL_WORLD_ID_MIN

    pools: dict[str, NDArray[np.uint8]] = {}
    if data is not None:
        grids, world_id = dataset_grids(data)
        if grids.size and grids.shape[2:] != (rows, cols):
            raise BenchError(f"dataset {data}: grids are {grids.shape[2:]}, the model wants {(rows, cols)}")
        pools["synthetic"], pools["real"] = grids[world_id < REAL_WORLD_ID_MIN], grids[world_id >= REAL_WORLD_ID_MIN]
    wanted = {"synthetic": opts.synthetic_scenes, "real": opts.real_scenes}
    scenes: list[BenchScene] = []
    for source in SOURCES:
        n = wanted[source]
        if n == 0:
            continue
        pool = pools.get(source)
        origin = f"{data} test split"
        if pool is None or len(pool) == 0:
            pool = generated_grids(source, 2 * n, opts.seed, rows, cols, resolution_m)
            origin = "held-out sim worlds" if source == "synthetic" else "real maps' test regions"
        picked: list[BenchScene] = []
        first = _spread(len(pool), n)
        rest = sorted(set(range(len(pool))) - set(first))
        for i in first + rest:  # evenly spread, then fill up where a pick had no reachable goal
            if len(picked) >= n:
                break
            scene = prepare_scene(pool[i], f"{source}-{i:04d}", source, opts, resolution_m)
            if scene is not None:
                picked.append(scene)
        log(f"{source}: {len(picked)} scenes from {origin} ({len(pool)} available)")
        scenes += picked
    if not scenes:
        raise BenchError("no scene with a reachable goal")
    return scenes


# --------------------------------------------------------------------------- forkpath


def planner_with_k(base: Any, k: int) -> tuple[Any, bool]:
    """A `Planner` like `base` whose TPNet has k heads, and whether its weights are trained.

    k == base.k: `base` itself. Otherwise a TPNet built from base's config with k heads and prepared
    as the Planner prepares its own (batch norm folded), every weight but the k-sized heads copied
    from base (the heads stay random): the right cost, for timing only.
    """
    import torch

    from groundstation.flight import planner as inference
    from groundstation.models.tpnet import TPNet

    if k == base.k:
        return base, True
    torch.manual_seed(k)  # the same random heads every run: their exports are cached once
    model: Any = TPNet(dataclasses.replace(base.tpnet.cfg, k=k)).eval()
    fold = getattr(inference, "fuse_batchnorm", None)
    if fold is not None:
        model = fold(model)
    own, theirs = model.state_dict(), base.tpnet.state_dict()
    if set(own) != set(theirs):
        raise BenchError("cannot rebuild the loaded TPNet with other k: its layers differ from a fresh TPNet's")
    model.load_state_dict({n: t for n, t in theirs.items() if own[n].shape == t.shape}, strict=False)
    if hasattr(base, "with_tpnet"):  # the same backend as base (exports of the rebuilt TPNet: the user's cache)
        return base.with_tpnet(model), False
    other = copy.copy(base)
    other.tpnet, other.k = model.to(base.device), k
    return other, False


def tpnet_only(planner: Any, grids: NDArray[np.uint8]) -> NDArray[np.float32]:
    """TPNet alone (the first half of `Planner.propose`): proposals (N, k, H, W) traversable probability."""
    import torch

    from groundstation.models.tpnet import traversable_probability

    if hasattr(planner, "backend"):  # in the planner's runtime
        from scipy.special import expit

        logits = planner.backend.tpnet(planner.check_grids(grids).astype(np.float32))["logits"]
        return expit(logits[:, :, 1] - logits[:, :, 0]).astype(np.float32)
    with torch.inference_mode():
        x = torch.from_numpy(planner.check_grids(grids)).to(planner.device).float()
        return traversable_probability(planner.tpnet(x, ends=False)["logits"]).cpu().numpy()


def proposal_problem(prob: NDArray[np.floating], scene: BenchScene) -> tuple[BoolGrid, FloatArray, float] | None:
    """RRT* inside one proposal: its cells (in the planning space), the goal (the geodesically
    farthest proposal cell from the drone) and the geodesic length to it; None if it leads nowhere."""
    region = (np.asarray(prob) >= PROPOSAL_THRESHOLD) & scene.space
    r, c = int(scene.start_rc[0]), int(scene.start_rc[1])
    region[r, c] = True
    dist, _ = geo.geodesic_field(region, scene.start_rc)
    if not np.isfinite(dist).any():
        return None
    flat = int(np.argmax(np.where(np.isfinite(dist), dist, -1.0)))
    length = float(dist.reshape(-1)[flat])
    if length < 2.0:
        return None
    goal = np.array([flat // region.shape[1] + 0.5, flat % region.shape[1] + 0.5])
    return region, goal, length


# --------------------------------------------------------------------------- OMPL in workers


def timed_plan(req: ompl_planners.PlanRequest) -> tuple[FloatArray | None, float]:
    """One OMPL plan (in a worker process) and its wall time, measured where it runs."""
    t0 = time.perf_counter()
    path = ompl_planners.plan(
        req.grid_free, req.start_rc, req.goal_rc, req.planner, req.time_limit_s, req.cost_threshold, req.seed
    )
    return path, time.perf_counter() - t0


def run_plans(
    pool: concurrent.futures.Executor,
    requests: Sequence[ompl_planners.PlanRequest],
    progress: Callable[[int], None] | None = None,
) -> list[tuple[FloatArray | None, float]]:
    """All requests in the pool, results in request order; progress(n_done) after each."""
    futures = [pool.submit(timed_plan, r) for r in requests]
    for n, _ in enumerate(concurrent.futures.as_completed(futures), start=1):
        if progress:
            progress(n)
    return [f.result() for f in futures]


# --------------------------------------------------------------------------- the run


@dataclass
class PathRecord:
    """The path one method gives for one goal of one scene (lengths in metres; None: no path)."""

    scene: str
    source: str
    goal: int
    method: str
    length_m: float | None
    collision_free: bool | None
    end_error_m: float | None


def _nearest_end(paths: Iterable[FloatArray | None], goal: FloatArray) -> FloatArray | None:
    best, best_d = None, math.inf
    for p in paths:
        if p is not None and len(p):
            d = float(np.linalg.norm(np.asarray(p[-1], float) - goal))
            if d < best_d:
                best, best_d = p, d
    return best


def _record(
    scene: BenchScene, j: int, method: str, path: FloatArray | None, res_m: float, radius_cells: float
) -> PathRecord:
    if path is None:
        return PathRecord(scene.name, scene.source, j, method, None, None, None)
    p = np.asarray(path, dtype=np.float64)
    return PathRecord(
        scene.name,
        scene.source,
        j,
        method,
        geo.path_length(p) * res_m,
        not collides(p, scene.clearance_cells, radius_cells),
        float(np.linalg.norm(p[-1] - scene.goals[j])) * res_m,
    )


@dataclass
class ForkpathTimes:
    """Phase A's results, per scene: forkpath's and TPNet's times for each k, the shipped model's k0
    trajectories, and the RRT* problem inside each of its proposals (with the time to set it up)."""

    fork_s: dict[int, list[float]]
    tpnet_s: dict[int, list[float]]
    wps4: list[FloatArray]
    problems: list[list[tuple[BoolGrid, FloatArray, float] | None]]
    prep_s: list[list[float]]


@dataclass
class OmplResults:
    """Phase B's plans, unpacked per scene: T-PL (path, time) per method and k, the in-proposal RRT* paths
    and times, and the PL paths per (method, budget)."""

    tpl: dict[str, list[list[tuple[FloatArray | None, float]]]]
    prop_paths: list[list[FloatArray | None]]
    prop_time: list[list[float]]
    pl: dict[tuple[str, float], list[list[FloatArray | None]]]
    own_end: list[list[FloatArray | None]]  # per scene and goal: the reference planner to forkpath's end (or None)


def _time_forkpath(
    models: dict[int, tuple[Any, Any]],
    ks: list[int],
    k0: int,
    scenes: Sequence[BenchScene],
    opts: BenchOptions,
    show_progress: bool,
) -> ForkpathTimes:
    """Phase A, this process, workers idle: forkpath, TPNet alone, and the proposals' RRT* problems."""
    from tqdm import tqdm

    out = ForkpathTimes({k: [] for k in ks}, {k: [] for k in ks}, [], [], [])
    warm = scenes[0].grid[None]
    for k in ks:  # first calls allocate; keep them out of the figures
        models[k][0].propose(warm)
        tpnet_only(models[k][0], warm)
    for scene in tqdm(scenes, desc="forkpath", disable=not show_progress):
        batch = scene.grid[None]
        calls: dict[int, list[float]] = {k: [] for k in ks}
        tp_calls: dict[int, list[float]] = {k: [] for k in ks}
        for _ in range(opts.repeats):  # k round-robin inside each repeat: load changes hit every k alike
            for k in ks:
                t, res = _median_time(1, models[k][0].propose, batch)
                calls[k].append(t)
                if k == k0 and len(calls[k]) == 1:
                    out.wps4.append(res[0][0].astype(np.float64))
                t, prob = _median_time(1, tpnet_only, models[k][0], batch)
                tp_calls[k].append(t)
                if k == k0 and len(tp_calls[k]) == 1:
                    probs = prob
        for k in ks:
            out.fork_s[k].append(float(np.median(calls[k])))
            out.tpnet_s[k].append(float(np.median(tp_calls[k])))
        scene_problems: list[tuple[BoolGrid, FloatArray, float] | None] = []
        scene_prep: list[float] = []
        for i in range(k0):
            t0 = time.perf_counter()
            scene_problems.append(proposal_problem(probs[0, i], scene))
            scene_prep.append(time.perf_counter() - t0)
        out.problems.append(scene_problems)
        out.prep_s.append(scene_prep)
    return out


def own_ends(
    scenes: Sequence[BenchScene], fork: ForkpathTimes, opts: BenchOptions, res_m: float
) -> list[list[FloatArray | None]]:
    """Per scene and goal (the first n_goals): the end of forkpath's trajectory nearest the goal, moved into the
    planning space, where that trajectory reaches the goal (ends within COVERAGE_M of it); else None."""
    from groundstation.evaluation.evaluate import COVERAGE_M

    out: list[list[FloatArray | None]] = []
    for s, scene in enumerate(scenes):
        snap = space_snapper(scene)
        ends: list[FloatArray | None] = []
        for j in range(min(opts.n_goals, len(scene.goals))):
            path = _nearest_end(list(fork.wps4[s]), scene.goals[j])
            end = None if path is None else np.asarray(path[-1], np.float64)
            reached = end is not None and float(np.linalg.norm(end - scene.goals[j])) * res_m <= COVERAGE_M
            ends.append(snap(end) if end is not None and reached else None)
        out.append(ends)
    return out


def _ompl_requests(
    scenes: Sequence[BenchScene],
    fork: ForkpathTimes,
    ks: list[int],
    opts: BenchOptions,
    ends: Sequence[Sequence[FloatArray | None]],
) -> tuple[
    list[ompl_planners.PlanRequest],
    list[ompl_planners.PlanRequest],
    list[ompl_planners.PlanRequest],
    list[ompl_planners.PlanRequest],
]:
    """Phase B's plans: T-PL (k goals per scene, cycled), RRT* inside proposals, PL, then the reference planner
    to forkpath's own ends (`ends`, from `own_ends`)."""
    tpl_reqs: list[ompl_planners.PlanRequest] = []
    prop_reqs: list[ompl_planners.PlanRequest] = []
    pl_reqs: list[ompl_planners.PlanRequest] = []
    end_reqs: list[ompl_planners.PlanRequest] = []
    seed = opts.seed * 1_000_003
    for s, scene in enumerate(scenes):
        for m in OMPL_METHODS:
            for i in range(len(ks)):
                j = i % len(scene.goals)
                tpl_reqs.append(
                    ompl_planners.PlanRequest(
                        scene.space,
                        scene.start_rc,
                        tuple(scene.goals[j]),
                        m,
                        opts.tpl_time_limit_s,
                        opts.tpl_cost_factor * geo.path_length(scene.geodesic[j]),
                        seed + len(tpl_reqs),
                    )
                )
        for i, prob_problem in enumerate(fork.problems[s]):
            if prob_problem is not None:
                region, goal, length = prob_problem
                prop_reqs.append(
                    ompl_planners.PlanRequest(
                        region,
                        scene.start_rc,
                        (float(goal[0]), float(goal[1])),
                        "rrtstar",
                        opts.tpl_time_limit_s,
                        opts.tpl_cost_factor * length,
                        seed + 7 + i,
                    )
                )
        for b in opts.budgets_s:
            for m in OMPL_METHODS:
                for j in range(min(opts.n_goals, len(scene.goals))):
                    pl_reqs.append(
                        ompl_planners.PlanRequest(
                            scene.space, scene.start_rc, tuple(scene.goals[j]), m, b, None, seed + 11 + j
                        )
                    )
        for j, end in enumerate(ends[s]):
            if end is not None:
                end_reqs.append(
                    ompl_planners.PlanRequest(
                        scene.space,
                        scene.start_rc,
                        (float(end[0]), float(end[1])),
                        OWN_END_PLANNER,
                        max(opts.budgets_s),
                        None,
                        seed + 11 + j,
                    )
                )
    return tpl_reqs, prop_reqs, pl_reqs, end_reqs


def _run_ompl(
    scenes: Sequence[BenchScene],
    fork: ForkpathTimes,
    ks: list[int],
    opts: BenchOptions,
    ends: Sequence[Sequence[FloatArray | None]],
    log: Callable[[str], None],
    show_progress: bool,
) -> OmplResults:
    """Phase B on OMPL worker processes, one batch at a time, unpacked in request order."""
    from tqdm import tqdm

    tpl_reqs, prop_reqs, pl_reqs, end_reqs = _ompl_requests(scenes, fork, ks, opts, ends)
    pl_wall = sum(r.time_limit_s for r in (*pl_reqs, *end_reqs)) / opts.workers
    log(
        f"OMPL: {len(tpl_reqs)} T-PL + {len(prop_reqs)} in-proposal plans, then {len(pl_reqs)} PL plans and "
        f"{len(end_reqs)} to forkpath's ends (about {pl_wall / 60:.1f} min on {opts.workers} workers)"
    )
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=opts.workers, initializer=pool_worker_ignores_ctrl_c
    ) as pool:
        total = len(tpl_reqs) + len(prop_reqs) + len(pl_reqs) + len(end_reqs)
        bar = tqdm(total=total, desc="OMPL", disable=not show_progress)

        def tick(_: int) -> None:
            bar.update(1)

        try:
            # one batch at a time, so that short T-PL plans never share the cores with PL runs
            tpl_out = run_plans(pool, tpl_reqs, tick)
            prop_out = run_plans(pool, prop_reqs, tick)
            pl_out = run_plans(pool, pl_reqs, tick)
            end_out = run_plans(pool, end_reqs, tick)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the workers go now, not after their plans
            stop_pool(pool)
            raise
        bar.close()

    tpl: dict[str, list[list[tuple[FloatArray | None, float]]]] = {m: [] for m in OMPL_METHODS}
    it = iter(tpl_out)
    for _scene in scenes:
        for m in OMPL_METHODS:
            tpl[m].append([next(it) for _ in range(len(ks))])
    prop_it = iter(prop_out)
    prop_paths: list[list[FloatArray | None]] = []
    prop_time: list[list[float]] = []
    for s in range(len(scenes)):
        paths_s, time_s = [], []
        for i, prob_problem in enumerate(fork.problems[s]):
            path, t = next(prop_it) if prob_problem is not None else (None, 0.0)
            paths_s.append(path)
            time_s.append(fork.prep_s[s][i] + t)
        prop_paths.append(paths_s)
        prop_time.append(time_s)
    pl: dict[tuple[str, float], list[list[FloatArray | None]]] = {}
    pl_it = iter(pl_out)
    for scene in scenes:
        for b in opts.budgets_s:
            for m in OMPL_METHODS:
                pl.setdefault((m, b), []).append([next(pl_it)[0] for _ in range(min(opts.n_goals, len(scene.goals)))])
    end_it = iter(end_out)
    own_end = [[None if end is None else next(end_it)[0] for end in scene_ends] for scene_ends in ends]
    return OmplResults(tpl, prop_paths, prop_time, pl, own_end)


def _scaling(
    scenes: Sequence[BenchScene], fork: ForkpathTimes, ompl: OmplResults, ks: list[int], k0: int
) -> dict[str, dict[int, list[float]]]:
    """Time per scene for k trajectories, per method."""
    scaling: dict[str, dict[int, list[float]]] = {m: {k: [] for k in ks} for m in TIME_METHODS}
    for s, scene in enumerate(scenes):
        for k in ks:
            scaling["forkpath"][k].append(fork.fork_s[k][s])
            scaling["tpnet_rrtstar"][k].append(fork.tpnet_s[k][s] + sum(ompl.prop_time[s][i % k0] for i in range(k)))
            for m in OMPL_METHODS:
                scaling[m][k].append(scene.detect_s + sum(t for _, t in ompl.tpl[m][s][:k]))
    return scaling


def _path_records(
    scenes: Sequence[BenchScene],
    fork: ForkpathTimes,
    ompl: OmplResults,
    opts: BenchOptions,
    ends: Sequence[Sequence[FloatArray | None]],
    res_m: float,
    radius_cells: float,
) -> list[PathRecord]:
    """Every method's path to each of the first n_goals goals of each scene, and where forkpath reached a goal, the
    reference planner's and the grid geodesic's to forkpath's own end (their end error: from that goal)."""
    records: list[PathRecord] = []
    for s, scene in enumerate(scenes):
        for j in range(min(opts.n_goals, len(scene.goals))):
            goal = scene.goals[j]
            records.append(_record(scene, j, "forkpath", _nearest_end(list(fork.wps4[s]), goal), res_m, radius_cells))
            records.append(
                _record(scene, j, "tpnet_rrtstar", _nearest_end(ompl.prop_paths[s], goal), res_m, radius_cells)
            )
            records.append(_record(scene, j, "geodesic", scene.geodesic[j], res_m, radius_cells))
            for m in OMPL_METHODS:
                records.append(_record(scene, j, f"{m}/T-PL", ompl.tpl[m][s][j][0], res_m, radius_cells))
                for b in opts.budgets_s:
                    records.append(_record(scene, j, f"{m}/PL {b:g} s", ompl.pl[(m, b)][s][j], res_m, radius_cells))
            end = ends[s][j]
            if end is not None:  # forkpath reached this goal: the same planning to its own end
                planned, exact = own_end_methods(opts.budgets_s)
                optimum = geo.geodesic_paths(scene.space, scene.start_rc, end[None])[0]
                records.append(_record(scene, j, planned, ompl.own_end[s][j], res_m, radius_cells))
                records.append(_record(scene, j, exact, optimum, res_m, radius_cells))
    return records


def run_benchmark(
    planner: Any,
    scenes: Sequence[BenchScene],
    opts: BenchOptions,
    log: Callable[[str], None] = print,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Every figure of the benchmark as plain data (see the module doc); `bench_report` renders it."""
    import torch

    opts.check()
    torch.set_num_threads(opts.torch_threads)
    res_m, radius_cells = planner.resolution_m, opts.drone_radius_m / planner.resolution_m
    k0 = planner.k
    ks = list(range(1, max(opts.max_k, k0) + 1))  # k0 included: its trajectories give the path lengths
    models = {k: planner_with_k(planner, k) for k in ks}
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    load_start = os.getloadavg()
    weights_files = weights_digest(planner.source)  # now: a file replaced during the run must not be credited
    fork = _time_forkpath(models, ks, k0, scenes, opts, show_progress)
    ends = own_ends(scenes, fork, opts, res_m)
    ompl = _run_ompl(scenes, fork, ks, opts, ends, log, show_progress)
    scaling = _scaling(scenes, fork, ompl, ks, k0)
    records = _path_records(scenes, fork, ompl, opts, ends, res_m, radius_cells)
    return {
        "options": dataclasses.asdict(opts),
        "machine": machine_info(),
        "started": started,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        "planner": {
            **planner.describe(),
            "trained_heads_for_k": {k: models[k][1] for k in ks},
            "weights_files": weights_files,
        },
        "scenes": [
            {"name": s.name, "source": s.source, "goals": len(s.goals), "detect_ms": s.detect_s * 1e3} for s in scenes
        ],
        "scaling_s": {m: {str(k): v for k, v in per_k.items()} for m, per_k in scaling.items()},
        "parts_s": {
            "detect": [s.detect_s for s in scenes],
            "tpnet_k": {str(k): v for k, v in fork.tpnet_s.items()},
            "proposal_prep": fork.prep_s,
            "tpl_plan": {m: [[t for _, t in s] for s in ompl.tpl[m]] for m in OMPL_METHODS},
        },
        "tpl_solution_rate": {
            m: float(np.mean([p is not None for s in ompl.tpl[m] for p, _ in s])) for m in OMPL_METHODS
        },
        "paths": [dataclasses.asdict(r) for r in records],
    }


def weights_digest(source: str) -> dict[str, str]:
    """sha256 (first 16 hex digits) and modification time of the checkpoint files a Planner loaded."""
    import hashlib

    out: dict[str, str] = {}
    for part in source.split(" + "):
        path = Path(part)
        files = sorted(path.glob("*.pt")) if path.is_dir() else [path] if path.is_file() else []
        for f in files:
            digest = hashlib.sha256(f.read_bytes()).hexdigest()[:16]
            out[str(f)] = f"{digest} {time.strftime('%Y-%m-%dT%H:%M:%S', time.localtime(f.stat().st_mtime))}"
    return out


def machine_info() -> dict[str, Any]:
    import torch

    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        ompl_version = importlib.metadata.version("ompl")
    except importlib.metadata.PackageNotFoundError:
        ompl_version = "unknown"
    return {
        "cpus": os.cpu_count(),
        "cpu_model": model,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "ompl": ompl_version,
        "torch_threads": torch.get_num_threads(),
    }
