"""Child nodes: `forkpath` commands started as processes of their own and stopped by their own PID.

Used by the commands that run several nodes on one machine (`forkpath demo`, `forkpath replay --local`).
A child gets its own session (a Ctrl-C in the terminal reaches the parent, which stops its children in
order), writes its output to a log file, and is sent SIGTERM by the kernel if the parent dies without stopping
it (Linux PR_SET_PDEATHSIG), so no child outlives a killed parent.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, n_lines: int = 5) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n_lines:])
        except OSError:
            return ""


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A preexec_fn: SIGTERM this child when the parent dies; exit at once if it already has."""

    def setup() -> None:
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)

    return setup


def start_node(name: str, argv: list[str], log_path: Path, netns: str | None = None) -> Child:
    """Start `forkpath ARGV...` with this interpreter; its stdout and stderr go to log_path. With `netns`, the
    node runs in that network namespace (`ip netns exec`, which execs it: the PID is still the node's)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    wrapper = ["ip", "netns", "exec", netns] if netns else []
    with open(log_path, "wb") as fh:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(
            [*wrapper, sys.executable, "-m", "common.cli", *argv],
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_die_with_parent(os.getpid()),
        )
    return Child(name, proc, log_path)


def stop_nodes(children: list[Child], grace_s: float = 5.0) -> None:
    """SIGTERM every child still running, by its own PID; SIGKILL what is left after grace_s."""
    for c in children:
        if c.alive():
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


def pool_worker_ignores_ctrl_c() -> None:
    """Initializer of a process pool's workers. Ctrl-C goes to the terminal's whole process group, the workers too:
    only the parent handles it (stop_pool, then its own outputs), instead of every worker printing a traceback.
    SIGTERM, the parent's `Terminated` in a forked worker, is back to its default: stop_pool ends them with it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def stop_pool(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """Stop a process pool now, after Ctrl-C or SIGTERM: queued work is cancelled and the workers are terminated
    by their PIDs, instead of waiting for the tasks in progress (an OMPL plan, a datagen shard: seconds) when a
    stopped command has 2 s. The worker list is the executor's own (Python 3.11 has no public way to end them)."""
    workers = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for worker in workers:
        if worker.is_alive():
            worker.terminate()
    for worker in workers:
        worker.join(timeout=2.0)


def run_in_foreground(cmd: list[str], cwd: Path, grace_s: float = 30.0) -> int:
    """Run a command whose output goes to this terminal, and return its exit status. Stopped (Ctrl-C, SIGTERM),
    this process passes SIGTERM to the child by its PID and gives it `grace_s` to stop its own children and write
    its report (subprocess.run would SIGKILL it at once, losing both), then SIGKILL, then re-raises."""
    proc = subprocess.Popen(cmd, cwd=cwd, preexec_fn=_die_with_parent(os.getpid()))
    try:
        return proc.wait()
    except BaseException:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise
