"""`forkpath propose INPUT.npz --out OUT.npz`: batch inference with TPNet + TSNet.

INPUT holds `grids` (N, 4, H, W) uint8 (occupied, free, unknown, track; 0/1; the first three
one-hot) at the model's grid size and resolution. OUT gets `waypoints` (N, k, T, 2) float32 grid
cells (row, col) from the window's top-left corner, `scores` (N, k) float32 and `proposals`
(N, k, H, W) float16. `--describe` prints the model's grid size, resolution, k and T as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from common.cli import UserError, add_config_arguments, config_from_args
from common.config import WAYPOINT_MODES
from common.npz import NpzError, read_npz_array
from groundstation.models.checkpoints import CheckpointError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", nargs="?", metavar="INPUT.npz", help="file with a 'grids' array (N, 4, H, W) uint8")
    parser.add_argument("--out", metavar="OUT.npz", help="where to write waypoints, scores and proposals")
    parser.add_argument("--describe", action="store_true", help="print grid size, resolution, k and T as JSON and exit")
    parser.add_argument("--weights", help="weights directory or combined file (default: planner.weights, else shipped)")
    parser.add_argument(
        "--waypoints",
        choices=WAYPOINT_MODES,
        help="tsnet (the paper), checked (TSNet's, colliding ones replaced by geodesic) or geodesic "
        "(a shortest path to each proposal's far end); default: planner.waypoints",
    )
    parser.add_argument("--batch-size", type=int, default=32, help="grids per network call")
    add_config_arguments(parser)


MAX_INPUT_BYTES = 1 << 30  # 1 GiB of grids: 16,384 maps of 4 x 128 x 128


def read_grids(path: Path, rows: int, cols: int) -> np.ndarray:
    """grids (N, 4, rows, cols) uint8, its size checked before anything is inflated."""
    if not path.is_file():
        raise UserError(f"input not found: {path}")
    try:
        return read_npz_array(path, "grids", ("|u1",), 4, MAX_INPUT_BYTES, trailing_shape=(4, rows, cols))
    except NpzError as exc:
        raise UserError(f"{path}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    from groundstation.flight.planner import Planner, PlannerInputError  # torch only when needed

    cfg = config_from_args(args)
    try:
        # the command line's --weights and --waypoints, where given, over the configured ones
        flags = {"weights": args.weights, "waypoints": args.waypoints}
        planner = Planner.from_config(cfg, **{key: value for key, value in flags.items() if value})
    except (CheckpointError, ValueError, OSError) as exc:
        raise UserError(str(exc)) from exc
    if args.describe:
        print(json.dumps(planner.describe()))
        return 0
    if not args.input or not args.out:
        raise UserError("give INPUT.npz and --out OUT.npz (or --describe)")
    src, dst = Path(args.input), Path(args.out)
    if dst.resolve() == src.resolve():
        raise UserError("--out must not be the input file")
    if args.batch_size < 1:
        raise UserError("--batch-size must be >= 1")
    grids = read_grids(src, planner.rows, planner.cols)
    try:
        planner.check_grids(grids)
        parts = [planner.propose(grids[i : i + args.batch_size]) for i in range(0, max(1, len(grids)), args.batch_size)]
    except PlannerInputError as exc:
        raise UserError(f"{src}: {exc}") from exc
    waypoints, scores, proposals = (np.concatenate([p[j] for p in parts]) for j in range(3))
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp.npz")
    np.savez_compressed(tmp, waypoints=waypoints, scores=scores, proposals=proposals)
    os.replace(tmp, dst)
    print(json.dumps({"out": str(dst), "n": int(len(grids)), "k": planner.k, "T": planner.n_waypoints}))
    return 0
