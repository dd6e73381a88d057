"""The lab schema: ``migrate`` creates it once (twice is a no-op), the mirror keeps the
journal's columns and types, and a client refuses a lab store it cannot use."""

from __future__ import annotations

import psycopg
import pytest

from bench.errors import UserInputError
from bench.lab.schema import check_version, lab_schema_version, migrate, mirror_columns

pytestmark = pytest.mark.postgres


def test_a_throwaway_server_gives_each_test_its_own_database(pg) -> None:
    a, b = pg.new_database(), pg.new_database()
    assert a != b
    with psycopg.connect(a) as conn:
        assert conn.execute("SELECT current_setting('fsync')").fetchone()[0] == "off"


def test_migrate_creates_the_schema_once_and_a_second_run_changes_nothing(pg) -> None:
    url = pg.new_database()
    assert migrate(url) == (0, lab_schema_version())
    assert migrate(url) == (lab_schema_version(), lab_schema_version())
    with psycopg.connect(url) as conn:
        assert check_version(conn) == lab_schema_version()
        [(n,)] = conn.execute("SELECT count(*) FROM magbench_schema").fetchall()
        assert n == lab_schema_version()


def test_the_mirror_keeps_the_journals_columns_with_digest_safe_types(lab_url) -> None:
    types = {"bigint": "INTEGER", "double precision": "REAL", "text": "TEXT",
             "bytea": "BLOB"}
    with psycopg.connect(lab_url) as conn:
        for table, cols in mirror_columns().items():
            rows = conn.execute("SELECT column_name, data_type FROM information_schema.columns"
                                " WHERE table_name = %s ORDER BY ordinal_position",
                                (table,)).fetchall()
            assert rows[0] == ("store_uid", "uuid")
            assert [(n, types[t]) for n, t in rows[1:]] == \
                [(c.name, c.journal_type) for c in cols]


def test_a_client_refuses_a_lab_store_without_its_schema_or_newer_or_older(pg) -> None:
    url = pg.new_database()
    with psycopg.connect(url) as conn, pytest.raises(UserInputError, match="lab migrate"):
        check_version(conn)
    migrate(url)
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("INSERT INTO magbench_schema (version, description) VALUES (%s, 'x')",
                     (lab_schema_version() + 1,))
        with pytest.raises(UserInputError, match="newer than this magbench"):
            check_version(conn)
        with pytest.raises(UserInputError, match="newer than this magbench"):
            migrate(url)


def test_a_client_newer_than_the_lab_schema_is_told_to_migrate(lab_url, monkeypatch) -> None:
    import bench.lab.schema as schema

    known = schema.lab_schema_version()
    monkeypatch.setattr(schema, "lab_schema_version", lambda: known + 1)  # a newer client
    with psycopg.connect(lab_url) as conn, pytest.raises(
            UserInputError, match=rf"^the lab store's schema is v{known}, older than this "
                                  rf"magbench's v{known + 1}; upgrade it with `magbench lab "
                                  r"migrate`, or install magbench \S+ on this bench$"):
        check_version(conn)


def test_two_migrations_at_once_create_the_schema_once(pg) -> None:
    import threading

    url = pg.new_database()
    results: list[tuple[int, int]] = []
    threads = [threading.Thread(target=lambda: results.append(migrate(url)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    v = lab_schema_version()
    assert sorted(results) == [(0, v), (v, v)]
