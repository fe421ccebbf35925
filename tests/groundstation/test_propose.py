"""`forkpath propose`: the batch interface on the shipped X-junction example, --describe, bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from common.cli import main
from common.grid_geometry import collides

EXAMPLE = Path(__file__).resolve().parents[2] / "groundstation" / "examples" / "x_junction.npz"


def test_describe_prints_the_model_as_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["propose", "--describe"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert (d["rows"], d["cols"], d["k"], d["T"]) == (128, 128, 4, 16)
    assert d["resolution_m"] == pytest.approx(0.05)


@pytest.mark.parametrize("waypoints", ["tsnet", "checked", "geodesic"])
def test_x_junction_is_collision_free_and_diverse(tmp_path: Path, waypoints: str) -> None:
    out = tmp_path / "out.npz"
    assert main(["propose", str(EXAMPLE), "--out", str(out), "--waypoints", waypoints]) == 0
    with np.load(EXAMPLE) as ex, np.load(out) as res:
        grids, exits = ex["grids"], ex["exits"]
        wps, scores, props = res["waypoints"], res["scores"], res["proposals"]
    assert wps.shape == (1, 4, 16, 2) and wps.dtype == np.float32
    assert scores.shape == (1, 4) and props.shape == (1, 4, 128, 128) and props.dtype == np.float16
    clearance = ndimage.distance_transform_edt(grids[0, 0] == 0)
    radius_cells = 0.2 / 0.05
    assert not any(collides(p, clearance, radius_cells) for p in wps[0])
    # diverse: the proposals end near at least two different exits of the junction, metres apart
    ends = wps[0, :, -1]
    nearest = np.linalg.norm(ends[:, None] - exits[None], axis=2).argmin(axis=1)
    assert len(set(nearest.tolist())) >= 2, (ends, exits)
    spread_m = max(np.linalg.norm(a - b) for a in ends for b in ends) * 0.05
    assert spread_m > 1.5


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"grids": np.zeros((1, 4, 128, 128), np.float32)}, "dtype"),
        ({"grids": np.zeros((1, 4, 64, 64), np.uint8)}, "shape"),
        ({"grids": np.full((1, 4, 128, 128), 3, np.uint8)}, "0 or 1"),
        ({"maps": np.zeros((1, 4, 128, 128), np.uint8)}, "no 'grids'"),
    ],
)
def test_bad_inputs_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], arrays: dict[str, np.ndarray], match: str
) -> None:
    src = tmp_path / "in.npz"
    np.savez(src, **arrays)  # type: ignore[arg-type]
    assert main(["propose", str(src), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.npz").exists()


def test_missing_and_unreadable_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["propose", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert main(["propose", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "readable" in capsys.readouterr().err
    assert main(["propose", str(EXAMPLE)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["propose", "--describe", "--weights", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
