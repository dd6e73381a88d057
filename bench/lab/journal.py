"""The bench's journal (its SQLite store) as the sync reads it: read-only, through WAL, so
the bench's writer never waits on it, table by table in the lab's column order."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from bench.errors import UserInputError
from bench.lab.schema import check_mirror, mirror_columns
from bench.store import Store


class Journal:
    """A read-only connection to the journal at ``path`` (migrated once, by a normal open,
    so that it has its ``store_uid``)."""

    def __init__(self, path: Path) -> None:
        with Store.open(path) as store:  # creates the v5 identity if the store lacks it
            self.store_uid = store.store_uid()
        self.path = path
        self._conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True,
                                     isolation_level=None, check_same_thread=False,
                                     timeout=10)
        check_mirror(self._conn)

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def rows(self, table: str, where: str, args: Sequence[Any] = (), *,
             after_id: int = 0, limit: int = -1) -> list[tuple[Any, ...]]:
        """``table``'s rows (the lab's columns, in order) where ``where``, by id."""
        cols = ", ".join(c.name for c in mirror_columns()[table])
        cur = self._conn.execute(f"SELECT {cols} FROM {table} WHERE ({where}) AND id > ? "
                                 "ORDER BY id LIMIT ?", (*args, after_id, limit))
        return cur.fetchall()

    def chunks(self, table: str, where: str, args: Sequence[Any], size: int,
               after_id: int = 0) -> Iterator[list[tuple[Any, ...]]]:
        """The rows after ``after_id`` in chunks of at most ``size``, each read when it is
        wanted."""
        after = after_id
        while True:
            rows = self.rows(table, where, args, after_id=after, limit=size)
            if not rows:
                return
            yield rows
            after = rows[-1][0]
            if len(rows) < size:
                return

    def ended_runs(self) -> list[tuple[int, str]]:
        """(id, uid) of every run that has ended, oldest first."""
        return self._conn.execute("SELECT id, uid FROM runs WHERE status <> 'running' "
                                  "ORDER BY id").fetchall()

    def recording(self) -> bool:
        """Whether a run is in progress on the bench (its writer committing samples)."""
        return self._conn.execute("SELECT 1 FROM runs WHERE status = 'running' LIMIT 1"
                                  ).fetchone() is not None

    def chain_heads(self) -> dict[int, str]:
        """Each run's last chain digest (SQLite takes the bare column from the max row)."""
        return {r: d for r, d, _ in self._conn.execute(
            "SELECT run_id, digest, max(n) FROM chain GROUP BY run_id")}

    def head(self) -> tuple[int | None, str | None]:
        """The journal's last audit id and its newest run's uid (for the heartbeat)."""
        [(audit,)] = self._conn.execute("SELECT max(id) FROM audit").fetchall()
        last = self._conn.execute("SELECT uid FROM runs ORDER BY id DESC LIMIT 1").fetchone()
        return audit, None if last is None else last[0]


def open_journal(path: str | Path) -> Journal:
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"{path}: no store there; give the bench's [store] path")
    return Journal(path)
