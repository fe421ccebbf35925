"""Training: a few steps lower the loss, checkpoints round-trip and resume, DDP over gloo with 2 processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.cli import UserError, main
from common.config import TrainConfig
from groundstation.flight.planner import tsnet_input
from groundstation.flight.waypoints import geodesic_waypoints
from groundstation.models import checkpoints
from groundstation.models.tpnet import TPNet, TPNetConfig
from groundstation.training import train as train_module
from groundstation.training.train import (
    Split,
    _batch,
    geodesic_targets,
    load_split,
    resolve_device,
    setup_distributed,
    soft_proposal,
    train,
    tsnet_inputs,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib: sibling helper by path
import nets_fixtures as nf  # noqa: E402

from common.net import free_port as _free_port

GRID = {"rows": 128, "cols": 128, "resolution_m": 0.05}
REPO = Path(__file__).resolve().parents[2]
ONE_SMALL_EPOCH = [
    "--no-progress",
    "--set",
    "train.epochs=1",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.threads=1",
]


def _cfg(out: Path, **kw: object) -> TrainConfig:
    base = dict(
        out=str(out),
        epochs=1,
        batch_size=4,
        threads=1,
        warmup_steps=1,
        checkpoint_every_s=0.0,
        max_val_samples=4,
        wta_eps_start=0.0,
        wta_eps_end=0.0,
    )
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def splits() -> tuple[Split, Split]:
    return Split.from_arrays(nf.make_arrays(16, 0)), Split.from_arrays(nf.make_arrays(4, 1))


@pytest.mark.parametrize("kind", ["tpnet", "tsnet"])
def test_a_few_steps_lower_the_loss(kind: str, splits: tuple[Split, Split], tmp_path: Path) -> None:
    losses: list[float] = []
    train(
        kind,
        _cfg(tmp_path, epochs=3, lr=3e-3),
        *splits,
        GRID,
        progress=False,
        on_step=lambda s, loss: losses.append(loss),
    )
    assert len(losses) == 12
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3, losses


def test_max_steps_stops_mid_epoch(splits: tuple[Split, Split], tmp_path: Path) -> None:
    steps: list[int] = []
    train(
        "tpnet",
        _cfg(tmp_path, k=2, epochs=3, max_steps=6),
        *splits,
        GRID,
        progress=False,
        on_step=lambda s, loss: steps.append(s),
    )
    assert steps == [1, 2, 3, 4, 5, 6]  # 4 steps per epoch: stops in the second one
    assert checkpoints.load(tmp_path / "last.pt")["step"] == 6
    assert (tmp_path / "best.pt").is_file()  # validated at the stop


def test_checkpoint_round_trip_and_resume(splits: tuple[Split, Split], tmp_path: Path) -> None:
    metrics = train("tpnet", _cfg(tmp_path, k=2), *splits, GRID, progress=False)
    model, ckpt = checkpoints.load_model(tmp_path / "best.pt", "tpnet")
    assert ckpt["model_config"]["k"] == 2 and ckpt["grid"] == GRID and "optimizer" not in ckpt
    last = checkpoints.load(tmp_path / "last.pt")
    assert "optimizer" in last and last["epoch"] == 1 and last["step"] == 4
    rebuilt = checkpoints.build_model("tpnet", last["model_config"])
    rebuilt.load_state_dict(last["state_dict"])
    x = torch.rand(1, 4, 128, 128)
    with torch.no_grad():
        assert torch.equal(rebuilt.eval()(x)["logits"], model(x)["logits"])  # best == last after one epoch
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["val_loss"] == pytest.approx(metrics["val_loss"])
    # resume: one more epoch continues the step count instead of starting over
    train("tpnet", _cfg(tmp_path, k=2, epochs=2), *splits, GRID, resume=True, progress=False)
    assert checkpoints.load(tmp_path / "last.pt")["step"] == 8
    with pytest.raises(UserError, match="resume"):
        train("tpnet", _cfg(tmp_path, k=3, epochs=3), *splits, GRID, resume=True, progress=False)


def test_widths_make_a_wider_tpnet_that_loads(splits: tuple[Split, Split], tmp_path: Path) -> None:
    train("tpnet", _cfg(tmp_path, k=2, max_steps=1, widths=[8, 16, 40]), *splits, GRID, progress=False)
    model, ckpt = checkpoints.load_model(tmp_path / "best.pt", "tpnet")
    assert ckpt["model_config"]["widths"] == [8, 16, 40]
    default = checkpoints.build_model("tpnet", checkpoints.model_config_dict(TPNetConfig(k=2)))
    assert sum(p.numel() for p in model.parameters()) != sum(p.numel() for p in default.parameters())
    with pytest.raises(UserError, match="train.widths"):
        train("tpnet", _cfg(tmp_path / "bad", widths=[8, 16]), *splits, GRID, progress=False)
    with pytest.raises(UserError, match="init_from.*multiples"):  # [8, 16, 40] cannot be widened to the default
        train(
            "tpnet",
            _cfg(tmp_path / "other", k=2, max_steps=1, init_from=str(tmp_path / "best.pt")),
            *splits,
            GRID,
            progress=False,
        )
    # whole multiples can: the narrow network is widened (groundstation.models.widen) and training goes on from it
    train(
        "tpnet",
        _cfg(tmp_path / "wide", k=2, max_steps=1, widths=[16, 32, 80], init_from=str(tmp_path / "best.pt")),
        *splits,
        GRID,
        progress=False,
    )
    assert checkpoints.load(tmp_path / "wide" / "best.pt")["model_config"]["widths"] == [16, 32, 80]
    with pytest.raises(UserError, match="init_from"):  # other k: no widening
        train(
            "tpnet",
            _cfg(tmp_path / "k3", k=3, max_steps=1, widths=[16, 32, 80], init_from=str(tmp_path / "best.pt")),
            *splits,
            GRID,
            progress=False,
        )


def test_bad_checkpoints_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(checkpoints.CheckpointError, match="not found"):
        checkpoints.load(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoints.CheckpointError, match="not readable"):
        checkpoints.load(tmp_path / "junk.pt")
    with pytest.raises(checkpoints.CheckpointError, match="unknown keys"):
        checkpoints.build_model("tpnet", {"k": 4, "colour": "red"})


def test_too_few_samples_is_a_user_error(splits: tuple[Split, Split], tmp_path: Path) -> None:
    with pytest.raises(UserError, match="fewer than one batch"):
        train("tpnet", _cfg(tmp_path, batch_size=64), *splits, GRID, progress=False)


def test_load_split_reads_the_shard_format(tmp_path: Path) -> None:
    nf.write_dataset(tmp_path / "data", n_train=6, n_val=2, n_test=2)
    split, grid = load_split(str(tmp_path / "data"), "train", limit=5)
    assert len(split) == 5 and grid == GRID
    with pytest.raises(UserError):
        load_split(str(tmp_path / "missing"), "train")


def test_load_split_joins_several_datasets_of_one_grid(tmp_path: Path) -> None:
    a = nf.write_dataset(tmp_path / "a", n_train=6, n_val=2, n_test=2, seed=0)
    b = nf.write_dataset(tmp_path / "b", n_train=4, n_val=2, n_test=2, seed=10)
    joined, grid = load_split(f"{a},{b}", "train")
    first, _ = load_split(str(a), "train")
    second, _ = load_split(str(b), "train")
    assert len(joined) == 10 and grid == GRID
    assert torch.equal(joined.grids[:6], first.grids) and torch.equal(joined.grids[6:], second.grids)
    assert len(load_split(f"{a},{b}", "train", limit=7)[0]) == 7
    manifest = json.loads((b / "manifest.json").read_text())
    manifest["grid"]["resolution_m"] = 0.1
    (b / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="different grids"):
        load_split(f"{a},{b}", "train")
    with pytest.raises(UserError, match="no dataset"):
        load_split(" , ", "train")


@pytest.mark.timeout(240)
def test_ddp_gloo_two_processes(tmp_path: Path) -> None:
    data = nf.write_dataset(tmp_path / "data", n_train=16, n_val=4, n_test=2)
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo", PYTHONPATH=str(REPO))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc-per-node=2",
        "--master-addr=127.0.0.1",
        f"--master-port={_free_port()}",
        "-m",
        "common.cli",
        "train",
        "tpnet",
        "--data",
        str(data),
        "--out",
        str(out),
        *ONE_SMALL_EPOCH,
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = checkpoints.load(out / "last.pt", "tpnet")
    assert last["world_size"] == 2
    assert last["step"] == 2  # 16 samples / 2 processes / batch 4
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 1  # only rank 0 logs


def test_tsnet_on_tpnet_proposals_and_init_from(splits: tuple[Split, Split], tmp_path: Path) -> None:
    train("tpnet", _cfg(tmp_path / "tp"), *splits, GRID, progress=False)
    train("tsnet", _cfg(tmp_path / "ts"), *splits, GRID, progress=False)
    metrics = train(
        "tsnet",
        _cfg(
            tmp_path / "ft",
            tsnet_tpnet=str(tmp_path / "tp" / "best.pt"),
            tsnet_tpnet_share=1.0,
            init_from=str(tmp_path / "ts" / "best.pt"),
        ),
        *splits,
        GRID,
        progress=False,
    )
    assert metrics["val_ade_m"] > 0.0
    ft = checkpoints.load(tmp_path / "ft" / "best.pt", "tsnet")
    assert ft["train_config"]["tsnet_tpnet"].endswith("best.pt")
    with pytest.raises(checkpoints.CheckpointError, match="expected a tsnet"):
        train(
            "tsnet", _cfg(tmp_path / "bad", init_from=str(tmp_path / "tp" / "best.pt")), *splits, GRID, progress=False
        )


def test_end_head_trained_alone_on_a_frozen_tpnet(splits: tuple[Split, Split], tmp_path: Path) -> None:
    train("tpnet", _cfg(tmp_path / "tp", k=2, max_steps=2), *splits, GRID, progress=False)
    base = checkpoints.load(tmp_path / "tp" / "best.pt", "tpnet")["state_dict"]
    losses: list[float] = []
    metrics = train(
        "tpnet",
        _cfg(
            tmp_path / "end",
            k=2,
            epochs=4,
            lr=3e-3,
            end_head=True,
            freeze_trunk=True,
            end_weight=1.0,
            init_from=str(tmp_path / "tp" / "best.pt"),
        ),
        *splits,
        GRID,
        progress=False,
        on_step=lambda s, loss: losses.append(loss),
    )
    ckpt = checkpoints.load(tmp_path / "end" / "last.pt", "tpnet")
    state = ckpt["state_dict"]
    assert ckpt["model_config"]["end_head"] is True
    assert all(torch.equal(state[k], v) for k, v in base.items())  # BatchNorm statistics included
    assert any(k.startswith("end_head.") for k in state)
    assert sum(losses[-3:]) < sum(losses[:3])  # only the end term can move
    assert metrics["val_end"] > 0 and metrics["val_end_error_cells"] >= 0
    with pytest.raises(UserError, match="freeze_trunk"):
        train("tpnet", _cfg(tmp_path / "bad", k=2, end_head=True, freeze_trunk=True), *splits, GRID, progress=False)
    # joint training from the end-head checkpoint moves the trunk too
    train(
        "tpnet",
        _cfg(tmp_path / "joint", k=2, max_steps=2, end_head=True, init_from=str(tmp_path / "end" / "last.pt")),
        *splits,
        GRID,
        progress=False,
    )
    joint = checkpoints.load(tmp_path / "joint" / "last.pt", "tpnet")["state_dict"]
    assert not torch.equal(joint["stem.0.weight"], base["stem.0.weight"])


def test_geodesic_targets_are_the_planners_path_in_the_chosen_proposal() -> None:
    scene = nf.make_scene("x")
    grid = torch.from_numpy(scene["grids"])[None]
    prob = soft_proposal(torch.from_numpy(scene["path_masks"][:2]), 2)[None]  # heads on the left and forward ways
    fallback = torch.full((1, nf.T, 2), -1.0)
    for head in (0, 1):
        out = geodesic_targets(grid, prob, None, torch.tensor([head]), fallback)
        want = geodesic_waypoints(scene["grids"], prob[0].numpy(), np.full((2, nf.T, 2), -1.0, np.float32))[head]
        assert torch.allclose(out[0], torch.from_numpy(want))
        assert np.linalg.norm(out[0, -1].numpy() - scene["goals"][head]) < 6.0  # where that way leaves the window
        assert np.linalg.norm(out[0, 0].numpy() - np.array([nf.H / 2, nf.W / 2])) < 1.5  # from the drone
    flat = geodesic_targets(grid, torch.zeros(1, 2, nf.H, nf.W), None, torch.tensor([0]), fallback)
    assert torch.equal(flat, fallback)  # nothing to plan in: the fallback (the ground truth, in training)


def test_tsnet_inputs_geodesic_targets_follow_the_drawn_head(
    splits: tuple[Split, Split], monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    teacher = TPNet(TPNetConfig(k=2)).eval()
    batch = _batch(splits[0], torch.arange(8))
    seen: dict[str, torch.Tensor] = {}

    def fake(
        grids: torch.Tensor,
        prob: torch.Tensor,
        end_prob: torch.Tensor | None,
        heads: torch.Tensor,
        fallback: torch.Tensor,
    ) -> torch.Tensor:
        seen.update(grids=grids, prob=prob, heads=heads)
        return fallback + 1000.0

    monkeypatch.setattr(train_module, "geodesic_targets", fake)
    x, target = tsnet_inputs(batch, torch.Generator().manual_seed(1), True, teacher, 1.0, 2, "geodesic")
    assert bool((target > 500).all())  # every sample took its target from the planner
    assert torch.equal(seen["grids"], batch["grids"])
    want = tsnet_input(seen["prob"][torch.arange(8), seen["heads"]], batch["grids"][:, 0])
    assert torch.allclose(x, want)  # the input is the proposal of the head the target was planned in
    x0, target0 = tsnet_inputs(batch, torch.Generator().manual_seed(1), True, teacher, 0.0, 2, "geodesic")
    assert bool((target0 < 500).all())  # ground-truth masks keep their own path as the target


def test_geodesic_tsnet_targets_need_a_teacher(splits: tuple[Split, Split], tmp_path: Path) -> None:
    with pytest.raises(UserError, match="tsnet_tpnet"):
        train("tsnet", _cfg(tmp_path, tsnet_targets="geodesic"), *splits, GRID, progress=False)
    train("tpnet", _cfg(tmp_path / "tp", max_steps=1), *splits, GRID, progress=False)
    metrics = train(
        "tsnet",
        _cfg(
            tmp_path / "ts",
            tsnet_targets="geodesic",
            tsnet_tpnet=str(tmp_path / "tp" / "best.pt"),
            tsnet_tpnet_share=0.5,
            max_steps=2,
        ),
        *splits,
        GRID,
        progress=False,
    )
    assert np.isfinite(metrics["val_ade_m"])
    assert checkpoints.load(tmp_path / "ts" / "best.pt", "tsnet")["train_config"]["tsnet_targets"] == "geodesic"


def test_resolve_device_cpu_auto_and_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(UserError, match="sees no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(UserError, match="not one of"):
        resolve_device("gpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a machine with two GPUs, process 3 of torchrun
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert resolve_device("cuda") == torch.device("cuda", 1)
    assert resolve_device("auto") == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")


def test_setup_distributed_takes_nccl_between_gpus_and_gloo_between_cpus(monkeypatch: pytest.MonkeyPatch) -> None:
    backends: list[str] = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(train_module.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(train_module.dist, "init_process_group", lambda backend: backends.append(backend))
    monkeypatch.setattr(train_module.dist, "get_rank", lambda: 1)
    monkeypatch.setattr(train_module.dist, "get_world_size", lambda: 2)
    d = setup_distributed(torch.device("cuda", 1))
    assert (d.rank, d.world, d.device, d.main) == (1, 2, torch.device("cuda", 1), False)
    assert setup_distributed(torch.device("cpu")).device == torch.device("cpu")
    assert backends == ["nccl", "gloo"]
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert setup_distributed(torch.device("cpu")) == train_module.Dist(0, 1, torch.device("cpu"))


def test_train_cli_device_cuda_without_a_gpu_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    data = nf.write_dataset(tmp_path / "data", n_train=8, n_val=2, n_test=2)
    args = [
        "train",
        "tsnet",
        "--data",
        str(data),
        "--out",
        str(tmp_path / "run"),
        *ONE_SMALL_EPOCH,
    ]
    assert main([*args, "--device", "cuda"]) == 2
    assert "sees no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "run" / "last.pt").exists()
    assert main([*args, "--device", "auto"]) == 0  # no GPU: auto trains on the CPU
    assert checkpoints.load(tmp_path / "run" / "last.pt", "tsnet")["train_config"]["device"] == "auto"
