"""bench.store.schema: the version is recorded, migrations run in order inside one
transaction, a newer store and another program's file are refused (and left untouched).

The code knows one schema version; the migration path is tested by adding a v2 step here,
applied to a v1 store written by ``Store``.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from bench.errors import UserInputError
from bench.store import Store
from bench.store.schema import (
    APPLICATION_ID,
    MIGRATIONS,
    SCHEMA_VERSION,
    Migration,
    migrate,
    user_version,
)


@pytest.fixture
def path(tmp_path: Path) -> Path:
    return tmp_path / "magbench.sqlite"


def raw(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(path, isolation_level=None)


def v1_store(path: Path) -> int:
    """A store at the current version with one running run; returns the run id."""
    with Store.open(path) as store:
        return store.create_run("p", "1", {}, {}, {}, "op").id


def tables(conn: sqlite3.Connection) -> set[str]:
    return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}


def test_a_new_store_records_its_version_once(path: Path) -> None:
    v1_store(path)
    Store.open(path).close()  # a second open migrates nothing
    conn = raw(path)
    assert user_version(conn) == SCHEMA_VERSION == len(MIGRATIONS)
    assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert {"runs", "samples", "events", "results", "measurements", "audit"} <= tables(conn)
    conn.close()
    with Store.open(path) as store:
        [created] = store.audit()[:1]
        assert created.action == "store.create"
        assert created.detail == {"from_version": 0, "to_version": SCHEMA_VERSION}
        assert [e.action for e in store.audit()].count("store.create") == 1


def test_a_newer_store_is_refused(path: Path) -> None:
    v1_store(path)
    conn = raw(path)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(UserInputError) as info:
        Store.open(path)
    assert str(info.value) == (f"store schema v{SCHEMA_VERSION + 1} is newer than this "
                               f"magbench (v{SCHEMA_VERSION}); upgrade magbench")


V2 = Migration(SCHEMA_VERSION + 1, "runs get a site", (
    "ALTER TABLE runs ADD COLUMN site TEXT",
    "UPDATE runs SET site = 'lab' WHERE site IS NULL",
))


def test_an_older_store_is_migrated_and_keeps_its_data(path: Path) -> None:
    run_id = v1_store(path)
    conn = raw(path)
    assert migrate(conn, MIGRATIONS + (V2,)) == (SCHEMA_VERSION, SCHEMA_VERSION + 1)
    assert user_version(conn) == SCHEMA_VERSION + 1
    assert conn.execute("SELECT id, site FROM runs").fetchall() == [(run_id, "lab")]
    assert migrate(conn, MIGRATIONS + (V2,)) == (SCHEMA_VERSION + 1,) * 2  # nothing to do
    conn.close()
    with pytest.raises(UserInputError, match="newer than this magbench"):
        Store.open(path)  # this code knows only the versions before V2


def test_a_failing_step_leaves_the_old_version_intact(path: Path) -> None:
    v1_store(path)
    broken = Migration(SCHEMA_VERSION + 1, "broken",
                       ("CREATE TABLE extra (a)", "ALTER TABLE no_such_table ADD COLUMN b"))
    conn = raw(path)
    with pytest.raises(sqlite3.OperationalError, match="no_such_table"):
        migrate(conn, MIGRATIONS + (broken,))
    assert user_version(conn) == SCHEMA_VERSION
    assert "extra" not in tables(conn)
    assert not conn.in_transaction
    conn.close()
    Store.open(path).close()


def test_a_failing_first_step_creates_nothing(path: Path) -> None:
    conn = raw(path)
    bad = (Migration(1, "bad", (*MIGRATIONS[0].statements[:3], "NOT SQL")),)
    with pytest.raises(sqlite3.OperationalError):
        migrate(conn, bad)
    assert user_version(conn) == 0 and tables(conn) == set()
    conn.close()


def test_another_programs_sqlite_file_is_refused_untouched(path: Path) -> None:
    conn = raw(path)
    conn.execute("CREATE TABLE customers (name TEXT)")
    conn.close()
    before = path.read_bytes()
    with pytest.raises(UserInputError, match="not a magbench store"):
        Store.open(path)
    assert path.read_bytes() == before
    assert not Path(f"{path}-wal").exists()


def test_a_file_that_is_not_sqlite_is_refused_untouched(path: Path) -> None:
    path.write_text("t_s,gx,gy,gz,mx,my,mz\n0,0,0,9.8,40,0,30\n")
    before = path.read_bytes()
    with pytest.raises(UserInputError, match="not a magbench store"):
        Store.open(path)
    assert path.read_bytes() == before
