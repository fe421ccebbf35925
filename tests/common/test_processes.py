"""Child nodes: started by their parent, stopped by PID, and never outliving a parent that dies."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from common.net import free_port, wait_until
from common.processes import start_node, stop_nodes


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0): it has exited
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split()[2] == "Z")


def _autopilot_argv() -> list[str]:
    return ["autopilot", "--onboard-port", str(free_port(socket.SOCK_DGRAM))]


def test_stop_nodes_ends_a_child_by_its_pid(tmp_path: Path) -> None:
    child = start_node("autopilot", _autopilot_argv(), tmp_path / "ap.log")
    time.sleep(2.0)
    assert child.alive(), child.log_tail()
    stop_nodes([child], grace_s=5.0)
    assert not child.alive() and child.proc.returncode is not None


def test_a_child_dies_with_a_killed_parent(tmp_path: Path) -> None:
    # the parent is SIGKILLed: it cannot stop its children itself; the kernel's parent-death signal must
    parent_code = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from common.processes import start_node
        child = start_node("autopilot", {_autopilot_argv()!r}, Path({str(tmp_path / "ap.log")!r}))
        print(child.proc.pid, flush=True)
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())
        assert wait_until(lambda: _alive(child_pid), 5.0)
        time.sleep(1.0)  # the child is past its start-up
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert wait_until(lambda: not _alive(child_pid), 10.0), "the child outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.wait()


FOREGROUND_PARENT = """
import sys
from pathlib import Path
from common.cli import Terminated, _raise_terminated
import signal
signal.signal(signal.SIGTERM, _raise_terminated)
from common.processes import run_in_foreground
child = [sys.executable, "-c", '''
import signal, sys, time
from pathlib import Path
def done(*_):
    Path(sys.argv[1]).write_text("report written")
    sys.exit(143)
signal.signal(signal.SIGTERM, done)
print("child ready", flush=True)
time.sleep(60)
''', sys.argv[1]]
try:
    run_in_foreground(child, Path.cwd(), grace_s=10.0)
except Terminated:
    sys.exit(143)
"""


def test_a_foreground_command_stopped_passes_sigterm_on_and_waits_for_its_report(tmp_path: Path) -> None:
    """`forkpath bench latency` runs the demo in the foreground: SIGTERM to the bench must reach the demo as SIGTERM
    (it stops its nodes and writes its report), not as subprocess.run's SIGKILL."""
    report = tmp_path / "report.txt"
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    parent = subprocess.Popen(
        [sys.executable, "-c", FOREGROUND_PARENT, str(report)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert parent.stdout is not None and parent.stdout.readline().strip() == "child ready"
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=20) == 143
        assert report.read_text() == "report written"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
