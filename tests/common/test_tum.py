"""TUM trajectory files: round trip, files written by other tools, and one clear error per bad line."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.tum import TumError, read_tum, write_tum


class TestTum:
    def test_round_trip(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        stamps = np.cumsum(rng.integers(1, 10**8, 50)) + 1_700_000_000_123_456_789
        pos = rng.normal(0, 10, (50, 3))
        q = rng.normal(size=(50, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        write_tum(tmp_path / "t.tum", stamps, pos, q)
        back = read_tum(tmp_path / "t.tum")
        assert np.array_equal(back.stamps_ns, stamps)  # nanoseconds exact, even for epoch stamps
        assert np.allclose(back.positions, pos, atol=1e-9) and np.allclose(back.quats_wxyz, q, atol=1e-8)
        first = (tmp_path / "t.tum").read_text().splitlines()[1].split()
        assert float(first[7]) == pytest.approx(q[0, 0], abs=1e-8)  # qw last, as TUM wants

    def test_reads_other_tools_files(self, tmp_path: Path) -> None:
        (tmp_path / "evo.txt").write_text("# from evo\n\n1.5 1 2 3 0 0 0 1\n1.6e0 1 2 3 0 0 0.7071068 0.7071068\n")
        t = read_tum(tmp_path / "evo.txt")
        assert t.stamps_ns.tolist() == [1_500_000_000, 1_600_000_000]
        assert np.allclose(t.quats_wxyz[0], [1, 0, 0, 0]) and t.pose(1).yaw_rad == pytest.approx(math.pi / 2)
        rows = list(t)
        assert rows[1][0] == 1_600_000_000 and rows[1][1].east_m == 2.0

    @pytest.mark.parametrize(
        "line, match",
        [
            ("1.0 1 2 3 0 0 0", "expected 8 fields"),
            ("1.0 1 2 x 0 0 0 1", "not numbers"),
            ("1.0 1 2 nan 0 0 0 1", "NaN"),
            ("1.0 1 2 3 0 0 0 2", "quaternion norm"),
            ("0.5 1 2 3 0 0 0 1", "does not increase"),
            ("-1 1 2 3 0 0 0 1", "not numbers|increase"),
        ],
    )
    def test_malformed_lines(self, tmp_path: Path, line: str, match: str) -> None:
        (tmp_path / "bad.tum").write_text(f"1.0 0 0 0 0 0 0 1\n{line}\n")
        with pytest.raises(TumError, match=match) as info:
            read_tum(tmp_path / "bad.tum")
        assert "bad.tum:2" in str(info.value)

    def test_empty_and_missing(self, tmp_path: Path) -> None:
        (tmp_path / "empty.tum").write_text("# nothing\n")
        with pytest.raises(TumError, match="no poses"):
            read_tum(tmp_path / "empty.tum")
        with pytest.raises(TumError, match="not found"):
            read_tum(tmp_path / "none.tum")
        with pytest.raises(TumError):
            write_tum(tmp_path / "x.tum", [2, 1], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2)
