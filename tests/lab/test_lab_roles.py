"""The lab's roles: each login does its job only.  A bench inserts its own station's rows
(row-level security on store_uid) and reads all, an approver inserts certificate actions
and files, an auditor reads; nobody, the owner included, updates, deletes or truncates."""

from __future__ import annotations

import stat
import uuid
from pathlib import Path
from typing import Any

import psycopg
import pytest
from helpers.lab_bench import assert_lab_equals_journal, record_run, test_sealer, write_config
from helpers.lab_logins import as_login, logins

from bench.app import cli
from bench.lab.roles import APPROVER_TABLES, BENCH_TABLES, scram_verifier, unguarded_tables
from bench.lab.schema import lab_schema_version, migrate, mirror_columns
from bench.store import Store

pytestmark = pytest.mark.postgres


@pytest.fixture
def lab(pg: Any, lab_url: str, tmp_path: Path) -> Any:
    """A lab store with bench B7's two runs synced under its own login, and a login of
    each other kind."""
    with logins(pg, lab_url, tmp_path) as add:
        path = tmp_path / "b7.sqlite"
        with Store.open(path) as store:
            uids = [record_run(store, 40, code="B7", sealer=test_sealer()),
                    record_run(store, 20, code="B7")]
            store_uid = store.store_uid()
        bench_url = add("bench", "B7")
        config = write_config(tmp_path, path, "B7", bench_url)
        assert cli.main(["lab", "register", "--config", str(config)]) == 0
        assert cli.main(["sync", "--once", "--config", str(config)]) == 0
        yield {"admin": lab_url, "bench": bench_url, "approver": add("approver", "jdoe"),
               "auditor": add("auditor", "qa"), "other_bench": add("bench", "B8"),
               "store_uid": store_uid, "path": path, "uids": uids, "config": config,
               "add": add}


def refused(url: str, sql: str, args: tuple[Any, ...] = (), *, role: str | None = None
            ) -> str:
    """The error ``sql`` gives on a connection to ``url`` (as ``role``, if given)."""
    with psycopg.connect(url) as conn:
        if role:
            conn.execute(f"SET ROLE {role}")
        with pytest.raises(psycopg.Error) as err:
            conn.execute(sql, args)
        return str(err.value)


def test_migrate_makes_the_owner_a_role_without_login_that_owns_every_table(lab) -> None:
    with psycopg.connect(lab["admin"]) as conn:
        roles = dict(conn.execute("SELECT rolname, rolcanlogin FROM pg_roles WHERE rolname "
                                  "IN ('magbench_owner', 'magbench_bench', 'magbench_approver',"
                                  " 'magbench_auditor')").fetchall())
        assert roles == {"magbench_owner": False, "magbench_bench": False,
                         "magbench_approver": False, "magbench_auditor": False}
        owners = {r[0] for r in conn.execute("SELECT tableowner FROM pg_tables WHERE "
                                             "schemaname = 'public'")}
        assert owners == {"magbench_owner"}
        assert unguarded_tables(conn) == []


def test_a_login_gets_its_password_in_a_0600_file_only(lab, tmp_path, capsys) -> None:
    capsys.readouterr()
    lab["add"]("approver", "asmith")
    out = capsys.readouterr().out
    file = tmp_path / "magbench_approver_asmith.pgpass"
    assert stat.S_IMODE(file.stat().st_mode) == 0o600
    host, port, db, login, password = file.read_text().strip().split(":")
    assert (host, port, login) == ("*", "*", "magbench_approver_asmith") and len(password) >= 32
    assert password not in out and "0600" in out
    with psycopg.connect(lab["admin"]) as conn:
        [(stored,)] = conn.execute("SELECT rolpassword FROM pg_authid WHERE rolname = %s",
                                   (login,)).fetchall()
        assert stored.startswith("SCRAM-SHA-256$4096:") and password not in stored
        [(setting,)] = conn.execute(
            "SELECT setconfig FROM pg_db_role_setting s JOIN pg_roles r ON r.oid = "
            "s.setrole WHERE r.rolname = %s", (login,)).fetchall()
        assert setting == ["idle_in_transaction_session_timeout=60s"]
    assert cli.main(["lab", "add-approver", "asmith", "--url", lab["admin"],
                     "--password-file", str(tmp_path / "again")]) == 2
    assert "exists already" in capsys.readouterr().err
    assert cli.main(["lab", "add-bench", "b2x", "--url", lab["admin"]]) == 2
    assert "1 to 6 capital letters" in capsys.readouterr().err


def test_the_scram_verifier_has_postgresqls_form() -> None:
    kind, rest = scram_verifier("secret").split("$", 1)
    iterations_salt, keys = rest.split("$")
    assert kind == "SCRAM-SHA-256" and iterations_salt.startswith("4096:")
    assert [len(k) for k in keys.split(":")] == [44, 44]


def test_a_bench_syncs_under_its_own_login_and_reads_every_station(lab) -> None:
    with psycopg.connect(lab["bench"]) as conn:
        assert_lab_equals_journal(conn, lab["path"], lab["store_uid"])
        [(who, n)] = conn.execute("SELECT DISTINCT synced_by, count(*) OVER () FROM "
                                  "arrivals").fetchall()
        assert (who, n) == ("magbench_bench_b7", 2)
    with psycopg.connect(lab["other_bench"]) as conn:  # reads all
        [(n,)] = conn.execute("SELECT count(*) FROM runs").fetchall()
        assert n == 2


def test_a_bench_inserting_another_stations_row_is_refused_by_row_level_security(
        lab, tmp_path, capsys) -> None:
    # B8's login writing a row under B7's store uid, then under a store of no station
    for store_uid in (lab["store_uid"], str(uuid.uuid4())):
        err = refused(lab["other_bench"], "INSERT INTO heartbeats (store_uid, bench_time, "
                      "pending, software_version) VALUES (%s, 'x', 0, 'x')", (store_uid,))
        assert "violates row-level security policy" in err
    err = refused(lab["other_bench"], "INSERT INTO stations (store_uid, code, name, hostname)"
                  " VALUES (%s, 'B9', 'x', 'x')", (str(uuid.uuid4()),))
    assert "violates row-level security policy" in err

    # B7's bench configured with B8's login: its next run is refused, in one line
    with Store.open(lab["path"]) as store:
        record_run(store, 10, code="B7")
    (tmp_path / "as_b8").mkdir()
    config = write_config(tmp_path / "as_b8", lab["path"], "B7", lab["other_bench"])
    assert cli.main(["sync", "--once", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the lab store refused this login: new row violates " \
        'row-level security policy for table "runs"' in err
    with psycopg.connect(lab["admin"]) as conn:
        [(n,)] = conn.execute("SELECT count(*) FROM runs").fetchall()
    assert n == 2


@pytest.mark.parametrize("who", ["bench", "approver", "auditor", "owner", "admin"])
def test_update_delete_and_truncate_are_refused_for_every_role(lab, who) -> None:
    url, role = (lab["admin"], "magbench_owner") if who == "owner" else \
        (lab["admin"] if who == "admin" else lab[who], None)
    for table in ("runs", "samples", "arrivals", "heartbeats", "stations", "bench_logins",
                  "magbench_schema", *APPROVER_TABLES):
        key = "store_uid" if table in (*mirror_columns(), *BENCH_TABLES) else \
            {"stations": "code", "bench_logins": "code", "magbench_schema": "version"}[table]
        for sql in (f"UPDATE {table} SET {key} = {key}", f"DELETE FROM {table}",
                    f"TRUNCATE {table} CASCADE"):
            err = refused(url, sql, role=role)
            assert "permission denied" in err or "append-only" in err, (table, sql, err)
    # the superuser's refusal comes from the triggers, the others' from the grants too
    if who == "admin":
        assert "append-only: UPDATE on runs refused" in refused(
            url, "UPDATE runs SET uid = uid")


def test_an_auditor_reads_and_inserts_nothing(lab) -> None:
    with psycopg.connect(lab["auditor"]) as conn:
        [(n,)] = conn.execute("SELECT count(*) FROM samples").fetchall()
        assert n == 60
    for table in ("heartbeats", "certificate_actions", "stations"):
        err = refused(lab["auditor"], f"INSERT INTO {table} DEFAULT VALUES")
        assert f"permission denied for table {table}" in err


def test_the_web_pages_read_the_lab_through_the_auditors_login(lab, tmp_path) -> None:
    """``magbench web --lab`` under the login meant for it (issue 27): every page a 200,
    the bench's runs listed, nothing it could write."""
    from starlette.testclient import TestClient

    from bench.app.web.app import create_app
    from bench.app.web.lab_source import LabSource
    from bench.config import load_config

    (tmp_path / "web").mkdir()
    config = write_config(tmp_path / "web", lab["path"], "B7", lab["auditor"])
    source = LabSource.connect(load_config(config), None)
    try:
        with TestClient(create_app(source)) as client:
            for page in ("/", "/runs", "/certificates", "/approvals", "/nightly", "/benches"):
                assert client.get(page).status_code == 200, page
            runs = client.get("/runs").text
            assert all(f'href="/runs/{uid}"' in runs for uid in lab["uids"])
            assert client.get(f"/runs/{lab['uids'][0]}").status_code == 200
    finally:
        source.close()


def test_an_approver_may_insert_certificate_actions_and_files_only(lab) -> None:
    with psycopg.connect(lab["approver"]) as conn:
        for table in APPROVER_TABLES:
            [(ok,)] = conn.execute("SELECT has_table_privilege(%s, 'INSERT')",
                                   (table,)).fetchall()
            assert ok, table
        [(n,)] = conn.execute("SELECT count(*) FROM runs").fetchall()
        assert n == 2
    for table in ("runs", "heartbeats", "arrivals", "stations"):
        assert f"permission denied for table {table}" in refused(
            lab["approver"], f"INSERT INTO {table} DEFAULT VALUES")


def test_a_migration_that_leaves_a_table_unguarded_is_not_committed(lab, monkeypatch) -> None:
    import bench.lab.schema as schema
    from bench.errors import UserInputError

    step = schema.LabMigration(99, "a forgetful step", ("CREATE TABLE forgotten (x int)",))
    steps = (*schema.migrations(), step)
    monkeypatch.setattr(schema, "migrations", lambda: steps)
    with pytest.raises(UserInputError, match="forgotten without the append-only guard"):
        schema.migrate(lab["admin"])
    with psycopg.connect(lab["admin"]) as conn:
        assert conn.execute("SELECT to_regclass('forgotten')").fetchone()[0] is None


def test_a_dba_without_superuser_migrates_and_adds_logins(pg, tmp_path) -> None:
    """The lab's DBA: a CREATEROLE login that owns the database, no superuser."""
    with psycopg.connect(pg.url(), autocommit=True) as conn:
        conn.execute("DROP ROLE IF EXISTS magbench_dba_t")
        conn.execute("CREATE ROLE magbench_dba_t LOGIN CREATEROLE")
        conn.execute('CREATE DATABASE "dba_lab" OWNER magbench_dba_t')
    dba = as_login(pg.url("dba_lab"), "magbench_dba_t")
    try:
        assert migrate(dba)[0] == 0
        with logins(pg, dba, tmp_path) as add:
            auditor = add("auditor", "dba_qa")
            with psycopg.connect(auditor) as conn:
                [(n,)] = conn.execute("SELECT count(*) FROM magbench_schema").fetchall()
                assert n == lab_schema_version()
        with psycopg.connect(dba) as conn:
            assert unguarded_tables(conn) == []
            [(setting,)] = conn.execute(
                "SELECT setconfig FROM pg_db_role_setting s JOIN pg_database d ON d.oid = "
                "s.setdatabase WHERE d.datname = 'dba_lab' AND s.setrole = 0").fetchall()
            assert setting == ["idle_in_transaction_session_timeout=60s"]
            [(acl,)] = conn.execute("SELECT datacl::text FROM pg_database WHERE datname = "
                                    "'dba_lab'").fetchall()
            grants = acl.strip("{}").split(",")
            assert not [g for g in grants if g.startswith("=")]  # nothing for PUBLIC
            assert "magbench_bench=Tc/magbench_dba_t" in grants
    finally:
        with psycopg.connect(pg.url(), autocommit=True) as conn:
            conn.execute('DROP DATABASE IF EXISTS "dba_lab" WITH (FORCE)')
            conn.execute("REVOKE magbench_owner FROM magbench_dba_t")
            conn.execute("DROP ROLE IF EXISTS magbench_dba_t")
