import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli import COMMANDS, UserError, main, parse_route

ROOT = Path(__file__).resolve().parents[2]


def child_env() -> dict[str, str]:
    """The environment of a child Python process: this checkout first on its path."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def test_top_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_unknown_command():
    with pytest.raises(SystemExit):
        main(["fly-to-the-moon"])


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_has_help(name):
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", name, "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert f"forkpath {name}" in proc.stdout


def test_bad_config_is_one_line_error():
    proc = subprocess.run(
        [sys.executable, "-m", "common.cli", "groundstation", "--set", "map.rows=abc", "--print-config"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "map.rows: expected int" in proc.stderr


def test_parse_route():
    assert parse_route("left, straight,right") == ["left", "straight", "right"]
    with pytest.raises(UserError, match="route choices"):
        parse_route("left,up")
    assert parse_route("") == [] and parse_route(None) == []


def test_python_m_common_cli_prints_user_errors_as_one_line(tmp_path):
    """`python -m common.cli` (how nodes start their children) ran cli.py twice, as __main__ and as common.cli:
    the commands raised common.cli.UserError, main caught __main__.UserError, and a bad input was a traceback."""

    done = subprocess.run(
        [sys.executable, "-m", "common.cli", "replay", str(tmp_path / "missing.db3"), "--no-send"],
        capture_output=True,
        text=True,
        timeout=120,
        env=child_env(),
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    want = f"forkpath replay: error: recording not found: {tmp_path / 'missing.db3'}"
    assert done.stderr.strip().splitlines()[-1] == want


TEARDOWN_CHILD = """
import atexit, gc, sys
import common.cli as cli
held = open(sys.argv[1], "w")
held.write("written when freed")  # never closed: its buffer reaches the file only when the teardown frees it
atexit.register(lambda: print("frozen", gc.get_freeze_count(), flush=True))
sys.argv = ["forkpath", "--help"]
sys.exit(cli.main())
"""


def test_a_command_that_ends_leaves_its_objects_out_of_the_last_collections(tmp_path):
    """The teardown of a node holding torch and OpenVINO spent ~1 s collecting their objects (a ground station took
    up to 1.7 s to stop on SIGTERM, against a 2 s rule): they are frozen when the command ends, and the teardown still
    frees what is left (a file never closed is still written)."""

    out = tmp_path / "held.txt"
    done = subprocess.run(
        [sys.executable, "-c", TEARDOWN_CHILD, str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        env=child_env(),
    )
    assert done.returncode == 0, done.stderr
    frozen = [int(line.split()[1]) for line in done.stdout.splitlines() if line.startswith("frozen")]
    assert frozen and frozen[0] > 1000, done.stdout[-500:]
    assert out.read_text() == "written when freed"


def test_a_command_that_loaded_ompl_ends_without_a_leak_report(tmp_path):
    """OMPL's bindings (nanobind) report every object of theirs still alive at their teardown: frozen cycles would
    make `bench planners` and `datagen` end on a 1600-line leak report. With OMPL loaded the teardown collects."""

    child = "import groundstation.datagen.ompl_planners\n" + TEARDOWN_CHILD
    done = subprocess.run(
        [sys.executable, "-c", child, str(tmp_path / "held.txt")],
        capture_output=True,
        text=True,
        timeout=60,
        env=child_env(),
    )
    assert done.returncode == 0, done.stderr
    assert "leaked" not in done.stderr, done.stderr[:2000]
    assert "frozen 0" in done.stdout


def test_signals_deferred_holds_a_signal_until_the_block_is_done():
    import signal

    from common.cli import signals_deferred

    steps = []
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # an in-process node may have set its own
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_deferred():
                os.kill(os.getpid(), signal.SIGINT)
                steps.append("the block went on")  # a KeyboardInterrupt here would have cut the output short
            steps.append("never: the signal takes effect as the block ends")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is back
    finally:
        signal.signal(signal.SIGINT, before)
    assert steps == ["the block went on"]


EXIT_AT_ONCE_CHILD = """
import sys, time
import common.cli as cli
cli._own_process = True  # as main() sets it for `forkpath ...`
out = sys.argv[1]
with cli.signals_exit_at_once(lambda: open(out, "w").write("finalised")):
    print("loading", flush=True)
    while True:
        time.sleep(0.01)  # the native libraries' imports and loads, where no exception may be raised
"""


@pytest.mark.parametrize("signame,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_in_a_start_up_finalises_and_exits_at_once(tmp_path, signame, code):
    """A signal raised as KeyboardInterrupt inside a C++ callback once aborted the ground station (exit -6)."""
    import signal
    import time

    out = tmp_path / "out"
    child = subprocess.Popen(
        [sys.executable, "-c", EXIT_AT_ONCE_CHILD, str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    assert child.stdout is not None and child.stdout.readline() == "loading\n"
    t0 = time.monotonic()
    child.send_signal(getattr(signal, signame))
    rc = child.wait(timeout=10)
    assert rc == code and time.monotonic() - t0 < 2.0, (rc, child.stderr.read() if child.stderr else "")
    assert out.read_text() == "finalised"


def test_signals_exit_at_once_leaves_an_in_process_command_alone():
    """main(argv) from a test: the signal raises as usual and the handler is put back."""
    import signal

    from common.cli import signals_exit_at_once

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_exit_at_once(lambda: pytest.fail("not finalised in-process")):
                os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


def test_an_interrupt_behind_another_error_is_still_the_interrupt():
    """A signal inside an import comes out as ImportError("initialization failed") caused by KeyboardInterrupt."""
    from common.cli import Terminated, _interrupt_behind

    try:
        try:
            raise Terminated
        except Terminated as inner:
            raise ImportError("initialization failed") from inner
    except ImportError as exc:
        assert isinstance(_interrupt_behind(exc), Terminated)
    assert _interrupt_behind(ValueError("a real error")) is None


STORM_CHILD = """
import threading, time
from common.cli import stop_on_signals
stop = stop_on_signals()
wake = threading.Condition()
print("ready", flush=True)
while not stop.is_set():  # a node's main loop: waiting on a queue's condition, as the ground station does
    with wake:
        wake.wait(0.001)
end = time.monotonic() + 1.0
while time.monotonic() < end:  # shutting down takes a while (threads joined, the transport closed)
    stop.wait(0.001)
print("stopped", flush=True)
"""


def test_a_burst_of_signals_stops_a_node_instead_of_deadlocking_it():
    """The demo's SIGTERM, the kernel's parent-death SIGTERM and an operator's Ctrl-C can come together: a handler that
    sets the stop event itself can be interrupted inside the event's lock by the next signal, whose handler then waits
    for that lock forever (the ground station hung so, orphaned, after its parent was killed)."""
    import signal
    import time

    env = child_env()
    for _ in range(3):
        child = subprocess.Popen([sys.executable, "-c", STORM_CHILD], stdout=subprocess.PIPE, text=True, env=env)
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline and child.poll() is None:
                for _ in range(50):
                    os.kill(child.pid, signal.SIGTERM)
            out, _ = child.communicate(timeout=10)  # deadlocked, it never ends
            assert "stopped" in out  # (a signal after its loop ended may still kill it as it exits)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
