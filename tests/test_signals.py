"""Every command ends cleanly on a signal: Ctrl-C (SIGINT to its process group, as a terminal sends it) and
SIGTERM (to its PID, as `kill`, systemd or a parent node send it).

Each case starts the command as a real process (`python -m common.cli ...`), waits until it is doing its work,
sends the signal and checks: it exits within STOP_S with its status by convention (0 for a node whose normal end
is being stopped; 130 / 143 for a batch command cut short), writes no traceback, leaves no process of its own
behind (every descendant, by PID), and leaves its outputs finished and readable.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import pytest

from common.net import free_port

ROOT = Path(__file__).resolve().parents[1]
STOP_S = 2.0  # the rule: from the signal to the exit, on an idle machine


def stop_limit_s(base_s: float = STOP_S) -> float:
    """The work after a signal (closing files, drawing a mosaic, stopping children) needs the CPU: on a machine
    busier than one runnable process per core the limit grows with the load (1-minute load average per core)."""
    return base_s * max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


SIGNALS = [signal.SIGINT, signal.SIGTERM]


@dataclass
class Running:
    proc: subprocess.Popen[bytes]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace")


@dataclass
class Stopped:
    rc: int
    seconds: float
    log: str
    descendants: list[int]


def _env() -> dict[str, str]:
    """This checkout first on the path (the commands run from the test's folder)."""
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=path)


def start(tmp_path: Path, argv: list[str], name: str = "cmd") -> Running:
    """`forkpath ARGV` in a session of its own (its own process group, like a job in a terminal)."""
    log = tmp_path / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "common.cli", *argv],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
            env=_env(),
            start_new_session=True,
        )
    return Running(proc, log)


def wait_for(run: Running, ready: Callable[[], bool], timeout_s: float = 60.0) -> None:
    """Until `ready()` (the command is doing its work); fails with the end of its log if it ends first."""
    end = time.monotonic() + timeout_s
    while not ready():
        if run.proc.poll() is not None:
            pytest.fail(f"ended before it was stopped (rc {run.proc.returncode}):\n{run.text()[-3000:]}")
        if time.monotonic() > end:
            run.proc.kill()
            pytest.fail(f"not ready within {timeout_s} s:\n{run.text()[-3000:]}")
        time.sleep(0.05)


def logged(run: Running, pattern: str) -> Callable[[], bool]:
    return lambda: re.search(pattern, run.text()) is not None


def interrupt(run: Running, sig: signal.Signals, wait_s: float = 60.0) -> Stopped:
    """Send `sig` (SIGINT to the process group, SIGTERM to the PID) and wait for the exit."""
    kids = [p.pid for p in psutil.Process(run.proc.pid).children(recursive=True)]
    t0 = time.monotonic()
    if sig == signal.SIGINT:
        os.killpg(run.proc.pid, sig)  # Ctrl-C: the whole foreground group
    else:
        run.proc.send_signal(sig)
    try:
        rc = run.proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        run.proc.kill()
        run.proc.wait()
        pytest.fail(f"still running {wait_s} s after {sig.name}:\n{run.text()[-3000:]}")
    seconds = time.monotonic() - t0
    return Stopped(rc, seconds, run.text(), kids)


def alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def check_clean(s: Stopped, sig: signal.Signals, by_signal: bool, stop_s: float = STOP_S) -> None:
    """Exit status by convention, within stop_s (see stop_limit_s), no traceback, no process left (each
    descendant by PID)."""
    stop_s = stop_limit_s(stop_s)
    want = ({signal.SIGINT: 130, signal.SIGTERM: 143}[sig],) if by_signal else (0,)
    assert s.rc in want, f"{sig.name}: exit {s.rc}, wanted {want}:\n{s.log[-3000:]}"
    assert s.seconds <= stop_s, f"{sig.name}: took {s.seconds:.2f} s to stop (at most {stop_s}):\n{s.log[-2000:]}"
    assert "Traceback" not in s.log and "FATAL" not in s.log, s.log[-3000:]
    time.sleep(0.2)  # a child's last moment after its parent has gone
    left = [pid for pid in s.descendants if alive(pid)]
    assert not left, f"{sig.name}: processes left behind: {left}"


@pytest.fixture(params=SIGNALS, ids=lambda s: s.name)
def sig(request: pytest.FixtureRequest) -> signal.Signals:
    return request.param


def _udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def _loopback(port: int, listen: bool) -> list[str]:
    key = "transport.listen" if listen else "transport.connect"
    return ["--set", f'{key}=["tcp/127.0.0.1:{port}"]']


# --------------------------------------------------------------------------- nodes: a signal is their normal end


def test_autopilot(tmp_path: Path, sig: signal.Signals) -> None:
    run = start(tmp_path, ["autopilot", "--onboard-port", str(_udp_port()), *_loopback(free_port(), True)])
    wait_for(run, logged(run, "autopilot up"))
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=False)
    assert "autopilot stopped" in s.log


@pytest.fixture(scope="module")
def wall_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real recording (424 x 240, 300 frames of a wall ~2 m ahead, 10 s at 30 Hz) and its poses, standing still."""
    from common.realsense import Intrinsics, write_recording
    from common.tum import write_tum

    folder = tmp_path_factory.mktemp("wall")
    f = 424 / 2 / np.tan(np.radians(43.5))
    intr = Intrinsics(424, 240, f, f, 211.5, 119.5, 0.001)
    rng = np.random.default_rng(1)
    stamps = [1_000_000_000 + round(k * 1e9 / 30) for k in range(300)]
    frames = [(s, (2000 + rng.integers(-5, 6, (240, 424))).astype(np.uint16)) for s in stamps]
    write_recording(folder / "wall.db3", frames, intr)
    pose_stamps = np.arange(stamps[0] - 10_000_000, stamps[-1] + 20_000_000, 10_000_000, dtype=np.int64)
    n = len(pose_stamps)
    write_tum(folder / "wall.tum", pose_stamps, np.tile([0.0, 0.0, -1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)))
    return folder / "wall.db3"


def test_onboard(tmp_path: Path, sig: signal.Signals, wall_log: Path) -> None:
    summary = tmp_path / "summary.json"
    argv = ["onboard", "--depth", "playback", "--log", str(wall_log), "--realtime", "--poses", "tum"]
    argv += ["--tum", str(wall_log.with_suffix(".tum")), "--summary", str(summary), *_loopback(free_port(), True)]
    run = start(tmp_path, argv)
    wait_for(run, logged(run, "onboard: playback depth"))
    time.sleep(1.0)  # mapping and publishing
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=False)
    counters = json.loads(summary.read_text())["mapping_counters"]
    assert counters["frames_read"] > 0, counters


@contextlib.contextmanager
def true_state(port: int) -> Iterator[None]:
    """The mock autopilot's part for `sim run`: a true state on sim/state at 50 Hz (hovering 1 m up in
    test_room, looking north at its pillar, box and wall), from a peer listening on `port`."""
    from common.config import TransportConfig
    from common.messages import SIM_STATE, Header, VehicleState
    from common.transport import Transport

    done = threading.Event()
    with Transport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])) as transport:

        def publish() -> None:
            seq = 0
            while not done.wait(0.02):
                seq += 1
                stamp = 1_000_000_000 + seq * 20_000_000
                pos, vel, q = np.array([0.5, 0.0, -1.0]), np.zeros(3), np.array([1.0, 0, 0, 0])
                transport.publish(SIM_STATE, VehicleState(Header("drone1", seq, stamp), pos, vel, q))

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            yield
        finally:
            done.set()
            thread.join()


def test_sim_run_with_a_recording_finishes_the_recording(tmp_path: Path, sig: signal.Signals) -> None:
    """A flight recorded by `sim run --record` and stopped by a signal is a whole recording: replay reads it."""
    from common.realsense import Playback

    port = free_port()
    rec = tmp_path / "flight"
    argv = ["sim", "run", "--world", "test_room", "--record", str(rec), *_loopback(port, False)]
    argv += ["--set", "camera.width_px=424", "--set", "camera.height_px=240"]
    with true_state(port):
        run = start(tmp_path, argv)
        wait_for(run, logged(run, "simulating test_room"))
        time.sleep(2.0)  # frames rendered and recorded
        s = interrupt(run, sig)
    check_clean(s, sig, by_signal=False)
    meta = json.loads((rec / "meta.json").read_text())
    assert meta["frames"] > 5 and meta["poses"] > 20, meta
    with Playback(rec / "depth.db3") as pb:
        assert sum(1 for _ in pb) == meta["frames"] == pb.frames_expected
    assert all((rec / name).is_file() for name in ("vio.tum", "truth.tum", "world.yaml"))
    out = tmp_path / "replayed"
    done = _replay(rec, out)
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads((out / "summary.json").read_text())["counters"]["frames_mapped"] > 0


def _replay(folder: Path, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "common.cli", "replay", str(folder), "--out", str(out), "--no-send"],
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(),
    )


# --------------------------------------------------------------------------- batch commands: cut short, 130 / 143


def test_sim_record_leaves_a_whole_shorter_recording(tmp_path: Path, sig: signal.Signals) -> None:
    from common.realsense import Playback

    rec = tmp_path / "rec"
    argv = ["sim", "record", "--out", str(rec), "--world", "test_room"]
    argv += ["--set", "camera.width_px=424", "--set", "camera.height_px=240"]
    run = start(tmp_path, argv)
    wait_for(run, logged(run, r"depth frames: .*\| (\d\d+)/"))  # ten frames or more recorded
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)
    meta = json.loads((rec / "meta.json").read_text())
    assert meta["interrupted"] and meta["frames"] >= 10, meta
    with Playback(rec / "depth.db3") as pb:
        assert sum(1 for _ in pb) == meta["frames"] == pb.frames_expected
    done = _replay(rec, tmp_path / "replayed")
    assert done.returncode == 0, done.stdout + done.stderr


def test_replay_writes_what_was_mapped(tmp_path: Path, sig: signal.Signals, wall_log: Path) -> None:
    """It once aborted on Ctrl-C (SIGABRT, "exception not rethrown": pyrealsense2's playback thread at exit) and
    left no summary.json on SIGTERM."""
    out = tmp_path / "out"
    run = start(tmp_path, ["replay", str(wall_log), "--out", str(out), "--no-send", "--every", "5"])
    wait_for(run, lambda: (out / "maps" / "000005.npz").exists())
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)
    summary = json.loads((out / "summary.json").read_text())
    c = summary["counters"]
    assert summary["interrupted"] and 5 <= c["frames_mapped"] < 300, c
    assert summary["notes"][0].startswith(f"interrupted ({sig.name})"), summary["notes"]
    maps = sorted((out / "maps").glob("*.npz"))
    assert len(maps) == c["frames_mapped"] and all(np.load(m)["grid"].shape == (4, 128, 128) for m in maps)
    assert np.load(out / "mosaic.npz")["occupied"].any() and (out / "mosaic.png").stat().st_size > 1000


def test_replay_a_second_signal_does_not_cut_the_outputs_short(tmp_path: Path, wall_log: Path) -> None:
    """An impatient user: SIGTERM, then Ctrl-C at once while the mosaic and summary are being written."""
    out = tmp_path / "out"
    run = start(tmp_path, ["replay", str(wall_log), "--out", str(out), "--no-send", "--every", "5"])
    wait_for(run, lambda: (out / "maps" / "000005.npz").exists())
    run.proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    s = interrupt(run, signal.SIGINT)
    assert s.rc in (130, 143) and "Traceback" not in s.log, s.log[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["counters"]["frames_mapped"] >= 5
    assert np.load(out / "mosaic.npz")["occupied"].any()


@pytest.mark.slow  # the ground station child loads torch and its weights (~20 s here)
def test_replay_local_stops_its_ground_station(tmp_path: Path, wall_log: Path) -> None:
    out = tmp_path / "out"
    run = start(tmp_path, ["replay", str(wall_log), "--out", str(out), "--local", "--every", "0"])
    wait_for(run, lambda: (out / "maps" / "000003.npz").exists(), timeout_s=180)
    s = interrupt(run, signal.SIGTERM)
    assert len(s.descendants) >= 1  # the ground station
    check_clean(s, signal.SIGTERM, by_signal=True)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["mode"] == "local" and summary["counters"]["frames_mapped"] >= 3


def check_rrd(path: Path) -> None:
    """A whole rerun recording, read by rerun's own reader: one recording store and its footer (a file cut short
    reads with a 'no footer' warning)."""
    import warnings

    import rerun as rr

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        recordings = rr.chunk.RrdReader(path).recordings()
    assert [r.application_id for r in recordings] == ["forkpath"], recordings
    assert not [w for w in caught if "footer" in str(w.message)], [str(w.message) for w in caught]


@pytest.mark.parametrize("after_s", [0.5, 2.0], ids=["importing", "loading"])
def test_groundstation_during_its_start_up_still_writes_its_rrd(
    tmp_path: Path, sig: signal.Signals, after_s: float
) -> None:
    """Stopped while torch and OpenVINO import or the weights load (~3 s): the .rrd it was asked for exists and is
    whole (once, there was none), and the process ends by its own exit (once, a KeyboardInterrupt inside a C++
    callback aborted it: exit -6)."""
    rrd = tmp_path / "gs.rrd"
    run = start(tmp_path, ["groundstation", "--rrd", str(rrd), *_loopback(free_port(), True)])
    wait_for(run, rrd.exists)
    time.sleep(after_s)
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)
    check_rrd(rrd)


@pytest.mark.slow  # the ground station's start-up, ~20 s here
def test_groundstation_planning(tmp_path: Path, sig: signal.Signals) -> None:
    rrd = tmp_path / "gs.rrd"
    run = start(tmp_path, ["groundstation", "--rrd", str(rrd), *_loopback(free_port(), True)])
    wait_for(run, logged(run, "ground station planning"), timeout_s=180)
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=False)
    assert "counters:" in s.log
    check_rrd(rrd)


def check_dataset(root: Path) -> dict[str, object]:
    """Every shard the manifest lists exists and reads; nothing half-written is left."""
    from groundstation.datagen.dataset import read_manifest, read_shard

    manifest = read_manifest(root)
    for entry in manifest["shards"]:
        assert read_shard(root / entry["name"])["grids"].shape[0] == entry["n"]
    assert not [p.name for p in root.iterdir() if ".tmp" in p.name], list(root.iterdir())
    return manifest


@pytest.mark.slow  # generating, then resuming (~20 s on a loaded machine)
def test_datagen_keeps_a_resumable_dataset(tmp_path: Path, sig: signal.Signals) -> None:
    root = tmp_path / "data"
    argv = ["datagen", "--out", str(root), "--scenes", "48", "--shard-size", "4", "--workers", "2"]
    argv += ["--sensor", "visibility", "--labeller", "geodesic", "--no-progress"]
    run = start(tmp_path, argv)
    wait_for(run, lambda: len(list(root.glob("shard-*.npz"))) >= 3)
    s = interrupt(run, sig)
    assert len(s.descendants) >= 2  # the worker processes
    check_clean(s, sig, by_signal=True)
    manifest = check_dataset(root)
    on_disk = sorted(p.name for p in root.glob("shard-*.npz"))
    assert on_disk == [e["name"] for e in manifest["shards"]]  # a shard is on disk once the manifest lists it
    assert 2 <= len(on_disk) < 12 and not manifest["complete"], on_disk
    done = subprocess.run([sys.executable, "-m", "common.cli", *argv], capture_output=True, text=True, env=_env())
    assert done.returncode == 0, done.stderr[-2000:]
    manifest = check_dataset(root)
    assert manifest["complete"] and len(manifest["shards"]) == 12


@pytest.mark.slow  # torch, then an epoch before the signal (~25 s on a loaded machine)
def test_train_saves_a_checkpoint_of_every_step_done(tmp_path: Path, sig: signal.Signals) -> None:
    """last.pt is otherwise written once a minute and at epoch ends: the steps since would be lost."""
    sys.path.insert(0, str(ROOT / "tests" / "groundstation"))
    import nets_fixtures

    from groundstation.models import checkpoints

    data = nets_fixtures.write_dataset(tmp_path / "data", n_train=16, n_val=2, n_test=2)
    out = tmp_path / "run"
    argv = ["train", "tpnet", "--data", str(data), "--out", str(out), "--no-progress"]
    for option in ("epochs=1000", "batch_size=2", "k=2", "widths=[4, 8, 16]", "checkpoint_every_s=3600"):
        argv += ["--set", f"train.{option}"]
    run = start(tmp_path, argv)
    wait_for(run, lambda: (out / "metrics.jsonl").exists(), timeout_s=120)  # an epoch done: it is training
    time.sleep(0.5)  # into the next epoch
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)
    said = re.search(r"interrupted at step (\d+)", s.log)
    assert said, s.log[-2000:]
    last = checkpoints.load(out / "last.pt", "tpnet")
    assert last["step"] == int(said.group(1)) > 0, last["step"]  # the step the signal came at
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow  # scenes are made and the networks loaded before the OMPL workers start (~25 s here)
def test_bench_planners_stops_its_ompl_workers(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "bench"
    run = start(tmp_path, ["bench", "planners", "--quick", "--out", str(out), "--no-progress"])
    wait_for(run, lambda: len(psutil.Process(run.proc.pid).children(recursive=True)) >= 2, timeout_s=180)
    s = interrupt(run, sig)  # while the workers plan (the quick run's plans take ~1 s)
    assert s.descendants
    check_clean(s, sig, by_signal=True)
    assert not out.exists() or {p.name for p in out.iterdir()} == {"bench.json", "bench.md", "scaling.png"}


def test_eval_writes_its_report_whole_or_not_at_all(tmp_path: Path, sig: signal.Signals) -> None:
    sys.path.insert(0, str(ROOT / "tests" / "groundstation"))
    import nets_fixtures

    data = nets_fixtures.write_dataset(tmp_path / "data", n_train=2, n_val=2, n_test=8)
    out = tmp_path / "eval"
    run = start(tmp_path, ["eval", "--data", str(data), "--real-scenes", "2", "--out", str(out)])
    time.sleep(6.0)  # the networks loaded, scenes being evaluated
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=s.rc != 0)  # it may have finished first (0) on a fast machine
    if (out / "eval.json").exists():
        json.loads((out / "eval.json").read_text())
        assert (out / "eval.md").is_file()


def test_export_leaves_the_cache_whole(tmp_path: Path, sig: signal.Signals) -> None:
    import shutil

    weights = tmp_path / "weights"
    weights.mkdir()
    for name in ("tpnet.pt", "tsnet.pt"):
        shutil.copy(ROOT / "groundstation" / "weights" / name, weights / name)
    run = start(tmp_path, ["export", "--weights", str(weights)])
    cache = weights / ".export-cache"
    wait_for(run, lambda: cache.is_dir() and any(cache.iterdir()), timeout_s=120)  # exporting
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)
    for entry in cache.iterdir():  # no temporary folder left; every entry complete
        assert not entry.name.startswith("."), entry
        assert {p.suffix for p in entry.iterdir()} == {".json", ".onnx", ".xml", ".bin"}, list(entry.iterdir())


def test_propose_writes_its_output_whole_or_not_at_all(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "proposals.npz"
    example = ROOT / "groundstation" / "examples" / "x_junction.npz"
    run = start(tmp_path, ["propose", str(example), "--out", str(out)])
    time.sleep(3.0)  # torch and the weights loading
    if run.proc.poll() is not None:
        pytest.skip("propose finished before the signal (nothing to interrupt on this machine)")
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=s.rc != 0)
    if out.exists():
        assert np.load(out)["waypoints"].ndim >= 3
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".npz"] in ([], ["proposals.npz"])


def test_preflight_waiting_for_its_flight_controller(tmp_path: Path, sig: signal.Signals) -> None:
    argv = ["preflight", "--depth", "sim", "--url", f"udpin://127.0.0.1:{_udp_port()}", "--vio", "none"]
    run = start(tmp_path, [*argv, *_loopback(free_port(), True)])
    wait_for(run, logged(run, "MAVSDK version"))
    time.sleep(0.5)
    s = interrupt(run, sig)
    check_clean(s, sig, by_signal=True)


@pytest.mark.slow  # four nodes start, the ground station's networks load (~20 s here)
def test_demo_on_ctrl_c(tmp_path: Path) -> None:
    """tests/sim/test_demo.py sends SIGTERM; this is Ctrl-C, to the demo's group (its nodes have sessions of
    their own: the demo stops them in order)."""
    from sim.world import save_world
    from sim.world_gen import generate_world

    world = generate_world("corridor_L", seed=4, route=["left"], width_range_m=(1.8, 2.0), segment_range_m=(5.0, 5.5))
    save_world(world, tmp_path / "world.yaml")
    out = tmp_path / "out"
    run = start(tmp_path, ["demo", "--world", str(tmp_path / "world.yaml"), "--route", "left", "--out", str(out)])
    wait_for(run, lambda: len(re.findall(r"started \w+ \(pid \d+\)", run.text())) >= 4, timeout_s=180)
    time.sleep(3.0)  # the nodes are up and talking
    s = interrupt(run, signal.SIGINT)
    assert len(s.descendants) >= 4
    check_clean(s, signal.SIGINT, by_signal=True, stop_s=10.0)  # the demo stops 4 nodes, 5 s grace each at most
    report = json.loads((out / "report.json").read_text())
    assert report["failure"] == "interrupted" and not report["mission_completed"]
