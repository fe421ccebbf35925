"""`forkpath export [--weights W]`: export TPNet and TSNet to ONNX and OpenVINO IR ahead of time.

The planner's OpenVINO backend makes the same exports on first use (`groundstation.models.runtime`); this
command makes them now, e.g. while building a ground station image, and prints where they are as JSON:
{"weights": ..., "exports": {name: {"onnx": path, "ir": path}}}. The files are cached beside the weights,
keyed by a hash of each checkpoint, or under the user's cache directory where that is read-only.
"""

from __future__ import annotations

import argparse
import json

from common.cli import UserError, add_config_arguments, config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--weights", help="weights directory or combined file (default: planner.weights, else shipped)")
    parser.add_argument("--tpnet", help="a TPNet checkpoint to export instead of the one in the weights")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from groundstation.flight.planner import Planner
    from groundstation.models.checkpoints import CheckpointError
    from groundstation.models.runtime import OpenVinoBackend

    cfg = config_from_args(args)
    try:
        planner = Planner(args.weights or cfg.planner.weights or None, tpnet=args.tpnet, backend="openvino")
    except (CheckpointError, OSError) as exc:
        raise UserError(str(exc)) from exc
    backend = planner.backend
    assert isinstance(backend, OpenVinoBackend)
    exports = {
        n: {"onnx": str(e.onnx) if e.onnx else None, "ir": str(e.ir)} for n, e in sorted(backend.exports.items())
    }
    print(json.dumps({"weights": planner.source, "exports": exports}))
    return 0
