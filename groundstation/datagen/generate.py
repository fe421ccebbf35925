"""`forkpath datagen`: training scenes with ground-truth paths, sharded, resumable, local or on Dask.

Work is cut into shards; a shard is one world (a seeded sim world, or one region of a real floor
plan) and is fully determined by (config, shard index), so shards can run anywhere, in any order,
and give the same bytes: a local process pool and a Dask cluster produce identical datasets.
Splits are by world: every world belongs to exactly one of train / val / test.

Per sample: fly, take the ego window (`groundstation.datagen.scenes`), detect the goals
(`groundstation.datagen.goals`), label each goal (`groundstation.datagen.labellers`: geodesic or OMPL RRT*), and
build the targets (4-connected mask, T smoothed waypoints). Goals whose path or targets would leave
free space are dropped (counted); scenes without goals (dead ends) are skipped while others remain.

    forkpath datagen --out data/train --scenes 3000 --seed 0 --workers 2
    forkpath datagen --out data/train --scenes 3000 --scheduler tcp://10.0.0.5:8786
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common.cli import signals_deferred
from common.config import DatagenConfig, MapConfig
from common.processes import pool_worker_ignores_ctrl_c, stop_pool
from groundstation.datagen import dataset as ds
from groundstation.datagen import goals as goals_mod
from groundstation.datagen import labellers as lab
from groundstation.datagen import scenes as sc
from groundstation.flight import geodesic as geo

log = logging.getLogger(__name__)

LABELLERS = ("geodesic", "rrtstar")
SOURCES = ("sim", "pgm", "mixed")
SENSORS = ("camera", "visibility")
PGM_TEST_REGION, PGM_VAL_REGION = 8, 0  # of the PGM_REGIONS x PGM_REGIONS regions of each real map


_DG, _MAP = DatagenConfig(), MapConfig()  # the defaults live once, in common.config


@dataclass(frozen=True)
class DatagenJobConfig:
    """Everything that determines the samples (it goes into the manifest; resuming requires it equal)."""

    n_scenes: int
    seed: int = _DG.seed
    labeller: str = _DG.labeller
    source: str = _DG.source
    pgm_every: int = _DG.pgm_every
    sensor: str = _DG.sensor
    fov_deg: float = _DG.fov_deg
    shard_size: int = _DG.shard_size
    g_max: int = _DG.g_max
    n_waypoints: int = _DG.n_waypoints
    clearance_cells: float = _DG.clearance_cells
    scene_spacing_m: float = _DG.scene_spacing_m
    warmup_m: float = _DG.warmup_m
    rrt_planner: str = _DG.rrt_planner
    rrt_time_s: float = _DG.rrt_time_s
    rows: int = _MAP.rows
    cols: int = _MAP.cols
    resolution_m: float = _MAP.resolution_m
    flight_height_m: float = _MAP.flight_height_m
    max_range_m: float = _MAP.max_range_m

    def check(self) -> None:
        if self.n_scenes < 1:
            raise ds.DatasetError(f"scenes: must be >= 1, got {self.n_scenes}")
        if self.shard_size < 1 or self.g_max < 1 or self.n_waypoints < 2:
            raise ds.DatasetError("shard_size and g_max must be >= 1, n_waypoints >= 2")
        for name, value, allowed in (
            ("labeller", self.labeller, LABELLERS),
            ("source", self.source, SOURCES),
            ("sensor", self.sensor, SENSORS),
        ):
            if value not in allowed:
                raise ds.DatasetError(f"{name}: {value!r} is not one of {', '.join(allowed)}")
        if self.pgm_every < 1:
            raise ds.DatasetError(f"pgm_every: must be >= 1, got {self.pgm_every}")

    def scene_params(self) -> sc.SceneParams:
        from common.frames import GridSpec

        return sc.SceneParams(
            spec=GridSpec(self.rows, self.cols, self.resolution_m),
            flight_height_m=self.flight_height_m,
            sensor=self.sensor,
            fov_rad=math.radians(self.fov_deg),
            max_range_m=self.max_range_m,
            scene_spacing_m=self.scene_spacing_m,
            warmup_m=self.warmup_m,
        )


@dataclass(frozen=True)
class ShardJob:
    index: int
    split: str
    n: int
    source: str  # "sim" or "pgm"
    world: str  # sim kind or real-map name
    world_seed: int
    world_id: int
    region: int  # PGM region index, -1 for sim worlds


def plan_jobs(cfg: DatagenJobConfig) -> list[ShardJob]:
    """The shards of a dataset: sizes, worlds and splits (a pure function of the config)."""
    n_shards = -(-cfg.n_scenes // cfg.shard_size)
    sizes = [cfg.shard_size] * (n_shards - 1) + [cfg.n_scenes - cfg.shard_size * (n_shards - 1)]
    is_pgm = [
        cfg.source == "pgm" or (cfg.source == "mixed" and i % cfg.pgm_every == cfg.pgm_every - 1)
        for i in range(n_shards)
    ]
    sim_idx = [i for i in range(n_shards) if not is_pgm[i]]
    n_hold = max(1, round(0.1 * len(sim_idx))) if len(sim_idx) >= 3 else 0
    sim_split = {i: "train" for i in sim_idx}
    for i in sim_idx[len(sim_idx) - n_hold :]:
        sim_split[i] = "test"
    for i in sim_idx[len(sim_idx) - 2 * n_hold : len(sim_idx) - n_hold]:
        sim_split[i] = "val"
    jobs = []
    n_regions = sc.PGM_REGIONS**2
    maps = list(sc.PGM_MAPS)
    p = 0
    for i in range(n_shards):
        if is_pgm[i]:
            r = p % (len(maps) * n_regions)
            region = r % n_regions
            split = "test" if region == PGM_TEST_REGION else "val" if region == PGM_VAL_REGION else "train"
            jobs.append(ShardJob(i, split, sizes[i], "pgm", maps[r // n_regions], 0, 1_000_000 + r, region))
            p += 1
        else:
            kind = sc.SIM_KINDS[i % len(sc.SIM_KINDS)]
            world_seed = (cfg.seed * 1_000_003 + i) % (2**31)
            jobs.append(ShardJob(i, sim_split[i], sizes[i], "sim", kind, world_seed, i, -1))
    return jobs


@dataclass
class Labelled:
    goals: NDArray[np.float64]  # (G, 2)
    masks: NDArray[np.uint8]  # (G, H, W)
    waypoints: NDArray[np.float64]  # (G, T, 2)
    dropped: int  # goals whose path or targets were not collision-free
    label_seconds: float


def label_scene(
    grid: NDArray[np.uint8], cfg: DatagenJobConfig, seed: int = 0, start_rc: tuple[float, float] | None = None
) -> Labelled:
    """Goals, paths and both targets for one scene grid (4, H, W), drone at the window centre
    (or at start_rc, for `groundstation.datagen.label_reference`)."""
    _, h, w = grid.shape
    start = (h / 2.0, w / 2.0) if start_rc is None else start_rc
    params = goals_mod.GoalParams(clearance_cells=cfg.clearance_cells, max_goals=cfg.g_max)
    goals = goals_mod.detect_goals(grid, start, params)
    open_cells = geo.scene_open(grid, start, cfg.clearance_cells)
    trav = geo.scene_traversable(grid, start, cfg.clearance_cells)
    # the B-spline may cut corners into one cell of the clearance, never closer to the walls
    smooth_space = geo.scene_traversable(grid, start, max(0.0, cfg.clearance_cells - 1.0))
    t0 = time.perf_counter()
    if cfg.labeller == "geodesic":
        paths = geo.geodesic_paths(trav, start, goals)
    else:
        paths = lab.rrtstar_paths(trav, start, goals, cfg.rrt_planner, cfg.rrt_time_s, seed=seed)
    label_s = time.perf_counter() - t0
    kept_g, kept_m, kept_w = [], [], []
    for goal, path in zip(goals, paths, strict=True):
        if path is None:
            continue
        mask = lab.rasterise_4conn(path, (h, w))
        wps = geo.smooth_waypoints(smooth_space, path, cfg.n_waypoints)
        if (mask.astype(bool) & ~open_cells).any() or not geo.points_valid(open_cells, wps).all():
            continue
        kept_g.append(goal)
        kept_m.append(mask)
        kept_w.append(wps)
    n = len(kept_g)
    return Labelled(
        np.array(kept_g).reshape(n, 2),
        np.array(kept_m, dtype=np.uint8).reshape(n, h, w),
        np.array(kept_w).reshape(n, cfg.n_waypoints, 2),
        len(goals) - n,
        label_s,
    )


def _world(job: ShardJob) -> Any:
    if job.source == "pgm":
        return sc.pgm_world(job.world)
    return sc.sim_world(job.world, job.world_seed)


def make_shard(job: ShardJob, cfg: DatagenJobConfig) -> tuple[dict[str, NDArray[Any]], dict[str, float]]:
    """Generate one shard's arrays (deterministic for (cfg, job)) and its stats."""
    t0 = time.perf_counter()
    world = _world(job)
    params = cfg.scene_params()
    rng = np.random.default_rng([cfg.seed, job.index])
    region = (job.region, sc.PGM_REGIONS) if job.region >= 0 else None
    h, w, g_max, t_len = cfg.rows, cfg.cols, cfg.g_max, cfg.n_waypoints
    grids = np.zeros((job.n, 4, h, w), np.uint8)
    masks = np.zeros((job.n, g_max, h, w), np.uint8)
    wps = np.zeros((job.n, g_max, t_len, 2), np.float32)
    goals = np.zeros((job.n, g_max, 2), np.float32)
    n_goals = np.zeros(job.n, np.int64)
    dead_ends: list[NDArray[np.uint8]] = []
    k, scenes, dropped, label_s = 0, 0, 0, 0.0
    for scene in sc.flight_scenes(world, job.world_id, rng, 4 * job.n, params, start_region=region):
        scenes += 1
        lb = label_scene(scene.grid, cfg, seed=cfg.seed * 7919 + job.index * 4 * job.n + scenes)
        dropped += lb.dropped
        label_s += lb.label_seconds
        g = len(lb.goals)
        if g == 0:
            dead_ends.append(scene.grid)
            continue
        grids[k], masks[k, :g], wps[k, :g], goals[k, :g], n_goals[k] = scene.grid, lb.masks, lb.waypoints, lb.goals, g
        k += 1
        if k == job.n:
            break
    for grid in dead_ends[: job.n - k]:  # only when the world ran out of scenes with a choice
        grids[k] = grid
        k += 1
    if k < job.n:
        raise ds.DatasetError(f"world {job.world} (id {job.world_id}) gave only {k} of {job.n} scenes")
    arrays: dict[str, NDArray[Any]] = {
        "grids": grids,
        "path_masks": masks,
        "waypoints": wps,
        "goals": goals,
        "n_goals": n_goals,
        "world_id": np.full(job.n, job.world_id, np.int64),
    }
    stats = {
        "seconds": time.perf_counter() - t0,
        "label_seconds": label_s,
        "scenes": float(scenes),
        "dropped_goals": float(dropped),
        "labels": float(n_goals.sum()),
    }
    return arrays, stats


def _run_local(jobs: list[ShardJob], cfg: DatagenJobConfig, workers: int) -> Iterator[tuple[ShardJob, Any]]:
    if workers <= 0:
        for job in jobs:
            yield job, make_shard(job, cfg)
        return
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, initializer=pool_worker_ignores_ctrl_c) as pool:
        futures = {pool.submit(make_shard, job, cfg): job for job in jobs}
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield futures[fut], fut.result()
        except (KeyboardInterrupt, GeneratorExit):  # Ctrl-C / SIGTERM, here or in the consumer: the workers go
            stop_pool(pool)  # now, their shards unwritten (a resumed run makes them)
            raise
        finally:
            for fut in futures:
                fut.cancel()


def _run_dask(
    jobs: list[ShardJob], cfg: DatagenJobConfig, scheduler: str, timeout_s: float
) -> Iterator[tuple[ShardJob, Any]]:
    from distributed import Client, as_completed

    with Client(scheduler, timeout=timeout_s) as client:
        futures = [
            client.submit(
                make_shard, job, cfg, key=f"forkpath-shard-{cfg.seed}-{job.index}-{time.time_ns()}", pure=False
            )
            for job in jobs
        ]
        by_key = {f.key: job for f, job in zip(futures, jobs, strict=True)}
        try:
            for fut in as_completed(futures):
                yield by_key[fut.key], fut.result()
        finally:
            client.cancel(futures)


def generate(
    root: Path,
    cfg: DatagenJobConfig,
    workers: int = 2,
    scheduler: str | None = None,
    progress: bool = True,
    on_shard: Callable[[ShardJob, dict[str, float]], None] | None = None,
    scheduler_timeout_s: float = 30.0,
) -> dict[str, Any]:
    """Generate (or resume) the dataset at `root`; returns the final manifest."""
    cfg.check()
    root.mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(cfg)
    config = dataclasses.asdict(cfg)
    if (root / "manifest.json").exists():
        manifest = ds.read_manifest(root)
        if manifest.get("config") != config:
            raise ds.DatasetError(f"{root} holds a dataset made with another config; use a new --out")
    else:
        manifest = ds.new_manifest(
            config,
            cfg.seed,
            cfg.labeller,
            len(jobs),
            {"rows": cfg.rows, "cols": cfg.cols, "resolution_m": cfg.resolution_m},
            cfg.n_waypoints,
            cfg.g_max,
        )
    done = {e["name"] for e in manifest["shards"] if (root / e["name"]).exists()}
    todo = [j for j in jobs if ds.shard_name(j.index) not in done]
    from tqdm import tqdm

    bar = tqdm(
        total=cfg.n_scenes,
        initial=cfg.n_scenes - sum(j.n for j in todo),
        unit="scene",
        disable=not progress,
        desc="datagen",
    )
    t_start = time.perf_counter()
    try:
        runner = _run_dask(todo, cfg, scheduler, scheduler_timeout_s) if scheduler else _run_local(todo, cfg, workers)
        for job, (arrays, stats) in runner:
            with signals_deferred():  # a shard and its manifest entry are written together
                name = ds.write_shard(root, job.index, arrays).name
                ds.add_shard(manifest, name, job.split, arrays, stats["seconds"])
                manifest["generation_seconds"] = round(manifest["generation_seconds"] + stats["seconds"], 3)
                manifest["dropped_goals"] = manifest.get("dropped_goals", 0) + int(stats["dropped_goals"])
                manifest["label_seconds"] = round(manifest.get("label_seconds", 0.0) + stats["label_seconds"], 3)
                ds.write_manifest(root, manifest)
            bar.update(job.n)
            if on_shard:
                on_shard(job, stats)
    finally:
        bar.close()
    manifest["complete"] = len(manifest["shards"]) == len(jobs)
    manifest["wall_seconds_last_run"] = round(time.perf_counter() - t_start, 3)
    manifest["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    ds.write_manifest(root, manifest)
    return manifest


# --------------------------------------------------------------------------- CLI


def make_tiny_dataset(root: str | Path, n: int = 32, seed: int = 0, workers: int = 0) -> Path:
    """A small fixed dataset for CI (seconds): geodesic labels, sim worlds, 4 shards over 3 splits."""
    cfg = DatagenJobConfig(n_scenes=n, seed=seed, labeller="geodesic", source="sim", shard_size=max(1, -(-n // 4)))
    generate(Path(root), cfg, workers=workers, progress=False)
    return Path(root)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.cli import add_config_arguments

    add_config_arguments(parser)
    parser.add_argument("--out", help="dataset directory (default: datagen.out); an existing one is resumed")
    parser.add_argument("--scenes", type=int, help="samples to generate (default: datagen.scenes)")
    parser.add_argument("--seed", type=int, help="master seed (default: datagen.seed)")
    parser.add_argument("--labeller", choices=LABELLERS, help="geodesic (exact, fast) or rrtstar (OMPL)")
    parser.add_argument("--source", choices=SOURCES, help="sim worlds, real pgm floor plans, or mixed")
    parser.add_argument("--sensor", choices=SENSORS, help="camera (depth camera + mapper) or visibility (fast)")
    parser.add_argument("--shard-size", type=int, help="samples per shard (default: datagen.shard_size)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (0 = in this process)")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://10.0.0.5:8786")
    parser.add_argument("--scheduler-timeout-s", type=float, default=30.0, help="give up connecting after this long")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def job_config(cfg: Any, args: argparse.Namespace) -> DatagenJobConfig:
    d = cfg.datagen

    def pick(arg: Any, default: Any) -> Any:
        return default if arg is None else arg

    return DatagenJobConfig(
        n_scenes=pick(args.scenes, d.scenes),
        seed=pick(args.seed, d.seed),
        labeller=pick(args.labeller, d.labeller),
        source=pick(args.source, d.source),
        pgm_every=d.pgm_every,
        sensor=pick(args.sensor, d.sensor),
        fov_deg=d.fov_deg,
        shard_size=pick(args.shard_size, d.shard_size),
        g_max=d.g_max,
        n_waypoints=d.n_waypoints,
        clearance_cells=d.clearance_cells,
        scene_spacing_m=d.scene_spacing_m,
        warmup_m=d.warmup_m,
        rrt_planner=d.rrt_planner,
        rrt_time_s=d.rrt_time_s,
        rows=cfg.map.rows,
        cols=cfg.map.cols,
        resolution_m=cfg.map.resolution_m,
        flight_height_m=cfg.map.flight_height_m,
        max_range_m=cfg.map.max_range_m,
    )


def run(args: argparse.Namespace) -> int:
    from common.cli import UserError, config_from_args

    cfg = config_from_args(args)
    job_cfg = job_config(cfg, args)
    out = Path(args.out or cfg.datagen.out)
    try:
        manifest = generate(
            out,
            job_cfg,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.no_progress,
            scheduler_timeout_s=args.scheduler_timeout_s,
        )
    except (ds.DatasetError, sc.SceneError, geo.GridPathError) as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        if args.scheduler and ("connect" in str(exc).lower() or "timed out" in str(exc).lower()):
            raise UserError(f"cannot reach the Dask scheduler at {args.scheduler}: {exc}") from None
        raise UserError(f"cannot write {out}: {exc}") from None
    counts = manifest["counts"]
    print(
        f"{out}: train {counts['train']}, val {counts['val']}, test {counts['test']} samples, "
        f"{counts['goals']} labels, {manifest['wall_seconds_last_run']:.1f} s"
    )
    return 0
