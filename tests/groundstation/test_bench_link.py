"""`forkpath bench link`: its options and errors (the link itself: tests/sim/test_link_faults.py), and the maps
it sends (the onboard mapper over the simulated camera)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from common.cli import main as cli_main
from common.messages import MAP_CLASSES, Header, LocalMap, decode, encode
from groundstation.evaluation import bench_link
from sim.link_faults import CLEAN, ISSUE_CONDITIONS, Condition


def args(**kw: object) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_link.add_arguments(parser)
    parser.add_argument("--out", default="out/bench")
    ns = parser.parse_args([])
    for key, value in kw.items():
        setattr(ns, key, value)
    return ns


def test_the_asked_condition_runs_after_a_clean_baseline():
    opts = bench_link.options_from_args(args(loss=0.1, delay_ms=200.0, transports="udp,tcp"))
    assert opts.conditions == (CLEAN, Condition(0.1, 200.0)) and opts.transports == ("udp", "tcp")
    assert bench_link.options_from_args(args(loss=0.0, delay_ms=0.0)).conditions == (CLEAN,)
    assert bench_link.options_from_args(args(issue_table=True)).conditions == ISSUE_CONDITIONS
    assert [c.name for c in ISSUE_CONDITIONS] == ["clean", "200 ms", "10 % loss + 200 ms", "30 % loss + 200 ms"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--loss", "1.5"], "--loss"),
        (["--loss", "nan"], "--loss"),
        (["--delay-ms", "-1"], "--delay-ms"),
        (["--transports", "tcp,sctp"], "--transports"),
        (["--window-s", "0"], "--window-s"),
    ],
)
def test_bad_options_are_one_line(capsys, argv, message):
    assert cli_main(["bench", "link", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("forkpath bench: error: ") and message in err[0], err


@pytest.mark.slow
def test_simulated_maps_are_real_maps_and_pack_small():
    grids = bench_link.simulated_maps(n=6)
    assert grids.shape == (6, 4, 128, 128)
    assert np.all(grids[:, MAP_CLASSES].sum(axis=1) == 1)
    assert grids[:, 0].sum() > 100 and grids[:, 1].sum() > 1000  # walls and free space were seen
    for i, grid in enumerate(grids):
        payload = encode(LocalMap(Header("drone1", i, 1), grid, 0.05, 0.0, 0.0, 0.0, -1.0))
        assert len(payload) < 2048, len(payload)  # 65,747 B as one byte per cell and channel
        assert np.array_equal(decode(payload, LocalMap).grid, grid)  # type: ignore[union-attr]
