"""Inference backends: OpenVINO's outputs against torch's, the export cache (keyed, never stale, read-only
fallback), `forkpath export`, and the backend choice."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import openvino as ov
import pytest
import torch

from groundstation.flight.planner import WEIGHTS_DIR, Planner, resolve_backend
from groundstation.models import checkpoints, openvino_runtime, runtime

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402

# fp32 in both runtimes; kernels sum in different orders: a few 1e-5 on logits of magnitude ~10
MAX_ABS_DIFF = 1e-3


@pytest.fixture(scope="module")
def planners() -> dict[str, Planner]:
    return {b: Planner(waypoints="tsnet", backend=b) for b in ("torch", "openvino")}


@pytest.mark.parametrize("n", [1, 3])
def test_openvino_outputs_match_torch(planners: dict[str, Planner], n: int) -> None:
    x = nf.make_arrays(n)["grids"].astype(np.float32)
    ref, got = planners["torch"].backend, planners["openvino"].backend
    a, b = ref.tpnet(x), got.tpnet(x)
    assert set(a) == set(b) == set(runtime.TPNET_OUTPUTS)
    for name in runtime.TPNET_OUTPUTS:
        assert a[name].shape == b[name].shape and b[name].dtype == np.float32
        assert float(np.abs(a[name] - b[name]).max()) < MAX_ABS_DIFF, name
    ends_a, ends_b = ref.end_logits(a["decoder"], a["main_half"]), got.end_logits(a["decoder"], a["main_half"])
    assert ends_a.shape == (n, 4, 128, 128) and float(np.abs(ends_a - ends_b).max()) < MAX_ABS_DIFF
    xs = np.random.default_rng(0).random((2 * n, 2, 128, 128), dtype=np.float32)
    wa, wb = ref.tsnet(xs), got.tsnet(xs)  # the LSTM steps run inside the runtime too
    assert wa.shape == wb.shape == (2 * n, 16, 2) and float(np.abs(wa - wb).max()) < MAX_ABS_DIFF


@pytest.mark.parametrize("mode", ["tsnet", "checked", "geodesic"])
def test_planner_backends_agree(mode: str) -> None:
    grids = nf.make_arrays(2, seed=3)["grids"]
    a = Planner(waypoints=mode, backend="torch").propose(grids)
    b = Planner(waypoints=mode, backend="openvino", precision="fp32").propose(grids)
    assert np.abs(a[0] - b[0]).max() < 0.05  # waypoints in cells
    assert np.abs(a[1] - b[1]).max() < MAX_ABS_DIFF
    assert np.abs(a[2].astype(np.float32) - b[2]).max() < 2e-3  # float16 proposals


def test_fused_network_is_the_separate_calls() -> None:
    """`tpnet_ends` (one graph: TPNet, its end head, both softmaxes) gives what the three calls it replaces give."""
    x = nf.make_arrays(2, seed=5)["grids"].astype(np.float32)
    for backend in ("torch", "openvino"):
        b = Planner(backend=backend, precision="fp32").backend
        parts, fused = b.tpnet(x), b.tpnet_ends(x)
        assert set(fused) == set(runtime.TPNET_ENDS_OUTPUTS)
        prob = torch.softmax(torch.from_numpy(parts["logits"]), dim=2)[:, :, 1].numpy()
        ends = b.end_logits(parts["decoder"], parts["main_half"])
        end_prob = torch.softmax(torch.from_numpy(ends).flatten(2), dim=2).view(ends.shape).numpy()
        assert np.abs(fused["prob"] - prob).max() < 1e-4 and np.abs(fused["end_prob"] - end_prob).max() < 1e-6
        assert np.abs(fused["conf_logits"] - parts["conf_logits"]).max() < 1e-4


@pytest.mark.parametrize("precision", ["int8", "fp32"])
def test_the_fused_graph_cut_at_its_resizes_gives_the_whole_graphs_maps(precision: str) -> None:
    """`tpnet_ends` compiles the exported IR up to its two last resizes (`runtime.ENDS_CUTS`) and does the rest in
    `postprocess`: the maps OpenVINO's whole graph gives, to float rounding, and the same waypoints (int8 keeps its
    quantisers: the cut is made in the quantised IR)."""
    planner = Planner(precision=precision)
    name = "tpnet_ends_int8" if precision == "int8" else "tpnet_ends"
    whole = openvino_runtime.Compiled(planner.backend.exports[name].ir, 1, batch_one=True)  # type: ignore[attr-defined]
    cut = openvino_runtime.Compiled(planner.backend.exports[name].ir, 1, cuts=runtime.ENDS_CUTS)  # type: ignore[attr-defined]
    assert cut.output_names == ["diff_half", "conf_logits", "end_half"] and whole.output_names == [
        "prob",
        "conf_logits",
        "end_prob",
    ]
    grids = np.concatenate(
        [np.load(WEIGHTS_DIR.parent / "examples" / "x_junction.npz")["grids"], nf.make_arrays(2, seed=6)["grids"]]
    )
    for g in grids:
        x = g[None].astype(np.float32)
        a, b = whole(x), planner.backend.tpnet_ends(x)
        assert b["prob"].shape == b["end_prob"].shape == (1, 4, 128, 128) and b["prob"].dtype == np.float32
        assert np.abs(a["prob"] - b["prob"]).max() < 1e-6 and np.abs(a["end_prob"] - b["end_prob"]).max() < 1e-6
        assert np.array_equal(a["conf_logits"], b["conf_logits"])
        cut_wps = planner.propose(g[None])[0]
        planner.backend.tpnet_ends = whole  # type: ignore[method-assign]
        whole_wps = planner.propose(g[None])[0]
        del planner.backend.tpnet_ends
        assert np.array_equal(cut_wps, whole_wps, equal_nan=True)


def test_a_cut_that_finds_no_resize_or_no_output_is_refused(tmp_path: Path) -> None:
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, padding=1), torch.nn.Sigmoid()).eval()
    openvino_runtime.export(net, [torch.zeros(1, 2, 8, 8)], ["x"], ["y"], tmp_path / "n.onnx", tmp_path / "n.xml")
    with pytest.raises(ValueError, match="no resize before output 'y'"):
        openvino_runtime.Compiled(tmp_path / "n.xml", 1, cuts={"y": "y_half"})
    with pytest.raises(ValueError, match="no output"):
        openvino_runtime.Compiled(tmp_path / "n.xml", 1, cuts={"z": "z_half"})


def test_outputs_are_fresh_arrays() -> None:
    """The runtime's outputs are the caller's: its next call (which overwrites the request's own buffers) leaves
    them as they were."""
    x = nf.make_arrays(2, seed=5)["grids"].astype(np.float32)
    b = Planner().backend
    first = b.tpnet_ends(x[:1])
    kept = {n: a.copy() for n, a in first.items()}
    second = b.tpnet_ends(x[1:])
    assert not np.array_equal(second["prob"], kept["prob"])
    assert all(np.array_equal(first[n], kept[n]) and not np.shares_memory(first[n], second[n]) for n in first)
    waypoints = b.tsnet(np.zeros((1, 2, 128, 128), np.float32))
    kept_wps = waypoints.copy()
    b.tsnet(np.ones((1, 2, 128, 128), np.float32))
    assert np.array_equal(waypoints, kept_wps)


def test_int8_planner_keeps_the_meaning() -> None:
    """The default int8 TPNet: its own cached export, near fp32's outputs, and on the shipped X-junction the same
    three ways, collision-free (held-out quality: docs/experiments/plan-speed.md, "int8")."""
    from groundstation.flight import geodesic as geo

    int8, fp32 = Planner(), Planner(precision="fp32")
    assert int8.describe()["precision"] == "int8" and Planner(waypoints="tsnet").describe()["precision"] == "fp32"
    assert int8.backend.exports["tpnet_ends_int8"].onnx is None  # type: ignore[attr-defined]
    grids = np.load(WEIGHTS_DIR.parent / "examples" / "x_junction.npz")["grids"]
    (wa, sa, pa), (wb, sb, pb) = int8.propose(grids), fp32.propose(grids)
    assert np.abs(sa - sb).max() < 0.1 and np.abs(pa.astype(np.float32) - pb).mean() < 0.01
    space = geo.scene_open(grids[0], (64.0, 64.0))
    assert all(geo.path_valid(space, w) for w in wa[0])
    ea, eb = (np.degrees(geo.bearing_rad(w[0, :, -1], (64.0, 64.0))) for w in (wa, wb))
    gap = np.abs(ea[:, None] - eb[None, :])  # the same ways (which heads share one may differ): within 10 degrees
    assert gap.min(axis=0).max() < 10.0 and gap.min(axis=1).max() < 10.0
    with pytest.raises(ValueError, match="precision"):
        Planner(precision="int4")


def test_backend_choice() -> None:
    assert resolve_backend("auto", "cpu") == "openvino"
    assert resolve_backend("auto", "cuda") == "torch"
    assert resolve_backend("torch", "cpu") == "torch"
    with pytest.raises(ValueError, match="runs on the CPU"):
        resolve_backend("openvino", "cuda:0")
    with pytest.raises(ValueError, match="backend"):
        resolve_backend("tensorrt", "cpu")
    assert Planner().describe()["backend"] == "openvino"


def _count_exports(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    made: list[str] = []
    real = openvino_runtime.export

    def spy(module, example, ins, outs, onnx_path: Path, ir_path: Path) -> None:  # type: ignore[no-untyped-def]
        made.append(ir_path.stem)
        real(module, example, ins, outs, onnx_path, ir_path)

    monkeypatch.setattr(openvino_runtime, "export", spy)
    return made


def test_exports_are_cached_by_checkpoint_and_never_stale(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("tpnet.pt", "tsnet.pt"):
        shutil.copy(WEIGHTS_DIR / name, tmp_path / name)
    made = _count_exports(monkeypatch)
    grids = nf.make_arrays(1)["grids"]
    first = Planner(tmp_path, waypoints="tsnet").propose(grids)[0]
    assert sorted(made) == ["tpnet", "tpnet_end", "tsnet"]
    cache = tmp_path / runtime.CACHE_DIRNAME
    entries = sorted(p.name for p in cache.iterdir() if not p.name.startswith("."))
    assert len(entries) == 3 and all((cache / e / "meta.json").is_file() for e in entries)
    assert all(list((cache / e).glob("*.onnx")) and list((cache / e).glob("*.bin")) for e in entries)
    made.clear()
    assert np.allclose(Planner(tmp_path, waypoints="tsnet").propose(grids)[0], first)
    assert made == []  # the second planner reads the cache
    # a retrained TSNet: a new key, so the old export is not used and a new one is made beside it
    ts = checkpoints.load(tmp_path / "tsnet.pt", "tsnet")
    ts["state_dict"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in ts["state_dict"].items()}
    checkpoints.save(tmp_path / "tsnet.pt", ts)
    changed = Planner(tmp_path, waypoints="tsnet")
    assert made == ["tsnet"]
    ref = Planner(tmp_path, waypoints="tsnet", backend="torch").propose(grids)[0]
    assert np.abs(changed.propose(grids)[0] - ref).max() < 0.05 and not np.allclose(ref, first, atol=0.05)
    # an entry whose meta does not match (another OpenVINO, a torn write) is rebuilt, not read
    made.clear()
    tsnet_entry = changed.backend.exports["tsnet"].ir.parent  # type: ignore[attr-defined]
    (tsnet_entry / "meta.json").write_text(json.dumps({"key": "something else"}))
    Planner(tmp_path, waypoints="tsnet")
    assert made == ["tsnet"] and json.loads((tsnet_entry / "meta.json").read_text())["key"] in tsnet_entry.name


def test_unwritable_weights_dir_caches_under_the_user_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    weights = tmp_path / "weights"
    weights.mkdir()
    for name in ("tpnet.pt", "tsnet.pt"):
        shutil.copy(WEIGHTS_DIR / name, weights / name)
    (weights / runtime.CACHE_DIRNAME).write_text("")  # a file where the cache directory would go: mkdir fails
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "user-cache"))
    planner = Planner(weights, waypoints="tsnet")
    for export in planner.backend.exports.values():  # type: ignore[attr-defined]
        assert export.ir.is_relative_to(tmp_path / "user-cache" / "forkpath")
    assert planner.propose(nf.make_arrays(1)["grids"])[0].shape == (1, 4, 16, 2)


def test_forkpath_export_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from common.cli import main

    for name in ("tpnet.pt", "tsnet.pt"):
        shutil.copy(WEIGHTS_DIR / name, tmp_path / name)
    assert main(["export", "--weights", str(tmp_path)]) == 0
    report = json.loads(capsys.readouterr().out)  # stdout is the JSON alone (NNCF's progress bars stay out)
    assert set(report["exports"]) == {"tpnet", "tpnet_end", "tpnet_ends", "tpnet_ends_int8", "tsnet"}
    for name, paths in report["exports"].items():
        assert (paths["onnx"] is None) == (name == "tpnet_ends_int8")  # the int8 IR is made from the fp32 IR
        assert (paths["onnx"] is None or Path(paths["onnx"]).is_file()) and Path(paths["ir"]).is_file()
        assert Path(paths["ir"]).is_relative_to(tmp_path)
    assert main(["export", "--weights", str(tmp_path / "none")]) == 2
    assert "forkpath export: error: weights not found" in capsys.readouterr().err


def test_digest_follows_weights_and_config() -> None:
    from groundstation.models.tsnet import TSNet, TSNetConfig

    torch.manual_seed(0)
    net = TSNet(TSNetConfig())
    cfg = checkpoints.model_config_dict(net.cfg)
    key = runtime.digest(net, cfg)
    assert runtime.digest(net, dict(cfg)) == key
    assert runtime.digest(net, dict(cfg, hidden=32)) != key
    with torch.no_grad():
        net.to_delta.bias.add_(1e-6)
    assert runtime.digest(net, cfg) != key


def test_digest_follows_the_code_that_shapes_the_export(monkeypatch: pytest.MonkeyPatch) -> None:
    from groundstation.models.tsnet import TSNet, TSNetConfig

    net = TSNet(TSNetConfig())
    cfg = checkpoints.model_config_dict(net.cfg)
    key = runtime.digest(net, cfg)
    assert len(runtime.graph_code()) == 64
    monkeypatch.setattr(runtime, "graph_code", lambda: "0" * 64)  # an export made by other code
    assert runtime.digest(net, cfg) != key


def test_auto_threads_use_every_core_only_while_they_are_idle(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "cpu_count", lambda: 2)
    planner = Planner(waypoints="tsnet", threads=0)
    tp = planner.backend._tp  # type: ignore[attr-defined]
    assert tp.auto and tp.all is not None
    used: list[str] = []
    for name in ("one", "all"):
        real = getattr(tp, name)
        monkeypatch.setattr(tp, name, lambda *a, _real=real, _name=name: used.append(_name) or _real(*a))
    grids = nf.make_arrays(1)["grids"]
    results = []
    for load in (3.0, 0.2):  # two busy cores' worth of load, then idle
        monkeypatch.setattr(runtime.os, "getloadavg", lambda _load=load: (_load, _load, _load))
        tp._idle._checked_at = -1e9
        results.append(planner.propose(grids)[0])
    assert used == ["one", "all"]
    assert np.abs(results[0] - results[1]).max() < 0.05  # the same network either way
    fixed = Planner(waypoints="tsnet", threads=1).backend._tp  # type: ignore[attr-defined]
    assert not fixed.auto and fixed.all is None


def test_the_grid_work_runs_beside_the_network_only_where_a_second_core_is_free(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    from groundstation.flight import waypoints as wp

    monkeypatch.setattr(runtime, "cpu_count", lambda: 2)
    threads_seen: list[str] = []
    real_setup = wp.scene_setup

    def setup(*a: object, **kw: object) -> wp.SceneSetup:
        threads_seen.append(threading.current_thread().name)
        return real_setup(*a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(wp, "scene_setup", setup)
    grids = nf.make_arrays(2)["grids"].copy()
    grids[1, :3] = 0
    grids[1, 0] = 1  # all wall: no shortest path anywhere, TSNet's waypoints either way
    one = Planner(threads=1).propose(grids)
    assert threads_seen == ["MainThread", "MainThread"]  # one core: made in turn, inside the waypoints' call
    auto = Planner(threads=0)
    results = []
    for load in (0.2, 3.0):  # idle, then two busy cores' worth of load
        threads_seen.clear()
        monkeypatch.setattr(runtime.os, "getloadavg", lambda _load=load: (_load, _load, _load))
        auto._more_cores._checked_at = -1e9  # type: ignore[attr-defined]
        results.append(auto.propose(grids))
        assert all(n.startswith("forkpath-scene-setup") == (load < 1.0) for n in threads_seen) and threads_seen
    for res in results:  # the same waypoints either way (the networks' threads may move the last bits elsewhere)
        assert np.allclose(res[0], one[0], atol=1e-3)
    assert runtime.more_cores(2)() and not runtime.more_cores(1)()


def test_a_planner_from_the_config_is_the_one_it_names_and_a_keyword_overrides_a_setting() -> None:
    from common.config import load_config

    cfg = load_config(None, ["planner.smoothing=batched", "planner.waypoints=checked", "pilot.drone_radius_m=0.3"])
    planner = Planner.from_config(cfg, threads=1, waypoints="tsnet")
    assert (planner.smoothing, planner.waypoints, planner.radius_m, planner.threads) == ("batched", "tsnet", 0.3, 1)
    with pytest.raises(ValueError, match="smoothing"):
        Planner.from_config(cfg, smoothing="cubic")


def test_compiled_networks_run_in_float32_on_a_cpu_with_bf16(tmp_path: Path) -> None:
    # OpenVINO's CPU default on AVX512_BF16 / AMX cores is bf16; the planner asks for float32 everywhere
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, padding=1)).eval()
    openvino_runtime.export(net, [torch.zeros(1, 2, 8, 8)], ["x"], ["y"], tmp_path / "n.onnx", tmp_path / "n.xml")
    compiled = openvino_runtime.Compiled(tmp_path / "n.xml", 1)
    assert compiled._model.get_property("INFERENCE_PRECISION_HINT") == ov.Type.f32
    x = np.random.default_rng(0).normal(size=(1, 2, 8, 8)).astype(np.float32) * 100
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    assert np.abs(compiled(x)["y"] - want).max() < 1e-3


def test_a_batch_of_one_runs_in_the_copy_fixed_at_one_and_larger_batches_in_the_other(tmp_path: Path) -> None:
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(3, 1, 1)).eval()
    openvino_runtime.export(net, [torch.zeros(1, 2, 8, 8)], ["x"], ["y"], tmp_path / "n.onnx", tmp_path / "n.xml")
    compiled = openvino_runtime.Compiled(tmp_path / "n.xml", 1, batch_one=True)
    plain = openvino_runtime.Compiled(tmp_path / "n.xml", 1)
    assert compiled._one is not None and plain._one is None
    x = np.random.default_rng(1).normal(size=(3, 2, 8, 8)).astype(np.float32)
    batch = compiled(x)["y"]  # the copy fixed at one cannot take three: this is the other one
    assert batch.shape == (3, 1, 8, 8)
    for i in range(3):
        one = compiled(x[i : i + 1])["y"]
        assert np.array_equal(compiled._one.get_input_tensor(0).data, x[i : i + 1])  # it went to the fixed copy
        assert np.array_equal(one, plain(x[i : i + 1])["y"])
        assert np.abs(one[0] - batch[i]).max() < 1e-5
    with pytest.raises(ValueError, match="expected 1 inputs"):
        compiled(x, x)


def test_a_planner_whose_exports_are_cached_starts_without_onnx() -> None:
    """onnx is for making exports only: its import (~0.5 s, most of it ml_dtypes) was half a second of every ground
    station's start-up. Once the default planner's exports are cached (here, or by the set-up's `forkpath export`),
    a fresh process starts on them without onnx or nncf."""
    import os
    import subprocess

    Planner()  # the default planner's exports, made here where none are cached
    root = Path(__file__).resolve().parents[2]
    child = "import sys\nfrom groundstation.flight.planner import Planner\nPlanner()\n"
    child += "print(sorted({'onnx', 'nncf'} & set(sys.modules)))"
    done = subprocess.run(
        [sys.executable, "-c", child],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])),
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout
