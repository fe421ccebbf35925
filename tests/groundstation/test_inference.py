"""Planner: loads the shipped weights, output shapes and dtypes, clear errors for bad weights and bad grids."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from groundstation.flight.planner import WEIGHTS_DIR, Planner, PlannerInputError, save_combined
from groundstation.models import checkpoints
from groundstation.models.checkpoints import CheckpointError

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner(waypoints="tsnet")


def test_shipped_weights_load_by_default(planner: Planner) -> None:
    assert Path(planner.source) == WEIGHTS_DIR
    d = planner.describe()
    assert (d["rows"], d["cols"], d["k"], d["T"]) == (128, 128, 4, 16)
    assert d["resolution_m"] == pytest.approx(0.05)


def test_shapes_dtypes_and_ranges(planner: Planner) -> None:
    grids = nf.make_arrays(3)["grids"]
    wps, scores, props = planner.propose(grids)
    assert wps.shape == (3, 4, 16, 2) and wps.dtype == np.float32
    assert scores.shape == (3, 4) and scores.dtype == np.float32
    assert props.shape == (3, 4, 128, 128) and props.dtype == np.float16
    assert np.allclose(wps[:, :, 0], 64.0)  # every trajectory starts at the drone
    assert 0.0 <= float(scores.min()) and float(scores.max()) <= 1.0
    assert 0.0 <= float(props.min()) and float(props.max()) <= 1.0
    assert float(wps.min()) >= 0.0 and float(wps.max()) <= 128.0


def test_batching_does_not_change_results(planner: Planner) -> None:
    grids = nf.make_arrays(3)["grids"]
    together, _, _ = planner.propose(grids)
    alone, _, _ = planner.propose(grids[1:2])
    assert np.allclose(together[1], alone[0], atol=1e-3)


def test_geodesic_mode_falls_back_to_tsnet_where_nothing_is_reachable(planner: Planner) -> None:
    grids = nf.make_arrays(2)["grids"].copy()
    grids[1, :3] = 0
    grids[1, 0] = 1  # the second scene is all wall: no shortest path anywhere, TSNet's waypoints stay
    geo = Planner(waypoints="geodesic").propose(grids)[0]
    assert Planner().waypoints == "geodesic"  # the default: collision-free by construction
    tsnet = planner.propose(grids)[0]
    assert np.isfinite(geo).all()
    assert np.allclose(geo[1], tsnet[1], atol=1e-4)
    assert not np.allclose(geo[0], tsnet[0], atol=1e-2)  # the open scene got geodesic paths


def test_end_maps_reach_the_geodesic_rule(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from groundstation.flight import waypoints as refine

    tp = checkpoints.load(WEIGHTS_DIR / "tpnet.pt", "tpnet")
    assert tp["model_config"]["end_head"]  # the shipped TPNet has one (generation 6)
    seen: list[object] = []
    real = refine.geodesic_waypoints

    def spy(*args: object, **kw: object) -> np.ndarray:
        seen.append(kw.get("end_prob"))
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(refine, "geodesic_waypoints", spy)
    grids = nf.make_arrays(2)["grids"]
    wps, _, props = Planner(waypoints="geodesic", precision="fp32").propose(grids)  # fp32: compared below
    assert np.isfinite(wps).all() and len(seen) == 2
    ends = [e for e in seen if isinstance(e, np.ndarray)]
    assert len(ends) == 2 and ends[0].shape == (4, 128, 128) and np.allclose(ends[0].sum(axis=(1, 2)), 1.0, atol=1e-3)
    # the end head only adds maps: the same network without it gives the same proposals
    cfg = dict(tp["model_config"], end_head=False)
    state = {k: v for k, v in tp["state_dict"].items() if not k.startswith("end_head.")}
    checkpoints.save(tmp_path / "tpnet.pt", dict(tp, model_config=cfg, state_dict=state))
    assert np.allclose(Planner(tpnet=tmp_path / "tpnet.pt").propose(grids)[2], props, atol=1e-3)


@pytest.mark.parametrize("backend", ["openvino", "torch"])
def test_checked_computes_end_maps_only_for_scenes_it_repairs(monkeypatch: pytest.MonkeyPatch, backend: str) -> None:
    from groundstation.flight import waypoints as refine

    grids = nf.make_arrays(3)["grids"]
    planner = Planner(waypoints="checked", backend=backend)
    calls = iter([np.zeros(4, bool), np.array([False, True, False, False]), np.zeros(4, bool)])
    monkeypatch.setattr(refine, "colliding", lambda *a, **kw: next(calls))  # scene 1 alone needs a repair
    batch_sizes: list[int] = []
    real_end, real_repair = planner.backend.end_logits, refine.repair_colliding

    def end_spy(decoder: np.ndarray, main_half: np.ndarray) -> np.ndarray:
        batch_sizes.append(decoder.shape[0])
        return real_end(decoder, main_half)

    handed: list[object] = []

    def repair_spy(*args: object, **kw: object) -> tuple[np.ndarray, np.ndarray]:
        handed.append(args[4])
        return real_repair(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(planner.backend, "end_logits", end_spy)
    monkeypatch.setattr(refine, "repair_colliding", repair_spy)
    wps = planner.propose(grids)[0]
    assert batch_sizes == [1]  # one end-head pass, for the one scene that needs it
    assert handed[0] is None and handed[2] is None
    assert isinstance(handed[1], np.ndarray) and handed[1].shape == (4, 128, 128)
    tsnet = Planner(waypoints="tsnet", backend=backend).propose(grids)[0]
    np.testing.assert_allclose(wps[[0, 2]], tsnet[[0, 2]], atol=1e-4)  # nothing repaired there


def test_empty_batch(planner: Planner) -> None:
    wps, scores, props = planner.propose(np.zeros((0, 4, 128, 128), np.uint8))
    assert wps.shape == (0, 4, 16, 2) and scores.shape == (0, 4) and props.shape == (0, 4, 128, 128)


@pytest.mark.parametrize(
    ("grids", "match"),
    [
        (np.zeros((1, 4, 128, 128), np.float32), "dtype"),
        (np.zeros((4, 128, 128), np.uint8), "shape"),
        (np.zeros((1, 3, 128, 128), np.uint8), "shape"),
        (np.zeros((1, 4, 64, 64), np.uint8), "shape"),
        (np.full((1, 4, 128, 128), 2, np.uint8), "0 or 1"),
        (np.zeros((1, 4, 128, 128), np.uint8), "one-hot"),
        ([[1, 2]], "numpy"),
    ],
)
def test_bad_grids_are_clear_errors(planner: Planner, grids: object, match: str) -> None:
    with pytest.raises(PlannerInputError, match=match):
        planner.propose(grids)  # type: ignore[arg-type]


def test_missing_and_mismatched_weights(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        Planner(tmp_path)
    with pytest.raises(CheckpointError, match="not found"):
        Planner(tmp_path / "nothing.pt")
    tp = checkpoints.load(WEIGHTS_DIR / "tpnet.pt", "tpnet")
    ts = checkpoints.load(WEIGHTS_DIR / "tsnet.pt", "tsnet")
    # a TSNet where the TPNet should be
    checkpoints.save(tmp_path / "tpnet.pt", ts)
    checkpoints.save(tmp_path / "tsnet.pt", ts)
    with pytest.raises(CheckpointError, match="expected a tpnet"):
        Planner(tmp_path)
    # weights that do not fit the config they carry
    bad = dict(tp, model_config=dict(tp["model_config"], k=2))
    checkpoints.save(tmp_path / "tpnet.pt", bad)
    with pytest.raises(CheckpointError, match="do not match"):
        Planner(tmp_path)
    # grids of different resolution
    checkpoints.save(tmp_path / "tpnet.pt", dict(tp, grid=dict(tp["grid"], resolution_m=0.1)))
    with pytest.raises(CheckpointError, match="differ"):
        Planner(tmp_path)


def test_combined_file_round_trip(tmp_path: Path, planner: Planner) -> None:
    save_combined(WEIGHTS_DIR / "tpnet.pt", WEIGHTS_DIR / "tsnet.pt", tmp_path / "planner.pt")
    other = Planner(tmp_path / "planner.pt", waypoints="tsnet")
    grids = nf.make_arrays(1)["grids"]
    assert np.allclose(other.propose(grids)[0], planner.propose(grids)[0])
    torch.save({"kind": "something"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="combined"):
        Planner(tmp_path / "other.pt")


def test_batchnorm_folding_keeps_the_output() -> None:
    import copy

    from groundstation.flight.planner import fuse_batchnorm
    from groundstation.models.tpnet import TPNet, TPNetConfig

    torch.manual_seed(0)
    net = TPNet(TPNetConfig())
    x = torch.rand(2, 4, 64, 64)
    for _ in range(3):
        net(x)  # move the running statistics away from their initial values
    net.eval()
    fused = fuse_batchnorm(copy.deepcopy(net))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.no_grad():
        assert torch.allclose(net(x)["logits"], fused(x)["logits"], atol=1e-4)


def _bench_x_junction_one_thread(benchmark, planner: Planner) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Benchmark planner.propose on the shipped X-junction example on one thread (torch's and the planner's
    runtime's); its waypoints."""
    with np.load(Path(__file__).resolve().parents[2] / "groundstation" / "examples" / "x_junction.npz") as ex:
        grids = ex["grids"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        wps, _, _ = benchmark(planner.propose, grids)
    finally:
        torch.set_num_threads(threads)
    return wps


@pytest.mark.bench
@pytest.mark.parametrize("backend", ["openvino", "torch"])
@pytest.mark.parametrize("mode", ["tsnet", "checked", "geodesic"])
def test_bench_propose_one_thread(benchmark, mode: str, backend: str) -> None:  # type: ignore[no-untyped-def]
    """TPNet + waypoints for k = 4 on one 128 x 128 grid, per waypoint mode and backend (docs/results.md)."""
    planner = Planner(waypoints=mode, backend=backend, threads=1)
    assert _bench_x_junction_one_thread(benchmark, planner).shape == (1, 4, 16, 2)
