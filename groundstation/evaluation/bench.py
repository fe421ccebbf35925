"""`forkpath bench`: the paper's planner comparison, and the pytest benchmarks.

    forkpath bench planners [--quick] [--out DIR] [--scenes N] [--workers K] [--data DATASET]
    forkpath bench all      [same options]   # planners, then `pytest -m bench --benchmark-enable`
    forkpath bench tls      [--quick]        # map round trip, mutual TLS against plain TCP (bench_tls)
    forkpath bench flights  [--quick] [--per-kind N] [--kinds K,..] [--workers K] [--load N] [--out DIR]
    forkpath bench link     [--loss P] [--delay-ms MS] [--transports tcp,udp,quic]  # see bench_link (root)

`flights` flies full closed-loop demos over seeded worlds of every kind (see
`groundstation.evaluation.bench_flights`): DIR/flights.md, DIR/flights.json, DIR/contact_sheet.png.
`planners` writes DIR/bench.md (the tables), DIR/bench.json (every figure) and DIR/scaling.png
(time against k); see `groundstation.evaluation.bench_planners` for what is measured and how. `--quick` is a
seconds-long smoke version (2 scenes, tiny PL budgets) for CI.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from common.cli import UserError, add_config_arguments, config_from_args
from common.config import WAYPOINT_MODES
from common.processes import run_in_foreground

REPO_ROOT = Path(__file__).resolve().parents[2]
VERBS = ("planners", "latency", "tls", "link", "flights", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "verb",
        choices=VERBS,
        help="planners: the paper's tables; latency: a demo flight's depth-to-"
        "setpoint latency; tls: map round trip over mutual TLS vs plain TCP; link: maps and plans over a lossy "
        "link (root); flights: closed-loop flights over seeded worlds of every kind; all: planners + latency + "
        "pytest benchmarks",
    )
    parser.add_argument("--quick", action="store_true", help="smoke run: 2 scenes, PL budgets 0.05/0.1 s, 1 repeat")
    parser.add_argument("--out", default="out/bench", help="output directory (default: out/bench)")
    parser.add_argument("--scenes", type=int, help="scenes in all, half synthetic, half real (default 16; quick 2)")
    parser.add_argument("--real-scenes", type=int, help="real-map scenes (default: half of --scenes)")
    parser.add_argument("--workers", type=int, default=2, help="OMPL worker processes (default 2)")
    parser.add_argument(
        "--data",
        help="datagen dataset whose test split gives the scenes (default: train.data if "
        "it exists, else scenes are flown afresh on held-out worlds)",
    )
    parser.add_argument("--weights", help="weights directory or combined file (default: planner.weights, else shipped)")
    parser.add_argument("--budgets", default=None, help="PL budgets in seconds, comma-separated (default 2,5)")
    parser.add_argument("--tpl-limit", type=float, help="T-PL cap per plan in seconds (default 2)")
    parser.add_argument("--max-k", type=int, default=8, help="scaling series k = 1..MAX_K (default 8)")
    parser.add_argument("--repeats", type=int, help="timed calls per forkpath / detection figure (default 3)")
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="forkpath's threads, torch's and OpenVINO's (default 1: one core, like each OMPL plan; 2: a ground "
        "station's two idle cores, the networks' threads and the grid work beside them)",
    )
    parser.add_argument(
        "--waypoints",
        choices=WAYPOINT_MODES,
        help="forkpath's waypoints (default: planner.waypoints; the paper: tsnet)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ablations", help="ablation results JSON (default: the first of bench_report.ABLATION_FILES)")
    parser.add_argument(
        "--from-json",
        metavar="BENCH.json",
        help="no run: render the tables and plot again from an earlier run's bench.json (e.g. once ablations exist)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    flights = parser.add_argument_group("flights")
    flights.add_argument("--per-kind", type=int, default=5, help="flights: seeded worlds of each kind (default 5)")
    flights.add_argument("--kinds", default="", help="flights: world kinds, comma-separated (default: all)")
    flights.add_argument("--load", type=int, default=0, help="flights: busy processes running beside the flights")
    flights.add_argument("--flight-timeout-s", type=float, default=150.0, help="flights: give up on a mission after")
    flights.add_argument(
        "--lockstep-ms",
        type=float,
        default=None,
        metavar="MS",
        help="flights: each in one process on a simulated clock, the ground station answering in MS "
        "(deterministic: the same flight on any machine; no link, MAVSDK or estimator)",
    )
    flights.add_argument(
        "--real-maps",
        default=str(REPO_ROOT.parent / "shared" / "data" / "real-maps"),
        help="flights: folder with intel.pgm and willow-full-0.05.pgm",
    )
    flights.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="MAP.yaml",
        help="flights: also fly windows cut from this ROS map_server map (its YAML file), world kind map_<name>; "
        "repeatable. With --map and no --kinds only these maps are flown",
    )
    from groundstation.evaluation import bench_link

    bench_link.add_arguments(parser)
    add_config_arguments(parser)


def options_from_args(args: argparse.Namespace):  # -> BenchOptions
    from groundstation.evaluation.bench_planners import BenchOptions

    total = args.scenes if args.scenes is not None else (2 if args.quick else 16)
    real = args.real_scenes if args.real_scenes is not None else total // 2
    if args.budgets:
        try:
            budgets = tuple(float(b) for b in args.budgets.split(","))
        except ValueError:
            raise UserError(f"--budgets {args.budgets!r}: expected seconds separated by commas, e.g. 2,5") from None
    else:
        budgets = (0.05, 0.1) if args.quick else (2.0, 5.0)
    return BenchOptions(
        synthetic_scenes=max(total - real, 0),
        real_scenes=real,
        workers=args.workers,
        budgets_s=budgets,
        tpl_time_limit_s=args.tpl_limit or (0.5 if args.quick else 2.0),
        max_k=args.max_k,
        repeats=args.repeats or (1 if args.quick else 3),
        torch_threads=args.torch_threads,
        seed=args.seed,
    )


def rerender(args: argparse.Namespace) -> int:
    """Tables and plot from an earlier bench.json (its 'result' part)."""
    import json

    from groundstation.evaluation import bench_report

    try:
        result = json.loads(Path(args.from_json).read_text())["result"]
        paths = bench_report.write_outputs(
            result, Path(args.out), bench_report.find_ablations(REPO_ROOT, args.ablations)
        )
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"--from-json {args.from_json}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(
            f"--from-json {args.from_json}: not a bench.json from `forkpath bench planners` ({exc})"
        ) from None
    print(paths["markdown"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def run_planners(args: argparse.Namespace) -> int:
    from groundstation.evaluation import bench_report

    if args.from_json:
        return rerender(args)
    from groundstation.datagen.dataset import DatasetError
    from groundstation.datagen.scenes import SceneError
    from groundstation.evaluation.bench_planners import BenchError, load_scenes, run_benchmark
    from groundstation.flight.planner import Planner
    from groundstation.models.checkpoints import CheckpointError

    cfg = config_from_args(args)
    opts = options_from_args(args)
    try:
        opts.check()
        # forkpath as it runs by default (planner.waypoints, planner.backend); --waypoints tsnet: the paper's
        planner = Planner(
            args.weights or cfg.planner.weights or None,
            cfg.planner.device,
            waypoints=args.waypoints or cfg.planner.waypoints,
            backend=cfg.planner.backend,
            threads=args.torch_threads,
            precision=cfg.planner.precision,
            smoothing=cfg.planner.smoothing,
        )
        data = args.data
        if data is None and (Path(cfg.train.data) / "manifest.json").is_file():
            data = cfg.train.data
        if data is not None and not (Path(data) / "manifest.json").is_file():
            raise UserError(f"--data {data}: no dataset there (missing manifest.json)")
        scenes = load_scenes(opts, data, planner.rows, planner.cols, planner.resolution_m)
        result = run_benchmark(planner, scenes, opts, show_progress=not args.no_progress)
        paths = bench_report.write_outputs(
            result, Path(args.out), bench_report.find_ablations(REPO_ROOT, args.ablations)
        )
    except (BenchError, CheckpointError, DatasetError, SceneError) as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"cannot write {args.out}: {exc}") from None
    print(paths["markdown"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def run_pytest_benchmarks() -> int:
    """`pytest -m bench --benchmark-enable` over the repo's tests; its table goes to stdout."""
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-m",
        "bench",
        "--benchmark-enable",
        "-q",
        "-p",
        "no:cacheprovider",
        str(REPO_ROOT / "tests"),
    ]
    print("$ " + " ".join(cmd), flush=True)
    returncode = run_in_foreground(cmd, REPO_ROOT)
    if returncode == 5:  # pytest: no tests collected
        print("no benchmarks collected")
        return 0
    return returncode


def run_latency(args: argparse.Namespace) -> int:
    """End-to-end latency (depth frame stamp -> first setpoint following a plan made from it) over one
    `forkpath demo` flight: four processes, real Zenoh on loopback, real MAVSDK. Target p95 <= 66 ms."""
    out = Path(args.out) / "latency"
    config = ["--config", args.config] if args.config else []  # the flight flown with the config given here
    cmd = [sys.executable, "-m", "common.cli", "demo", "--out", str(out), *config]
    for o in args.overrides:
        cmd += ["--set", o]
    print("$ " + " ".join(cmd), flush=True)
    returncode = run_in_foreground(cmd, REPO_ROOT)
    try:
        report = json.loads((out / "report.json").read_text())
        lat = report["latency_ms"]
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"the demo flight wrote no latency figures ({exc}); see {out}") from None
    print(
        f"end-to-end latency over {lat['n']} plans: median {lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms "
        f"(target p95 <= 66 ms: {'met' if lat['p95'] <= 66.0 else 'not met'})"
    )
    stages = report.get("latency_stages_ms", {})
    if stages:
        print(
            "  by stage, median / p95 ms: "
            + ", ".join(f"{k} {v['median']:g} / {v['p95']:g}" for k, v in stages.items())
        )
    return returncode


def run_tls(args: argparse.Namespace) -> int:
    from groundstation.evaluation.bench_tls import measure, report

    print(report(measure(n=20 if args.quick else 400)))
    return 0


def run_flights(args: argparse.Namespace) -> int:
    """Closed-loop flights over seeded worlds of every kind; exit 0 when every goal is met."""
    from groundstation.evaluation import bench_flights as bf

    out = Path(args.out) / "flights"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc}") from None
    if args.lockstep_ms is not None and not 0.0 <= args.lockstep_ms <= 5000.0:
        raise UserError(f"--lockstep-ms must be within 0-5000 ms, not {args.lockstep_ms:g}")
    overrides = list(args.overrides)
    worlds = {}
    if args.quick:
        quick = bf.quick_worlds()
        jobs = [
            bf.FlightJob(
                w.name,
                w.kind,
                w.seed or 0,
                str(out / w.name),
                120.0,
                tuple(overrides),
                args.real_maps,
                args.lockstep_ms,
            )
            for w in quick
        ]
        worlds = {w.name: w for w in quick}
    else:
        kinds = [k.strip() for k in args.kinds.split(",") if k.strip()] or ([] if args.map else list(bf.ALL_KINDS))
        try:
            jobs = bf.make_jobs(
                kinds,
                args.per_kind,
                args.seed,
                out,
                args.flight_timeout_s,
                overrides,
                Path(args.real_maps),
                args.lockstep_ms,
                args.map,
            )
        except bf.BenchFlightError as exc:
            raise UserError(str(exc)) from None
        if args.per_kind < 1 or args.workers < 1 or args.load < 0:
            raise UserError("--per-kind and --workers must be at least 1, --load at least 0")
    meta = {
        "command": "forkpath bench " + " ".join(sys.argv[2:]),
        "workers": args.workers,
        "load": args.load,
        "cpus": os.cpu_count(),
        "lockstep_ms": args.lockstep_ms,
    }
    t0 = time.monotonic()
    try:
        reports = bf.run_flights(jobs, args.workers, args.load, worlds, show_progress=not args.no_progress)
    except bf.FlightsStopped as stopped:
        # what was flown is written (marked stopped, of how many), then the command ends as the signal asks
        meta.update(wall_s=round(time.monotonic() - t0, 1), stopped=True, flights_planned=len(jobs))
        bf.write_outputs(stopped.reports, out, meta)
        print(f"stopped: wrote {len(stopped.reports)} of {len(jobs)} flights to {out / 'flights.json'}", flush=True)
        raise stopped.signal_exc from None
    meta["wall_s"] = round(time.monotonic() - t0, 1)
    text, summary = bf.write_outputs(reports, out, meta)
    print(text)
    print(f"wrote {out / 'flights.md'}, {out / 'flights.json'}, {out / 'contact_sheet.png'}")
    return 0 if all(summary["goals_met"].values()) else 1


def run(args: argparse.Namespace) -> int:
    if args.verb == "flights":
        return run_flights(args)
    if args.verb == "link":
        from groundstation.evaluation import bench_link

        return bench_link.run(args)
    if args.verb == "latency":
        return run_latency(args)
    if args.verb == "tls":
        return run_tls(args)
    code = run_planners(args)
    if args.verb == "all":
        code = run_latency(args) or code
        code = run_pytest_benchmarks() or code
    return code
