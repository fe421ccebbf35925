"""`forkpath eval`: proposal quality on the synthetic test split and on scenes cut from real maps.

Metrics (over every ground-truth path g of every scene, k proposals each; distances in metres):
- minADE_k / minFDE_k: for each ground-truth path, the smallest mean / final waypoint distance
  over the k proposals; averaged over all ground-truth paths.
- coverage: share of ground-truth goals that some proposal's polyline passes within 0.3 m of
  (`coverage_end`: the proposal's last waypoint within 0.3 m). Scenes can have more goals than
  k: `coverage_bound` is the best any k proposals could do, `coverage_G_le_k` the coverage over
  scenes with at most k goals.
- collision rate: share of proposals whose waypoint polyline (sampled every 0.25 cell) comes
  closer than the drone radius (0.2 m) to an occupied cell; the first 0.2 m around the drone are
  not checked (the drone's own footprint, already where it is). `gt_collision_rate` applies the
  same check to the ground-truth waypoints.
- diversity: mean pairwise distance between the k endpoints of a scene.
- head wins: for each ground-truth path, which head has the smallest ADE.
Tables are written as markdown and JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from common.cli import UserError, add_config_arguments, config_from_args, signals_deferred
from common.config import WAYPOINT_MODES
from common.grid_geometry import collides

COVERAGE_M = 0.3
DRONE_RADIUS_M = 0.2


@dataclass
class EvalSet:
    """Scenes with ground truth: grids (N,4,H,W) uint8, waypoints (N,G,T,2) grid (row, col), n_goals (N,)."""

    name: str
    grids: NDArray[np.uint8]
    waypoints: NDArray[np.float32]
    n_goals: NDArray[np.int64]


def _point_to_polyline(p: NDArray[np.floating], wps: NDArray[np.floating]) -> float:
    a, b = wps[:-1].astype(np.float64), wps[1:].astype(np.float64)
    d = b - a
    t = np.clip(((p - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=1)))


def scene_metrics(
    pred: NDArray[np.float32], gt: NDArray[np.float32], n_goals: int, occupied: NDArray[np.uint8], resolution_m: float
) -> dict[str, Any]:
    """Per-scene raw numbers. pred (k, T, 2), gt (G, T, 2) grid cells, occupied (H, W)."""
    k = pred.shape[0]
    clearance = ndimage.distance_transform_edt(occupied == 0)
    radius = DRONE_RADIUS_M / resolution_m
    out: dict[str, Any] = {
        "collisions": [collides(p, clearance, radius) for p in pred],
        "gt_collisions": [collides(gt[g], clearance, radius) for g in range(n_goals)],
    }
    ends = pred[:, -1]
    pair = [np.linalg.norm(ends[i] - ends[j]) for i in range(k) for j in range(i + 1, k)]
    out["diversity_m"] = float(np.mean(pair)) * resolution_m if pair else 0.0
    ade, fde, cov, cov_end, wins = [], [], [], [], []
    for g in range(n_goals):
        d = np.linalg.norm(pred - gt[g][None], axis=2)  # (k, T)
        ade_k, fde_k = d.mean(axis=1), d[:, -1]
        ade.append(float(ade_k.min()) * resolution_m)
        fde.append(float(fde_k.min()) * resolution_m)
        reach = min(_point_to_polyline(gt[g, -1], p) for p in pred) * resolution_m
        cov.append(reach <= COVERAGE_M)
        cov_end.append(float(fde_k.min()) * resolution_m <= COVERAGE_M)
        wins.append(int(ade_k.argmin()))
    out.update(ade=ade, fde=fde, cov=cov, cov_end=cov_end, wins=wins, k=k)
    return out


def summarise(per_scene: list[dict[str, Any]], k: int) -> dict[str, Any]:
    def flat(key: str) -> list[Any]:
        return [v for s in per_scene for v in s[key]]

    ade, fde = flat("ade"), flat("fde")
    wins = np.bincount(np.asarray(flat("wins"), dtype=np.int64), minlength=k)[:k]
    n_goals = np.array([len(s["ade"]) for s in per_scene])
    few = [v for s in per_scene if 0 < len(s["ade"]) <= k for v in s["cov"]]
    return {
        "scenes": len(per_scene),
        "gt_paths": len(ade),
        "k": k,
        "minADE_k_m": float(np.mean(ade)) if ade else float("nan"),
        "minFDE_k_m": float(np.mean(fde)) if fde else float("nan"),
        "coverage": float(np.mean(flat("cov"))) if ade else float("nan"),
        "coverage_end": float(np.mean(flat("cov_end"))) if ade else float("nan"),
        # k proposals can reach at most k goals: the best coverage possible, and coverage where G <= k
        "coverage_bound": float(np.minimum(n_goals, k).sum() / max(1, n_goals.sum())),
        "coverage_G_le_k": float(np.mean(few)) if few else float("nan"),
        "collision_rate": float(np.mean(flat("collisions"))),
        # the same check on the ground-truth waypoints (labelled at datagen's clearance): the floor for imitation
        "gt_collision_rate": float(np.mean(flat("gt_collisions"))) if ade else float("nan"),
        "diversity_m": float(np.mean([s["diversity_m"] for s in per_scene])),
        "head_wins": wins.tolist(),
    }


def _per_scene(planner: Any, data: EvalSet, batch_size: int) -> list[dict[str, Any]]:
    per_scene: list[dict[str, Any]] = []
    for i in range(0, len(data.grids), batch_size):
        wps, _, _ = planner.propose(data.grids[i : i + batch_size])
        for j in range(wps.shape[0]):
            n = i + j
            per_scene.append(
                scene_metrics(wps[j], data.waypoints[n], int(data.n_goals[n]), data.grids[n, 0], planner.resolution_m)
            )
    return per_scene


def evaluate_set(planner: Any, data: EvalSet, batch_size: int = 32) -> dict[str, Any]:
    """Run the planner on every scene of `data` and summarise (see the module doc)."""
    t0 = time.perf_counter()
    summary = summarise(_per_scene(planner, data, batch_size), planner.k)
    summary["ms_per_scene"] = (time.perf_counter() - t0) * 1e3 / max(1, len(data.grids))
    return summary


def evaluate_reference(data: EvalSet, manifest_config: dict[str, Any] | None, k: int) -> dict[str, Any]:
    """The labeller with the drone one cell off (`groundstation.datagen.label_reference`), pooled over 4 directions."""
    from groundstation.datagen.label_reference import OFFSETS_CELLS, OffsetLabeller, reference_config

    cfg = reference_config(data.waypoints, manifest_config)
    t0 = time.perf_counter()
    per_scene = [m for off in OFFSETS_CELLS for m in _per_scene(OffsetLabeller(cfg, k, off), data, 32)]
    summary = summarise(per_scene, k)
    summary["ms_per_scene"] = (time.perf_counter() - t0) * 1e3 / max(1, len(per_scene))
    return summary


TARGETS = {
    "synthetic": {"coverage": (">=", 0.95), "collision_rate": ("<=", 0.005), "minFDE_k_m": ("<=", 0.3)},
    "real": {"coverage": (">=", 0.85), "collision_rate": ("<=", 0.02)},
}


def markdown_table(results: dict[str, dict[str, Any]]) -> str:
    """Columns = result sets, rows = metrics."""
    names = list(results)
    keys = [k for k in next(iter(results.values())) if k != "head_wins"] + ["head_wins"]
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in keys:
        cells = []
        for n in names:
            v = results[n].get(key, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- data and CLI

REAL_WORLD_ID_MIN = 1_000_000  # datagen gives real-map regions world ids from here on


def synthetic_test_set(root: str, limit: int = 0) -> EvalSet:
    """The dataset's held-out test split, sim worlds only (real-map regions are evaluated apart)."""
    from groundstation.datagen.dataset import DatasetError, ShardDataset, read_shard

    try:
        shards = [read_shard(p) for p in ShardDataset(root, "test").shards]
    except DatasetError as exc:
        raise UserError(str(exc)) from exc
    if not shards:
        raise UserError(f"dataset {root} has no test split")
    arrays = {k: np.concatenate([s[k] for s in shards]) for k in ("grids", "waypoints", "n_goals", "world_id")}
    keep = np.flatnonzero(arrays["world_id"] < REAL_WORLD_ID_MIN)
    if limit > 0:
        keep = keep[:limit]
    return EvalSet("synthetic test", arrays["grids"][keep], arrays["waypoints"][keep], arrays["n_goals"][keep])


def map_file_set(path: str, scenes: int, seed: int = 0) -> EvalSet:
    """Scenes from a ROS map_server map (its YAML file) that no training run saw: datagen's flights over the whole
    map, labelled as the test splits are."""
    from groundstation.datagen import generate as datagen
    from groundstation.datagen.dataset import DatasetError
    from groundstation.datagen.scenes import SceneError

    cfg = datagen.DatagenJobConfig(n_scenes=scenes, seed=seed, source="pgm", shard_size=scenes)
    job = datagen.ShardJob(20_000, "test", scenes, "pgm", str(path), 0, 2 * REAL_WORLD_ID_MIN, -1)
    try:
        arrays, _ = datagen.make_shard(job, cfg)
    except (SceneError, DatasetError) as exc:
        raise UserError(f"--map {path}: {exc}") from None
    return EvalSet(f"map {path}", arrays["grids"], arrays["waypoints"], arrays["n_goals"])


def real_map_set(scenes_per_map: int, seed: int = 0) -> EvalSet:
    """Scenes from the real floor plans, cut by datagen's flights in each map's held-out test region."""
    from groundstation.datagen import generate as datagen
    from groundstation.datagen import scenes as sc

    cfg = datagen.DatagenJobConfig(n_scenes=scenes_per_map, seed=seed, source="pgm", shard_size=scenes_per_map)
    parts = []
    for m, name in enumerate(sc.PGM_MAPS):
        region = datagen.PGM_TEST_REGION
        job = datagen.ShardJob(
            10_000 + m,
            "test",
            scenes_per_map,
            "pgm",
            name,
            0,
            REAL_WORLD_ID_MIN + m * sc.PGM_REGIONS**2 + region,
            region,
        )
        arrays, _ = datagen.make_shard(job, cfg)
        parts.append(arrays)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in ("grids", "waypoints", "n_goals")}
    return EvalSet("real maps", arrays["grids"], arrays["waypoints"], arrays["n_goals"])


def _manifest_config(root: str) -> dict[str, Any] | None:
    from groundstation.datagen.dataset import read_manifest

    config = read_manifest(root).get("config")
    return config if isinstance(config, dict) else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", help="dataset root with a test split (default: train.data)")
    parser.add_argument("--weights", help="weights directory or combined file (default: planner.weights, else shipped)")
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="NAME=TPNET.pt",
        help="also evaluate this TPNet checkpoint (with the same TSNet), e.g. ablations; repeatable",
    )
    parser.add_argument(
        "--waypoints",
        choices=WAYPOINT_MODES,
        help="waypoints from TSNet (the paper), TSNet checked and repaired, or a shortest path to each "
        "proposal's far end (default: planner.waypoints)",
    )
    parser.add_argument(
        "--also-waypoints",
        default="",
        metavar="MODE[,MODE]",
        help="also evaluate the main model with these waypoint modes, e.g. tsnet,geodesic",
    )
    parser.add_argument("--real-scenes", type=int, default=64, help="scenes per real map (0 = skip the real maps)")
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="MAP.yaml",
        help="evaluate on scenes from this ROS map_server map (its YAML file), e.g. your own building's, instead of "
        "the shipped real maps; repeatable (--real-scenes scenes each; the real-map targets apply)",
    )
    parser.add_argument("--max-test", type=int, default=0, help="evaluate at most this many test scenes (0 = all)")
    parser.add_argument(
        "--no-synthetic", action="store_true", help="skip the synthetic test split (the real maps only; no dataset)"
    )
    parser.add_argument("--out", default="runs/eval", help="directory for eval.md and eval.json")
    parser.add_argument(
        "--reference",
        action="store_true",
        help="add a column: the ground-truth labeller itself with the drone one cell off (the "
        "ceiling of these metrics at a 5 cm pose error; slow)",
    )
    add_config_arguments(parser)


def _target_lines(results: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    lines = []
    for set_name in results:
        targets = TARGETS.get("real" if set_name.startswith("map") else set_name)
        if targets is None:
            continue
        first = next(iter(results[set_name].values()))
        for key, (op, bound) in targets.items():
            v = first.get(key)
            if v is None:
                continue
            ok = v >= bound if op == ">=" else v <= bound
            lines.append(f"- {set_name} {key}: {v:.4g} (target {op} {bound}) {'met' if ok else 'NOT met'}")
    return lines


def run(args: argparse.Namespace) -> int:
    from groundstation.flight.planner import Planner
    from groundstation.models.checkpoints import CheckpointError

    cfg = config_from_args(args)
    weights = args.weights or cfg.planner.weights or None
    mode = args.waypoints or cfg.planner.waypoints
    also = [m for m in args.also_waypoints.split(",") if m]
    bad = [m for m in also if m not in WAYPOINT_MODES]
    if bad:
        raise UserError(f"--also-waypoints: unknown mode(s) {', '.join(bad)} (known: {', '.join(WAYPOINT_MODES)})")
    planners: dict[str, Any] = {}

    def planner(waypoints: str, tpnet: str | None = None) -> Planner:
        return Planner(
            weights,
            cfg.planner.device,
            tpnet=tpnet,
            waypoints=waypoints,
            radius_m=DRONE_RADIUS_M,
            backend=cfg.planner.backend,
            precision=cfg.planner.precision,
            smoothing=cfg.planner.smoothing,
        )

    try:
        main_name = "shipped" if weights is None else "model"
        planners[f"{main_name}+{mode}"] = planner(mode)
        for m in also:
            planners[f"{main_name}+{m}"] = planner(m)
        for item in args.compare:
            if "=" not in item:
                raise UserError(f"--compare {item!r}: expected NAME=TPNET.pt")
            name, path = item.split("=", 1)
            planners[f"{name}+{mode}"] = planner(mode, path)
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    root = args.data or cfg.train.data
    if args.map and args.real_scenes <= 0:
        raise UserError("--map needs --real-scenes > 0 (the scenes taken from each map)")
    if args.no_synthetic and args.real_scenes <= 0:
        raise UserError("--no-synthetic with --real-scenes 0 leaves nothing to evaluate")
    sets: list[tuple[str, EvalSet, dict[str, Any] | None]] = []
    if not args.no_synthetic:
        sets.append(
            ("synthetic", synthetic_test_set(root, args.max_test), _manifest_config(root) if args.reference else None)
        )
    if args.real_scenes > 0 and not args.map:
        sets.append(("real", real_map_set(args.real_scenes), None))  # cut with datagen's defaults
    for i, path in enumerate(args.map):
        sets.append((f"map{i}", map_file_set(path, args.real_scenes), None))
    results: dict[str, dict[str, dict[str, Any]]] = {}
    k = next(iter(planners.values())).k
    for key, data, manifest in sets:
        results[key] = {name: evaluate_set(p, data) for name, p in planners.items()}
        if args.reference:
            results[key]["labeller, drone 1 cell off"] = evaluate_reference(data, manifest, k)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = []
    for key, data, _ in sets:
        md += [f"### {data.name} ({len(data.grids)} scenes)", "", markdown_table(results[key])]
    md += ["Targets (first column):", "", *_target_lines(results), ""]
    with signals_deferred():  # written whole: a signal now takes effect once they are
        (out / "eval.md").write_text("\n".join(md))
        (out / "eval.json").write_text(json.dumps(results, indent=1))
    print("\n".join(md))
    return 0
