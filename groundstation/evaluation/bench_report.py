"""Tables, targets and the scaling plot for `forkpath bench planners` (from `run_benchmark`'s result).

Layout follows the paper: table 1 the time to compute 4 trajectories, table 2 the path lengths
(T-PL and PL modes), then the ablations (read from the networks' evaluation JSON when one exists)
and the time against the number of choices k.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import signals_deferred
from groundstation.evaluation.bench_planners import LABELS, OMPL_METHODS, SOURCES, TIME_METHODS, own_end_methods
from groundstation.evaluation.evaluate import COVERAGE_M

# Where the networks' evaluation may leave ablation results (first existing file wins).
ABLATION_FILES = (
    "groundstation/weights/ablations.json",
    "groundstation/weights/eval.json",
    "out/ablations.json",
    "out/eval/eval.json",
    "runs/ablations.json",
    "runs/ablations/eval.json",
    "runs/eval/eval.json",
)
# issue 22's goals: time for the trajectories <= 0.5 x BIT* in T-PL mode; path length within 1.01 x Informed-RRT*
# with the largest PL budget over the goals forkpath reaches (planned to forkpath's own end: the same start and
# end); t(k = max) / t(k = 1) <= 1.25
TARGETS = {"time_ratio": 0.5, "length_ratio": 1.01, "k_ratio": 1.25}
TIME_TARGET_METHOD = "bitstar"


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "median_ms": math.nan, "p95_ms": math.nan, "mean_ms": math.nan}
    return {
        "n": int(v.size),
        "median_ms": float(np.median(v)) * 1e3,
        "p95_ms": float(np.percentile(v, 95)) * 1e3,
        "mean_ms": float(np.mean(v)) * 1e3,
    }


def path_methods(result: dict[str, Any]) -> list[str]:
    """Table 2's rows in order: forkpath, TPNet + RRT*, each OMPL planner in each mode, the optimum."""
    budgets = result["options"]["budgets_s"]
    rows = ["forkpath", "tpnet_rrtstar"]
    for m in OMPL_METHODS:
        rows += [f"{m}/T-PL", *[f"{m}/PL {b:g} s" for b in budgets]]
    return rows + ["geodesic"]


def reference_method(result: dict[str, Any]) -> str:
    """Informed-RRT* with the largest PL budget (the paper's 5 s)."""
    return f"informed/PL {max(result['options']['budgets_s']):g} s"


def summarise(result: dict[str, Any]) -> dict[str, Any]:
    """Medians, p95s, mean lengths, ratios and the three targets."""
    n4 = str(result["options"]["n_goals"])
    source_of = {s["name"]: s["source"] for s in result["scenes"]}
    names = [s["name"] for s in result["scenes"]]
    times: dict[str, dict[str, dict[str, float]]] = {}
    for m in TIME_METHODS:
        per_scene = result["scaling_s"][m][n4]
        times[m] = {
            src: _stats([t for t, n in zip(per_scene, names, strict=True) if source_of[n] == src]) for src in SOURCES
        }
        times[m]["all"] = _stats(per_scene)

    by_key: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}
    for r in result["paths"]:
        by_key.setdefault((r["scene"], r["goal"]), {})[r["method"]] = r
    methods = path_methods(result)
    ref = reference_method(result)
    common = [key for key, recs in by_key.items() if all(recs[m]["length_m"] is not None for m in methods)]
    lengths: dict[str, dict[str, Any]] = {}
    for m in methods:
        recs = [recs_k[m] for recs_k in by_key.values()]
        found = [r for r in recs if r["length_m"] is not None]
        paired = [
            (by_key[k][m]["length_m"], by_key[k][ref]["length_m"])
            for k in by_key
            if by_key[k][m]["length_m"] is not None and by_key[k][ref]["length_m"] is not None
        ]
        reached = [
            (by_key[k][m]["length_m"], by_key[k][ref]["length_m"])
            for k in by_key
            if by_key[k][m]["length_m"] is not None
            and by_key[k][ref]["length_m"] is not None
            and by_key[k][m]["end_error_m"] <= COVERAGE_M
        ]
        entry: dict[str, Any] = {
            "goals": len(recs),
            "found": len(found) / len(recs) if recs else math.nan,
            "mean_m": float(np.mean([r["length_m"] for r in found])) if found else math.nan,
            "collision_free": float(np.mean([r["collision_free"] for r in found])) if found else math.nan,
            "end_error_m": float(np.mean([r["end_error_m"] for r in found])) if found else math.nan,
            "ratio_to_reference": _ratio(paired),
            "paired_goals": len(paired),
            "reached": (sum(r["end_error_m"] <= COVERAGE_M for r in found) / len(recs)) if recs else math.nan,
            "ratio_to_reference_reached": _ratio(reached),
        }
        for src in (*SOURCES, "all"):
            keys = [k for k in common if src == "all" or source_of[k[0]] == src]
            entry[f"common_{src}_m"] = float(np.mean([by_key[k][m]["length_m"] for k in keys])) if keys else math.nan
        lengths[m] = entry

    planned, exact = own_end_methods(result["options"]["budgets_s"])
    same_end = [
        (recs["forkpath"]["length_m"], recs[planned]["length_m"], recs[exact]["length_m"])
        for recs in by_key.values()
        if recs.get(planned, {}).get("length_m") is not None and recs.get(exact, {}).get("length_m") is not None
    ]
    lengths["forkpath"]["same_end_goals"] = len(same_end)
    lengths["forkpath"]["ratio_same_end"] = _ratio([(a, b) for a, b, _ in same_end])
    lengths["forkpath"]["ratio_same_end_geodesic"] = _ratio([(a, c) for a, _, c in same_end])

    ks = sorted(int(k) for k in result["scaling_s"]["forkpath"])
    scaling = {m: {k: float(np.median(result["scaling_s"][m][str(k)])) * 1e3 for k in ks} for m in TIME_METHODS}
    fastest = min(OMPL_METHODS, key=lambda m: times[m]["all"]["median_ms"])
    time_ratio = times["forkpath"]["all"]["median_ms"] / times[TIME_TARGET_METHOD]["all"]["median_ms"]
    k_ratio = scaling["forkpath"][ks[-1]] / scaling["forkpath"][ks[0]]
    threads = result["options"]["torch_threads"]
    targets = {
        "time_ratio": {
            "value": time_ratio,
            "bound": TARGETS["time_ratio"],
            "met": bool(time_ratio <= TARGETS["time_ratio"]),
            "what": f"forkpath ({threads} thread(s)) / {LABELS[TIME_TARGET_METHOD]} (one core a plan) in T-PL mode, "
            f"median time for {n4} trajectories",
        },
        "length_ratio": {
            "value": lengths["forkpath"]["ratio_same_end"],
            "bound": TARGETS["length_ratio"],
            "met": bool(lengths["forkpath"]["ratio_same_end"] <= TARGETS["length_ratio"]),
            "what": f"forkpath path length / {_method_label(planned)} (the same start and end) over the "
            f"{len(same_end)} goals forkpath reaches (within {COVERAGE_M:g} m)"
            + ("" if same_end else "; none here: this run planned nothing to forkpath's ends (older bench.json)"),
        },
        "k_ratio": {
            "value": k_ratio,
            "bound": TARGETS["k_ratio"],
            "met": bool(k_ratio <= TARGETS["k_ratio"]),
            "what": f"forkpath median time at k = {ks[-1]} / at k = {ks[0]}",
        },
    }
    return {
        "times": times,
        "lengths": lengths,
        "common_goals": len(common),
        "scaling_ms": scaling,
        "fastest_tpl": fastest,
        "reference": ref,
        "targets": targets,
    }


def _ratio(pairs: Sequence[tuple[float, float]]) -> float:
    """sum(a) / sum(b): the ratio of mean lengths over the same goals."""
    den = sum(b for _, b in pairs)
    return float(sum(a for a, _ in pairs) / den) if pairs and den > 0 else math.nan


def _method_label(method: str) -> str:
    base, _, mode = method.partition("/")
    return f"{LABELS[base]} {mode}".strip()


def _f(v: float, digits: int = 3) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}g}"


def _ms(v: float) -> str:
    return "—" if not math.isfinite(v) else (f"{v:.1f}" if v < 100 else f"{v:.0f}")


def time_table(result: dict[str, Any], summary: dict[str, Any]) -> str:
    n4 = result["options"]["n_goals"]
    fork = summary["times"]["forkpath"]["all"]["median_ms"]
    lines = [
        "| method | synthetic median | synthetic p95 | real median | real p95 | all median | all p95 | x forkpath |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in TIME_METHODS:
        t = summary["times"][m]
        mode = "" if m in ("forkpath",) else " (T-PL)"
        lines.append(
            f"| {LABELS[m]}{mode} | "
            + " | ".join(_ms(t[src][stat]) for src in (*SOURCES, "all") for stat in ("median_ms", "p95_ms"))
            + f" | {_f(t['all']['median_ms'] / fork)} |"
        )
    detect = _stats(result["parts_s"]["detect"])
    tpnet = _stats(result["parts_s"]["tpnet_k"][str(result["planner"]["k"])])
    return (
        f"Time to compute {n4} trajectories per scene (ms; goal detection included for the sampling "
        f"planners; scenes: {_scene_counts(result)}).\n\n" + "\n".join(lines) + "\n\n"
        f"Parts: goal detection median {_ms(detect['median_ms'])} ms (p95 {_ms(detect['p95_ms'])}); "
        f"TPNet alone (k = {result['planner']['k']}) median {_ms(tpnet['median_ms'])} ms.\n"
    )


def _scene_counts(result: dict[str, Any]) -> str:
    counts = {src: sum(s["source"] == src for s in result["scenes"]) for src in SOURCES}
    return ", ".join(f"{n} {src}" for src, n in counts.items())


def length_table(result: dict[str, Any], summary: dict[str, Any]) -> str:
    ref = summary["reference"]
    lines = [
        f"| method | mode | synthetic (m) | real (m) | all (m) | x {_method_label(ref)} | found | collision-free "
        "| end error (m) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in path_methods(result):
        e = summary["lengths"][m]
        base, _, mode = m.partition("/")
        mode = mode or ("learned" if base in ("forkpath", "tpnet_rrtstar") else "exact")
        lines.append(
            f"| {LABELS[base]} | {mode} | {_f(e['common_synthetic_m'])} | {_f(e['common_real_m'])} | "
            f"{_f(e['common_all_m'])} | {_f(e['ratio_to_reference'], 4)} | {_f(e['found'])} | "
            f"{_f(e['collision_free'])} | {_f(e['end_error_m'])} |"
        )
    return (
        f"Path length to each goal (the first {result['options']['n_goals']} goals of every scene; "
        f"lengths are means over the {summary['common_goals']} goals every method reached; the ratio is over the "
        f"goals both reached; forkpath and TPNet + RRT*: the trajectory ending nearest the goal, its end error "
        f"in the last column; collision-free: against occupied cells inflated by "
        f"{result['options']['drone_radius_m']:g} m).\n\n" + "\n".join(lines) + "\n"
    )


def scaling_table(result: dict[str, Any], summary: dict[str, Any]) -> str:
    ks = sorted(summary["scaling_ms"]["forkpath"])
    lines = [
        "| method | " + " | ".join(f"k={k}" for k in ks) + f" | t(k={ks[-1]}) / t(k={ks[0]}) |",
        "|---|" + "---:|" * (len(ks) + 1),
    ]
    for m in TIME_METHODS:
        row = summary["scaling_ms"][m]
        lines.append(f"| {LABELS[m]} | " + " | ".join(_ms(row[k]) for k in ks) + f" | {_f(row[ks[-1]] / row[ks[0]])} |")
    trained = result["planner"]["trained_heads_for_k"]
    random_k = [k for k, ok in trained.items() if not ok]
    note = (
        f" forkpath for k in {{{', '.join(map(str, random_k))}}}: TPNet rebuilt from the shipped weights' config "
        f"with k randomly initialised heads (same cost, timing only)."
        if random_k
        else ""
    )
    return (
        "Median time per scene (ms) against the number of choices k (sampling planners: goal detection + "
        "k plans in T-PL mode, the scene's goals in turn)." + note + "\n\n" + "\n".join(lines) + "\n"
    )


def find_ablations(root: Path, explicit: str | None = None) -> Path | None:
    if explicit:
        return Path(explicit)
    for rel in ABLATION_FILES:
        if (root / rel).is_file():
            return root / rel
    return None


def ablation_tables(path: Path | None) -> str:
    """Tables from an ablation JSON: {set: {model: {metric: value}}} or {model: {metric: value}}."""
    if path is None:
        return (
            "No ablation results found (looked for " + ", ".join(ABLATION_FILES) + "); the table is filled "
            "from that file when the networks' evaluation writes it (`forkpath eval --compare NAME=TPNET.pt`).\n"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        return f"Ablation file {path} is unreadable: {exc}\n"
    if not isinstance(data, dict) or not data:
        return f"Ablation file {path} holds no table.\n"
    first = next(iter(data.values()))
    nested = isinstance(first, dict) and first and all(isinstance(v, dict) for v in first.values())
    sets = data if nested else {"": data}
    try:
        shown = path.resolve().relative_to(Path.cwd())
    except ValueError:
        shown = path
    out = [f"From `{shown}`.\n"]
    for set_name, models in sets.items():
        if not isinstance(models, dict):
            continue
        rows = {name: m for name, m in models.items() if isinstance(m, dict)}
        metrics = [k for k in next(iter(rows.values()), {}) if isinstance(next(iter(rows.values()))[k], int | float)]
        if not rows or not metrics:
            continue
        if set_name:
            out.append(f"{set_name}:\n")
        out.append("| model | " + " | ".join(metrics) + " |")
        out.append("|---|" + "---:|" * len(metrics))
        for name, m in rows.items():
            out.append(
                f"| {name} | "
                + " | ".join(_f(float(m[k]), 4) if isinstance(m.get(k), int | float) else "—" for k in metrics)
                + " |"
            )
        out.append("")
    return "\n".join(out) + "\n"


def target_lines(summary: dict[str, Any]) -> str:
    lines = []
    for t in summary["targets"].values():
        lines.append(
            f"- {t['what']}: {_f(t['value'], 4)} (target <= {t['bound']:g}): {'met' if t['met'] else 'NOT met'}"
        )
    fork = summary["lengths"]["forkpath"]
    fastest = summary["fastest_tpl"]
    lines.append(
        f"- for reference: forkpath's nearest trajectory ends within {COVERAGE_M:g} m of {_f(fork['reached'])} "
        f"of the goals; over those its length is {_f(fork['ratio_to_reference_reached'], 4)} x "
        f"{_method_label(summary['reference'])} to the goal (two ends up to {COVERAGE_M:g} m apart) and "
        f"{_f(fork.get('ratio_same_end_geodesic', math.nan), 4)} x the grid geodesic (optimum) to its own end; over "
        f"all goals {_f(fork['ratio_to_reference'], 4)} x; the fastest planner in T-PL mode was {LABELS[fastest]}"
    )
    return "\n".join(lines) + "\n"


def markdown(result: dict[str, Any], summary: dict[str, Any], ablations: Path | None) -> str:
    mach = result["machine"]
    head = (
        f"Run {result['started']} to {result['finished']} on {mach['cpus']} CPUs ({mach['cpu_model']}), "
        f"forkpath with {result['planner'].get('waypoints', 'tsnet')} waypoints, "
        f"{result['planner'].get('backend', 'torch')} backend (torch {mach['torch']}) on "
        f"{result['options']['torch_threads']} thread(s), OMPL {mach['ompl']} in "
        f"{result['options']['workers']} worker processes; load average at start "
        f"{result['load_average']['start'][0]:.2f}, at end {result['load_average']['end'][0]:.2f}. "
        f"Weights: {result['planner']['weights']}"
        + "".join(f"; {Path(f).name} {d}" for f, d in result["planner"].get("weights_files", {}).items())
        + ".\n"
    )
    return "\n".join(
        [
            "# forkpath bench planners",
            "",
            head,
            "## Table 1: time for 4 trajectories",
            "",
            time_table(result, summary),
            "## Table 2: path length",
            "",
            length_table(result, summary),
            "## Ablations",
            "",
            ablation_tables(ablations),
            "## Time against the number of choices k",
            "",
            scaling_table(result, summary),
            "![scaling](scaling.png)",
            "",
            "## Targets (ratios from this run)",
            "",
            target_lines(summary),
        ]
    )


def plot_scaling(result: dict[str, Any], summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    values = []
    for m in TIME_METHODS:
        ks = sorted(summary["scaling_ms"][m])
        values += [summary["scaling_ms"][m][k] for k in ks]
        ax.plot(ks, [summary["scaling_ms"][m][k] for k in ks], marker="o", label=LABELS[m])
    ax.set_xlabel("number of choices k")
    ax.set_ylabel("time per scene (ms, median)")
    finite = [v for v in values if math.isfinite(v) and v > 0]
    if finite and max(finite) / min(finite) > 30:
        ax.set_yscale("log")  # a planner far off the others would flatten everyone else
    else:
        ax.set_ylim(bottom=0)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{len(result['scenes'])} scenes, {result['machine']['cpus']} CPUs")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(result: dict[str, Any], out: Path, ablations: Path | None) -> dict[str, Path]:
    """bench.json (every figure), bench.md (the tables), scaling.png; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(result)
    paths = {"json": out / "bench.json", "markdown": out / "bench.md", "plot": out / "scaling.png"}
    figures = _finite({"summary": summary, "result": result})
    with signals_deferred():  # written whole: a signal now takes effect once they are
        paths["json"].write_text(json.dumps(figures, indent=1, default=_json_default, allow_nan=False))
        paths["markdown"].write_text(markdown(result, summary, ablations))
        plot_scaling(result, summary, paths["plot"])
    return paths


def _finite(v: Any) -> Any:
    """NaN / inf -> None (strict JSON), recursively."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")
