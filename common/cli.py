"""The `forkpath` command line: one entry point, one module per subcommand.

Each subcommand module exposes `add_arguments(parser)` and `run(args) -> int`. Modules are imported
only when their subcommand runs, so `forkpath --help` stays fast and a broken optional dependency in
one node never breaks another. Errors that are the user's (bad config, bad input file, missing
weights) are raised as `UserError` (or `ConfigError`) and printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import atexit
import gc
import importlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from typing import cast

from common.config import Config, ConfigError, dump_config, load_config
from common.messages import ROUTE_CHOICES, RouteChoice

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sim.demo", "simulated indoor flight: autopilot, sim, onboard and ground station, then a report"),
    "onboard": ("onboard.node", "drone node: depth + pose -> map over Zenoh, pilot streaming offboard setpoints"),
    "groundstation": (
        "groundstation.flight.node",
        "ground station: maps in, TPNet + TSNet, k proposals and the choice out",
    ),
    "preflight": (
        "onboard.preflight",
        "on the drone: camera, VIO, EV fusion, PX4 parameters, link, battery; exit 1 on a failure",
    ),
    "autopilot": ("sim.autopilot_node", "PX4-like mock autopilot over MAVLink (for MAVSDK, QGroundControl)"),
    "sim": ("sim.sim_node", "simulator: worlds, simulated depth camera and VIO, recording RealSense logs"),
    "replay": ("onboard.replay", "dry-run the mapper (and planner) over a recorded depth log + TUM poses"),
    "datagen": (
        "groundstation.datagen.generate",
        "make training scenes with ground-truth paths (OMPL RRT* or geodesic)",
    ),
    "train": ("groundstation.training.train", "train TPNet or TSNet"),
    "propose": ("groundstation.evaluation.propose", "batch inference: grids .npz in, k waypoint lists .npz out"),
    "export": ("groundstation.flight.export", "export TPNet + TSNet to ONNX and OpenVINO IR (the planner's cache)"),
    "eval": ("groundstation.evaluation.evaluate", "quality metrics on the synthetic test split and the real maps"),
    "keys": ("common.keys", "certificates for the secure link: keys init DIR, keys add drone2 --dir DIR"),
    "bench": ("groundstation.evaluation.bench", "benchmarks: planners vs OMPL, mapping cost, latency"),
}


class UserError(Exception):
    """An error caused by the user's input; printed as one line without a traceback."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread the way Ctrl-C raises KeyboardInterrupt, so that a command's cleanup
    (stopping its children, finalising its outputs) runs for either signal. Exit status 143."""


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
_own_process = False  # set by main() when it runs the process's own command line, so it may end the process


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The config flags every node shares."""
    parser.add_argument("--config", metavar="FILE.toml", help="config file (TOML); defaults are built in")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config value, e.g. --set map.resolution_m=0.1 (repeatable)",
    )
    parser.add_argument("--print-config", action="store_true", help="print the effective config and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def config_from_args(args: argparse.Namespace) -> Config:
    """Load the config named by the shared flags (raises ConfigError)."""
    return load_config(getattr(args, "config", None), getattr(args, "overrides", []))


def parse_route(text: str | None) -> list[RouteChoice]:
    """A route flag, e.g. 'left, straight,right' -> ['left', 'straight', 'right'] (empty: no route)."""
    words = [c.strip() for c in (text or "").split(",") if c.strip()]
    bad = [c for c in words if c not in ROUTE_CHOICES]
    if bad:
        raise UserError(f"route choices must be {', '.join(ROUTE_CHOICES)}; got {', '.join(bad)}")
    return [cast(RouteChoice, w) for w in words]


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so nodes shut down cleanly when the demo or a user stops them.
    (Commands that do not call this get KeyboardInterrupt or `Terminated` raised instead.)

    The handler takes no lock: it writes a byte to a pipe, and a thread waiting on the pipe sets the event. A
    handler that set the event itself could be interrupted inside the event's lock by the next signal (the demo's
    SIGTERM, the kernel's parent-death SIGTERM and a Ctrl-C often come together), whose handler then waited for
    that lock forever: the node hung instead of stopping. After the first signal the rest are ignored (a flood of
    them would otherwise nest handler in handler until the recursion limit)."""
    stop = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # a flood of signals fills the pipe; the first byte is all that counts

    def wait_for_signal() -> None:
        os.read(read_fd, 1)
        stop.set()

    def on_signal(signum: int, frame: object) -> None:
        for sig in _STOP_SIGNALS:  # the stop is under way: later signals are not let in to nest inside this one
            signal.signal(sig, signal.SIG_IGN)
        with suppress(BlockingIOError):
            os.write(write_fd, b"\0")

    threading.Thread(target=wait_for_signal, name="stop-on-signals", daemon=True).start()
    for sig in _STOP_SIGNALS:
        signal.signal(sig, on_signal)
    return stop


@contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block ends, then take effect as usual: for finalising an output (a
    summary, a recording's index) that a second Ctrl-C must not cut in half. Only the main thread gets signals;
    elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, _frame: pending.append(signum)) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if pending:
            signal.raise_signal(pending[0])  # to the handler the block had: KeyboardInterrupt, Terminated, a stop


@contextmanager
def signals_exit_at_once(finalise: Callable[[], None] | None = None) -> Iterator[None]:
    """For a start-up spent in native libraries (importing torch, loading OpenVINO models): SIGINT or SIGTERM there
    finalises the outputs and ends the process at once, 130 or 143. A KeyboardInterrupt raised instead can land in
    a Python callback that C++ code made, and crossing such a frame aborts the process (pybind11's `terminate
    called ... error_already_set`, exit -6) with its outputs unfinished. Only in the main thread of the process's
    own command; elsewhere, and while a thread that is not a daemon runs, signals raise as usual."""
    if not _own_process or threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, frame: object) -> None:
        for sig in _STOP_SIGNALS:  # one stop: a second Ctrl-C must not cut the finalising in half
            signal.signal(sig, signal.SIG_IGN)
        if finalise is not None:
            finalise()
        _exit_now(_EXIT_CODES[signal.Signals(signum)])
        raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt  # a thread still runs: the usual way

    previous = {sig: signal.signal(sig, on_signal) for sig in _STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="forkpath",
        description="Learned diverse trajectory proposals (TPNet + TSNet) for indoor drones.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n"
        + "\n".join(f"  {n:<14} {h}" for n, (_, h) in COMMANDS.items())
        + "\n\nRun `forkpath COMMAND --help` for a command's options.",
    )
    parser.add_argument("command", nargs="?", choices=list(COMMANDS), metavar="COMMAND")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. SIGTERM raises `Terminated` in the main thread from the start (signals reach only the main
    thread; tests call main() from others), so a signal at any moment, even while a command's modules import,
    ends in its cleanup and exit status 130 (SIGINT) or 143 (SIGTERM), never a traceback."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)
    global _own_process
    program = argv is None  # the process's own command line: `forkpath ...`, `python -m common.cli ...`
    _own_process = program
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv[0] if argv else ""
    try:
        code = _run_command(argv)
        if program and threading.current_thread() is threading.main_thread():
            # done, its outputs final: the interpreter's teardown puts the default handlers back, and a Ctrl-C
            # then would only turn exit 0 into a death by SIGINT
            for sig in _STOP_SIGNALS:
                signal.signal(sig, signal.SIG_IGN)
        return code
    except (UserError, ConfigError) as exc:
        print(f"forkpath {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        code = 143 if isinstance(exc, Terminated) else 130
    except Exception as exc:
        # a signal inside an import or a library's callback comes out as another error (ImportError
        # "initialization failed", matplotlib's KeyError ...) with the interrupt as its cause: still the signal
        interrupt = _interrupt_behind(exc)
        if interrupt is None:
            raise
        code = 143 if isinstance(interrupt, Terminated) else 130
    finally:
        if program:  # however it ended, but for _exit_now, which skips the teardown
            _teardown_without_collection()
    if program:
        _exit_now(code)
    return code


# Extensions built with nanobind check at their own teardown that every object they made was freed, and print a
# leak report for each one a frozen cycle still holds: with one of them loaded, the teardown keeps its collections.
LEAK_CHECKED_EXTENSIONS = ("ompl",)


def _teardown_without_collection() -> None:
    """Leave every object alive now out of the interpreter's last garbage collections. A node that loaded torch and
    OpenVINO holds ~270 k objects, and the teardown's collections walk all of them: most of a ground station's time
    to end after SIGTERM (docs/running.md, "Stopping"). The teardown still frees every object and runs its finaliser
    (a file left open is flushed and closed); only reference cycles that nothing holds are left to the OS."""
    if any(name in sys.modules for name in LEAK_CHECKED_EXTENSIONS):
        return
    gc.freeze()


def _exit_now(code: int) -> None:
    """End the process after a signal, once the command has finished its outputs: exit handlers run, streams are
    flushed, the interpreter's teardown is skipped (freeing open3d, matplotlib and torch takes up to a second on a
    loaded machine, and a stopped command has 2 s). Not while a thread that is not a daemon still runs: the
    normal exit waits for it."""
    if any(t is not threading.current_thread() and not t.daemon for t in threading.enumerate()):
        return
    atexit._run_exitfuncs()  # logging's shutdown among them
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def _interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (or Terminated) among an exception's causes and contexts, if there is one."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return cause
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return None


def _run_command(argv: list[str]) -> int:
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r}")
    module_name, help_text = COMMANDS[name]
    try:
        with signals_exit_at_once():  # a command's imports (torch, open3d) are native code; nothing to finalise yet
            module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            print(f"forkpath {name}: not available in this build", file=sys.stderr)
            return 2
        raise
    parser = argparse.ArgumentParser(prog=f"forkpath {name}", description=help_text)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if getattr(args, "print_config", False):
        print(dump_config(config_from_args(args)))
        return 0
    return int(module.run(args) or 0)


if __name__ == "__main__":
    # `python -m common.cli` runs this file as __main__; the commands import common.cli. Calling that module's
    # main keeps one UserError and one Terminated class, so their errors and signals are caught, not tracebacks.
    from common.cli import main as _main

    sys.exit(_main())
