"""Salvaging a SQLite storage file cut at an arbitrary byte: every readable row, in order, the source untouched."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.db3 import Db3Error, is_sqlite, salvage_db3


def _storage(path: Path, n: int) -> list[bytes]:
    """A ROS 2 style storage file: a small topics table, then n messages of 20 KB of noise each."""
    rng = np.random.default_rng(0)
    blobs = [rng.integers(0, 256, 20_000, dtype=np.uint8).tobytes() for _ in range(n)]
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL)")
    con.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, data BLOB NOT NULL)")
    con.execute("INSERT INTO topics VALUES (1, '/depth')")
    for k, blob in enumerate(blobs):
        con.execute("INSERT INTO messages VALUES (?, 1, ?)", (k + 1, blob))
    con.commit()
    con.close()
    return blobs


@pytest.mark.parametrize("frac", [0.25, 0.5, 0.9, 0.9999])
def test_the_rows_before_the_cut_come_back_whole(tmp_path: Path, frac: float) -> None:
    blobs = _storage(tmp_path / "whole.db3", 40)
    data = (tmp_path / "whole.db3").read_bytes()
    cut = tmp_path / "cut.db3"
    cut.write_bytes(data[: int(len(data) * frac)])
    before = cut.read_bytes()
    kept = salvage_db3(cut, tmp_path / "salvaged.db3")
    con = sqlite3.connect(tmp_path / "salvaged.db3")
    rows = con.execute("SELECT id, data FROM messages ORDER BY id").fetchall()
    assert con.execute("SELECT name FROM topics").fetchall() == [("/depth",)]
    con.close()
    assert kept == len(rows) and int(40 * frac) - 3 <= len(rows) < 40
    assert [i for i, _ in rows] == list(range(1, len(rows) + 1))  # a prefix, in order
    assert all(blob == blobs[i - 1] for i, blob in rows)  # every kept row is the row that was written
    assert cut.read_bytes() == before and not (tmp_path / "salvaged.db3.pages").exists()


def test_what_is_not_sqlite_is_refused(tmp_path: Path) -> None:
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"not a database" * 100)
    assert not is_sqlite(junk)
    with pytest.raises(Db3Error, match="not a SQLite"):
        salvage_db3(junk, tmp_path / "out.db3")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("db3") / "storage.db3"
    _storage(path, 12)
    return path


def test_salvage_runs_no_sql_of_the_damaged_file_but_plain_creates(tmp_path: Path) -> None:
    """A hostile .db3 whose schema text would make the salvaging copy ATTACH (create) a file elsewhere."""
    import sqlite3

    path = tmp_path / "hostile.db3"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB)")
    con.execute("PRAGMA writable_schema=ON")
    victim = tmp_path / "victim.db"
    con.execute("INSERT INTO sqlite_master VALUES ('table', 'x', 'x', 0, ?)", (f"ATTACH DATABASE '{victim}' AS v",))
    con.commit()
    con.close()
    with pytest.raises(Db3Error):
        salvage_db3(path, tmp_path / "copy.db3")
    assert not victim.exists()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=8))
def test_salvage_of_any_damage_gives_frames_or_one_recording_error(
    recording: Path, tmp_path: Path, cut: float, flips: list[tuple[float, int]]
) -> None:
    path = recording
    data = bytearray(path.read_bytes()[: int(path.stat().st_size * cut)])
    for where, value in flips:
        if data:
            data[min(int(where * len(data)), len(data) - 1)] = value
    damaged, copy = tmp_path / "damaged.db3", tmp_path / "copy.db3"
    damaged.write_bytes(bytes(data))
    copy.unlink(missing_ok=True)
    try:
        kept = salvage_db3(damaged, copy)
    except Db3Error:
        return
    assert kept >= 0 and copy.is_file()
