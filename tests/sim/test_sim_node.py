"""`forkpath sim`: the CLI verbs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.cli import main
from common.realsense import Playback
from common.tum import read_tum
from sim.world import load_world
from sim.world_gen import generate_world

SMALL = [
    "--set",
    "camera.width_px=64",
    "--set",
    "camera.height_px=48",
    "--set",
    "camera.fps=10",
    "--set",
    "sim.vio_hz=30",
]


class TestCli:
    def test_record(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "rec"
        argv = [
            "sim",
            "record",
            "--out",
            str(out),
            "--world",
            "maze",
            "--seed",
            "3",
            "--route",
            "left,straight",
            "--duration",
            "1.0",
            *SMALL,
        ]
        assert main(argv) == 0
        assert "wrote 11 depth frames" in capsys.readouterr().out
        assert len(list(Playback(out / "depth.db3"))) == 11
        assert len(read_tum(out / "vio.tum")) == 31
        assert load_world(out / "world.yaml").route == ["left", "straight"]
        assert main(argv) == 2  # refuses to overwrite
        assert "refusing to overwrite" in capsys.readouterr().err

    def test_record_along_csv_path(self, tmp_path: Path) -> None:
        (tmp_path / "p.csv").write_text("# north,east\n0.5,0\n3.5,0\n")
        argv = [
            "sim",
            "record",
            "--out",
            str(tmp_path / "r"),
            "--world",
            "test_room",
            "--path",
            str(tmp_path / "p.csv"),
            *SMALL,
        ]
        assert main(argv) == 0
        truth = read_tum(tmp_path / "r" / "truth.tum")
        assert truth.positions[-1][:2] == pytest.approx([3.5, 0.0], abs=0.05)  # last 30 Hz sample

    @pytest.mark.parametrize(
        "extra, message",
        [
            (["--world", "nowhere"], "neither a kind"),
            (["--world", "corridor_L", "--route", "straight"], "cannot be passed"),
            (["--world", "corridor_L", "--path", "/nonexistent.csv"], "path file"),
            (["--world", "corridor_L", "--set", "camera.preset=d999"], "preset"),
        ],
    )
    def test_record_user_errors(
        self, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
    ) -> None:
        code = main(["sim", "record", "--out", str(tmp_path / "r"), *extra, *SMALL])
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err

    def test_worlds_verbs(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["sim", "worlds", "list"]) == 0
        listed = capsys.readouterr().out
        assert "corridor_X" in listed and "test_room" in listed
        assert main(["sim", "worlds", "generate", "rooms", "--seed", "2", "--out", str(tmp_path / "w.yaml")]) == 0
        assert np.array_equal(
            load_world(tmp_path / "w.yaml").occupancy(1.0, 0.1)[0], generate_world("rooms", 2).occupancy(1.0, 0.1)[0]
        )
        assert main(["sim", "worlds", "generate", "rooms", "--out", str(tmp_path / "w.yaml")]) == 2
        png = tmp_path / "w.png"
        assert main(["sim", "worlds", "show", str(tmp_path / "w.yaml"), "--png", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def test_no_verb(self, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["sim"]) == 2
        assert "choose a verb" in capsys.readouterr().err
