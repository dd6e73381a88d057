"""The lab's mirror of the journal (no server needed): frozen at journal v4, and a journal
with a column the lab does not hold is refused rather than synced without it."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from bench.errors import UserInputError
from bench.integrity.chain import COVERED_COLUMNS
from bench.lab.schema import MIRRORED, check_mirror, mirror_columns
from bench.store import Store


def test_the_mirror_holds_every_covered_column_of_the_chain() -> None:
    cols = {t: {c.name for c in mirror_columns()[t]} for t in MIRRORED}
    for table, columns in COVERED_COLUMNS.values():
        assert {c.strip() for c in columns.split(",")} <= cols[table]


def test_a_journal_with_a_column_the_lab_lacks_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    Store.open(path).close()
    conn = sqlite3.connect(path)
    try:
        check_mirror(conn)  # today's journal: every column mirrored
        conn.execute("ALTER TABLE samples ADD COLUMN hx REAL")
        with pytest.raises(UserInputError, match=r"^the journal's samples has column\(s\) hx "
                                                 "that this lab schema does not hold"):
            check_mirror(conn)
    finally:
        conn.close()
