"""What a forger does to a store with any SQLite client: change rows under the triggers,
then recompute the chain's digests (the seal is what such a forger cannot redo)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from bench.integrity.chain import GENESIS, record_digest
from bench.store import Store


def tamper(path: Path, *statements: str) -> None:
    """What a forger with any SQLite client does: drop the triggers, change, put them back."""
    with sqlite3.connect(path) as conn:
        triggers = conn.execute("SELECT name, sql FROM sqlite_master WHERE type = 'trigger'"
                                ).fetchall()
        for name, _ in triggers:
            conn.execute(f"DROP TRIGGER {name}")
        for statement in statements:
            conn.execute(statement)
        for _, sql in triggers:
            conn.execute(sql)


def recompute_chain(path: Path, run_id: int) -> None:
    """The forger's next step: every digest recomputed from the edited rows."""
    with Store.open(path) as store:
        records = store.chain_records(run_id)
        contents = [store.chained_content(run_id, r.covers) for r in records]
    previous, updates = GENESIS, []
    for r, content in zip(records, contents, strict=True):
        digest = record_digest(previous, r.n, content)
        updates.append(f"UPDATE chain SET content_sha256 = '{content}', digest = '{digest}' "
                       f"WHERE run_id = {run_id} AND n = {r.n}")
        previous = digest
    tamper(path, *updates)
