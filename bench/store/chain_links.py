"""The store's part of a run's digest chain (``bench.integrity.chain``): each write adds its
record in the same transaction; the verification reads them back through these methods."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from bench.integrity.chain import (
    COVERED_COLUMNS,
    GENESIS,
    WHOLLY_CHAINED,
    ChainRecord,
    Seal,
    content_digest,
    record_digest,
)
from bench.integrity.verification import uncovered

if TYPE_CHECKING:
    pass

from bench.store.files import RunKey, StoreFile


class ChainLinks(StoreFile):
    """Chain records and seals of a run."""

    def _link(self, conn: sqlite3.Connection, run_id: int,
              covers: dict[str, tuple[int, int]]) -> tuple[int, str]:
        """Add the run's next chain record over the rows just written (same transaction);
        returns its number and digest."""
        content = content_digest(self._covered_rows(conn, run_id, covers))
        last = conn.execute("SELECT n, digest FROM chain WHERE run_id = ? ORDER BY n DESC "
                            "LIMIT 1", (run_id,)).fetchone()
        n, previous = (1, GENESIS) if last is None else (last[0] + 1, last[1])
        digest = record_digest(previous, n, content)
        conn.execute("INSERT INTO chain (run_id, n, covers, content_sha256, digest) VALUES "
                     "(?,?,?,?,?)", (run_id, n, json.dumps({k: list(v) for k, v in
                                                           covers.items()}), content, digest))
        return n, digest

    @staticmethod
    def _covered_rows(conn: sqlite3.Connection, run_id: int,
                      covers: dict[str, Any]) -> Iterator[tuple[str, tuple[Any, ...]]]:
        for name, (first, last) in covers.items():
            table, columns = COVERED_COLUMNS[name]
            owner = "id" if table == "runs" else "run_id"
            # by the rowid range; `+` keeps SQLite off the (run_id, …) index, which would
            # scan every row of the run for each record
            cur = conn.execute(f"SELECT {columns} FROM {table} WHERE id BETWEEN ? AND ? AND "
                               f"+{owner} = ? ORDER BY id", (first, last, run_id))
            cur.row_factory = None
            for row in cur:
                yield name, row

    def chain_records(self, run: RunKey) -> list[ChainRecord]:
        """The run's chain as stored, in order (empty before schema v4)."""
        if not self._has_table("chain"):
            return []
        rows = self._query("SELECT n, covers, content_sha256, digest FROM chain WHERE "
                           "run_id = ? ORDER BY n", (self._ref(run).id,))
        return [ChainRecord(r["n"], json.loads(r["covers"]), r["content_sha256"],
                            r["digest"]) for r in rows]

    def chained_content(self, run: RunKey, covers: dict[str, Any]) -> str:
        """The digest of the rows a record covers, recomputed from the file as it is now."""
        ref = self._ref(run)
        with self._lock:
            return content_digest(list(self._covered_rows(self._conn, ref.id, covers)))

    def unchained_rows(self, run: RunKey, records: Sequence[ChainRecord]) -> dict[str, int]:
        """Rows of the run that no record covers, counted per table (none when intact)."""
        ref, stray = self._ref(run), {}
        for table in WHOLLY_CHAINED:
            n = uncovered([i for (i,) in self._rows(
                f"SELECT id FROM {table} WHERE run_id = ?", (ref.id,))],
                [r.covers[table] for r in records if table in r.covers])
            if n:
                stray[table] = n
        return stray

    def seal(self, run: RunKey) -> Seal | None:
        """The bench's seal of the run, or None (running, interrupted, or no bench key)."""
        if not self._has_table("seals"):
            return None
        found = self.get_run(run)
        rows = self._query("SELECT * FROM seals WHERE run_id = ?", (found.id,))
        if not rows:
            return None
        r = rows[0]
        return Seal(found.uid, r["n"], r["head"], r["signer"], r["certificate"],
                    bytes(r["signature"]), r["sealed_at"])

    def predates_chains(self, run: RunKey) -> bool:
        """True for a run that started before this store could chain records (schema v4)."""
        ref = self._ref(run)
        [(since,)] = self._rows("SELECT min(id) FROM audit WHERE action IN ('store.create', "
                                "'store.migrate') AND json_extract(detail, '$.to_version') "
                                ">= 4")
        [(started,)] = self._rows("SELECT min(id) FROM audit WHERE action = 'run.start' AND "
                                  "run_id = ?", (ref.id,))
        return since is None or (started is not None and started < since)
