"""SQLite storage files (`.db3`: RealSense recordings, ROS 2 bags) cut short or damaged: `salvage_db3` copies
what is still readable into a new file, so that a recording stopped at any byte replays what it has.
Only the standard library's sqlite3; the source file is only ever read.
"""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path


class Db3Error(ValueError):
    """Nothing could be salvaged: not a SQLite file, or not even its schema is readable."""


_SQLITE_MAGIC = b"SQLite format 3\x00"
# Message rows are numbered 1, 2, ... in the order they were written; after this many unreadable ids in a row
# the rest of the file is taken as lost (a frame is three rows, a lost page a few frames).
_SALVAGE_MISSES = 256
_SQL_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_SQL_CREATE = re.compile(r"CREATE (TABLE|INDEX|UNIQUE INDEX) ", re.IGNORECASE)


def is_sqlite(p: Path) -> bool:
    """The file starts as a SQLite database does."""
    with p.open("rb") as fh:
        return fh.read(16) == _SQLITE_MAGIC


def salvage_db3(src: Path, dst: Path) -> int:
    """Copy the readable rows of a damaged .db3 (cut at any byte: a copy or a recorder that stopped short) into
    a new file `dst`; returns the message rows kept. RealSense recordings and ROS 2 bags both keep their
    messages in a `messages` table with ids in writing order, and their topics in other, small tables.

    SQLite trusts the page count in its header, so a file cut short reads as malformed from the first page
    on: the copy is taken of the whole pages only, with the header's count set to them. Then every table
    but `messages` is copied whole and messages are read one id at a time, keeping each readable row (a row
    whose page or blob was cut off is skipped). The source is only read."""
    with src.open("rb") as fh:
        header = fh.read(100)
    if len(header) < 100 or not header.startswith(_SQLITE_MAGIC):
        raise Db3Error(f"{src}: not a SQLite recording")
    page = int.from_bytes(header[16:18], "big")
    page = 65536 if page == 1 else page
    n_pages = src.stat().st_size // page
    if n_pages < 1:
        raise Db3Error(f"{src}: not even one whole SQLite page")
    cut = dst.with_name(dst.name + ".pages")
    with src.open("rb") as fh, cut.open("wb") as out_fh:  # copied in chunks: a recording may be larger than memory
        left = n_pages * page
        while left > 0 and (chunk := fh.read(min(left, 1 << 20))):
            out_fh.write(chunk)
            left -= len(chunk)
        out_fh.seek(28)
        out_fh.write(n_pages.to_bytes(4, "big"))  # the in-header database size
    kept = 0
    try:
        con = sqlite3.connect(f"file:{cut}?mode=ro", uri=True)
        out = sqlite3.connect(dst)
        try:
            tables = con.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL").fetchall()
            for name, sql in tables:  # the schema is the damaged file's text: run only plain CREATE statements
                if not (_SQL_NAME.fullmatch(name) and _SQL_CREATE.match(sql) and ";" not in sql):
                    raise Db3Error(f"{src}: unexpected schema entry {name!r}")
                out.execute(sql)
            for name, _sql in tables:
                if name in ("messages", "timestamp_idx") or name.startswith("sqlite_"):
                    continue
                rows = con.execute(f'SELECT * FROM "{name}"').fetchall()  # table names from the schema
                if rows:
                    out.executemany(f'INSERT INTO "{name}" VALUES ({",".join("?" * len(rows[0]))})', rows)
            misses, row_id = 0, 1
            while misses < _SALVAGE_MISSES:
                try:
                    row = con.execute("SELECT * FROM messages WHERE id = ?", (row_id,)).fetchone()
                except sqlite3.DatabaseError:
                    row = None
                if row is None:
                    misses += 1
                else:
                    misses = 0
                    kept += 1
                    out.execute(f"INSERT INTO messages VALUES ({','.join('?' * len(row))})", row)
                row_id += 1
            out.commit()
        finally:
            out.close()
            con.close()
    except sqlite3.DatabaseError as exc:
        raise Db3Error(f"{src}: nothing readable in this recording ({exc})") from None
    finally:
        cut.unlink(missing_ok=True)
    return kept
