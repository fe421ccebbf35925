"""Pose files as other tools write them (TUM, EuRoC / ASL data.csv, KITTI 3x4 matrices): known poses back, one
clear error per bad line, and fuzzed text that is either read or refused with PoseFileError."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.frames import quat_from_euler, quat_to_matrix
from common.pose_files import MAX_POSE_FILE_BYTES, PoseFileError, detect_format, read_pose_file
from common.tum import write_tum

N = 20
STAMPS_NS = 1_403_636_579_763_555_584 + np.arange(N, dtype=np.int64) * 5_000_000  # EuRoC-like, 200 Hz
POS = np.stack([np.linspace(0, 1, N), np.linspace(2, 3, N), np.full(N, 0.5)], axis=1)
QUATS = np.stack([quat_from_euler(0.1, -0.2, 0.05 * k) for k in range(N)])


def euroc_text() -> str:
    head = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"
    rows = [
        ",".join([str(int(s)), *(f"{v:.9f}" for v in p), *(f"{v:.9f}" for v in q), "0.1", "0.2", "0.3"])
        for s, p, q in zip(STAMPS_NS, POS, QUATS, strict=True)
    ]
    return "\n".join([head + ", v_x, v_y, v_z", *rows]) + "\n"


def kitti_rows() -> list[str]:
    out = []
    for p, q in zip(POS, QUATS, strict=True):
        m = np.concatenate([quat_to_matrix(q), p[:, None]], axis=1)
        out.append(" ".join(f"{v:.9e}" for v in m.reshape(-1)))
    return out


def same_rotation(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(np.abs(np.sum(a * b, axis=1)), 1.0, atol=1e-8))  # q and -q are one rotation


def test_euroc_csv(tmp_path: Path) -> None:
    (tmp_path / "data.csv").write_text(euroc_text())
    assert detect_format(tmp_path / "data.csv") == "euroc"
    t = read_pose_file(tmp_path / "data.csv")
    assert np.array_equal(t.stamps_ns, STAMPS_NS) and np.allclose(t.positions, POS, atol=1e-9)
    assert same_rotation(t.quats_wxyz, QUATS)
    (tmp_path / "traj.txt").write_text(euroc_text())  # no suffix to go by: the ns stamps tell
    assert detect_format(tmp_path / "traj.txt") == "euroc"


def test_kitti_with_times_txt_and_with_a_stamp_column(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "00.txt").write_text("\n".join(kitti_rows()) + "\n")
    (tmp_path / "a" / "times.txt").write_text("".join(f"{k * 0.1:.6e}\n" for k in range(N)))
    t = read_pose_file(tmp_path / "a" / "00.txt")
    assert detect_format(tmp_path / "a" / "00.txt") == "kitti"
    assert t.stamps_ns.tolist() == [k * 100_000_000 for k in range(N)]
    assert np.allclose(t.positions, POS, atol=1e-8) and same_rotation(t.quats_wxyz, QUATS)
    (tmp_path / "b.txt").write_text("".join(f"{1.5 + k * 0.05:.3f} {r}\n" for k, r in enumerate(kitti_rows())))
    t2 = read_pose_file(tmp_path / "b.txt", "kitti")
    assert t2.stamps_ns[1] == 1_550_000_000 and np.allclose(t2.positions, POS, atol=1e-8)


def test_tum_is_read_as_before(tmp_path: Path) -> None:
    write_tum(tmp_path / "t.tum", STAMPS_NS, POS, QUATS)
    t = read_pose_file(tmp_path / "t.tum")
    assert detect_format(tmp_path / "t.tum") == "tum" and np.array_equal(t.stamps_ns, STAMPS_NS)


@pytest.mark.parametrize(
    ("name", "text", "fmt", "expected"),
    [
        ("data.csv", "#t,x\n1403636579763555584,1,2,3,1,0,0\n", "euroc", "data.csv:2: expected at least 8 columns"),
        ("data.csv", "1.5,1,2,3,1,0,0,0\n", "euroc", "data.csv:1: the timestamp '1.5' is not integer nanoseconds"),
        ("data.csv", "10,0,0,0,1,0,0,0\n10,0,0,0,1,0,0,0\n", "euroc", "data.csv:2: timestamp does not increase"),
        ("data.csv", "10,0,0,0,2,0,0,0\n", "euroc", "data.csv:1: quaternion norm 2.0000 is not 1"),
        ("k.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n", "kitti", "k.txt:1: 12 numbers and no stamps"),
        ("k.txt", "0 1 0 0 0 1 0 0 0 0 1 0 0\n", "kitti", "k.txt:1: the 3x3 part is not a rotation"),
        ("k.txt", "0 1 0 0 0 0 1 0 0 0 0 1 nan\n", "kitti", "k.txt:1: NaN or inf"),
        ("x.txt", "1 2 3\n", "auto", "x.txt:1: 3 fields"),
        ("e.txt", "# nothing\n", "auto", "e.txt: no poses"),
    ],
)
def test_bad_files_name_the_line(tmp_path: Path, name: str, text: str, fmt: str, expected: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises(PoseFileError) as exc:
        read_pose_file(tmp_path / name, fmt)
    assert expected in str(exc.value)


def test_oversize_files_are_refused_before_reading(tmp_path: Path) -> None:
    big = tmp_path / "big.csv"
    with big.open("wb") as f:
        f.truncate(MAX_POSE_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(PoseFileError, match="more than"):
        read_pose_file(big)


LINE = st.lists(
    st.one_of(
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.integers(-(2**70), 2**70).map(str),
        st.text(alphabet="0123456789.,-+eE naif#", max_size=12),
    ),
    max_size=18,
).map(lambda f: ",".join(f) if len(f) % 2 else " ".join(f))


@settings(max_examples=300, deadline=1000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(LINE, max_size=12), fmt=st.sampled_from(["auto", "tum", "euroc", "kitti"]), csv=st.booleans())
def test_fuzz_pose_files(tmp_path: Path, lines: list[str], fmt: str, csv: bool) -> None:
    path = tmp_path / ("fuzz.csv" if csv else "fuzz.txt")
    path.write_text("\n".join(lines))
    try:
        t = read_pose_file(path, fmt)
    except PoseFileError:
        return
    assert len(t) >= 1 and np.all(np.diff(t.stamps_ns) > 0)
    assert np.all(np.isfinite(t.positions)) and np.allclose(np.linalg.norm(t.quats_wxyz, axis=1), 1.0)
