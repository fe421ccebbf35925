"""The bounded .npz reader: files written by numpy itself, and the inputs that used to crash or inflate."""

from __future__ import annotations

import io
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.npz import NpzError, read_npz_array

LIMIT = 64 * 1024 * 1024


def _read(path: Path, **kw) -> np.ndarray:
    return read_npz_array(path, "grids", ("|u1",), 4, kw.pop("max_bytes", LIMIT), **kw)


def test_round_trip_of_numpys_own_files(tmp_path: Path) -> None:
    grids = np.random.default_rng(0).integers(0, 2, (3, 4, 16, 8), dtype=np.uint8)
    for save in (np.savez, np.savez_compressed):
        save(tmp_path / "g.npz", grids=grids, other=np.zeros(3))
        assert np.array_equal(_read(tmp_path / "g.npz", trailing_shape=(4, 16, 8)), grids)


def _header_only(path: Path, shape: tuple[int, ...], descr: str = "|u1") -> None:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("grids.npy", buf.getvalue() + b"\0" * 16)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p.write_bytes(b""), "not an .npz"),
        (
            lambda p: (
                np.save(p.with_suffix(".npy"), np.zeros((1, 4, 2, 2), np.uint8)) or p.with_suffix(".npy").rename(p)
            ),
            "not an .npz",
        ),
        (lambda p: _header_only(p, (10**12, 4, 2, 2)), "more than"),
        (lambda p: _header_only(p, (1, 4, 2, 2), "<f8"), "dtype"),
        (lambda p: _header_only(p, (1, 4, 4, 4)), "truncated"),
        (lambda p: np.savez(p, maps=np.zeros(1)), "no 'grids'"),
    ],
)
def test_bad_files_are_one_npz_error(tmp_path: Path, make, match: str) -> None:
    path = tmp_path / "bad.npz"
    make(path)
    with pytest.raises(NpzError, match=match):
        _read(path)


def test_a_compressed_bomb_is_refused_before_it_is_inflated(tmp_path: Path) -> None:
    np.savez_compressed(tmp_path / "bomb.npz", grids=np.zeros((20, 4, 1024, 1024), np.uint8))  # 336 MB of zeros
    assert (tmp_path / "bomb.npz").stat().st_size < 2_000_000
    tracemalloc.start()
    with pytest.raises(NpzError, match="expected"):
        _read(tmp_path / "bomb.npz", trailing_shape=(4, 128, 128))
    with pytest.raises(NpzError, match="more than"):
        _read(tmp_path / "bomb.npz")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 20e6


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_any_bytes_give_an_array_or_npz_error(tmp_path_factory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("npz") / "f.npz"
    path.write_bytes(data)
    try:
        _read(path)
    except NpzError:
        pass


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(0, 2**40), max_size=5),
    st.sampled_from(["|u1", "<f4", "|b1", "<U3", "|O"]),
    st.binary(max_size=64),
)
def test_any_header_gives_an_array_or_npz_error(tmp_path_factory, shape, descr, body) -> None:
    path = tmp_path_factory.mktemp("npz") / "f.npz"
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": tuple(shape)})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("grids.npy", buf.getvalue() + body)
    try:
        _read(path)
    except NpzError:
        pass


def test_an_empty_array_with_absurd_sides_is_refused_in_one_line(tmp_path):
    """Found by the fuzz test above: (0, 4894, 2189823, 860630532) holds no byte, and numpy cannot make it."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "|u1", "fortran_order": False, "shape": (0, 4894, 2189823, 860630532)}
    )
    path = tmp_path / "empty.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("grids.npy", header.getvalue())  # numpy's own header writer (magic included), no data
    with pytest.raises(NpzError, match="empty shape"):
        read_npz_array(path, "grids", ("|u1",), 4, 64 << 20)
