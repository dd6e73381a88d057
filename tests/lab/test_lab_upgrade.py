"""Lab schema upgrades with data in the store: a v1 lab with runs in it migrated to v3
(the lab's certificates, then the roles), the runs still whole and verified, the benches
syncing on under their own logins; and the clients that cannot use a schema told, in one
line, what to install."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import psycopg
import pytest
from helpers.lab_bench import assert_lab_equals_journal, record_run, test_sealer, write_config
from helpers.lab_logins import logins

import bench.lab.schema as schema
from bench import __version__
from bench.app import cli
from bench.errors import UserInputError
from bench.store import Store

pytestmark = pytest.mark.postgres

STEPS = schema.migrations()


def as_client_of(monkeypatch: Any, version: int) -> None:
    """This process as a magbench that knows the lab schema up to ``version`` only."""
    steps = tuple(s for s in STEPS if s.version <= version)
    monkeypatch.setattr(schema, "migrations", lambda: steps)


@pytest.fixture
def v1_lab(pg: Any, tmp_path: Path, monkeypatch) -> dict[str, Any]:
    """A lab store at v1 (made by a v1 client) into which bench B6 synced two runs, one
    sealed; the bench then records a third."""
    url = pg.new_database()
    as_client_of(monkeypatch, 1)
    assert schema.migrate(url) == (0, 1)
    with psycopg.connect(url, autocommit=True) as conn:  # as issue 24's magbench made it
        conn.execute("ALTER TABLE magbench_schema DROP COLUMN magbench_version, "
                     "DROP COLUMN writers_from")
    path = tmp_path / "b6.sqlite"
    sealer = test_sealer()
    with Store.open(path) as store:
        uids = [record_run(store, 200, code="B6", sealer=sealer),
                record_run(store, 50, code="B6")]
        store_uid = store.store_uid()
    config = write_config(tmp_path, path, "B6", url)
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    assert cli.main(["sync", "--once", "--config", str(config)]) == 0
    with Store.open(path) as store:
        uids.append(record_run(store, 30, code="B6", sealer=sealer))
    monkeypatch.undo()  # this magbench again
    return {"url": url, "path": path, "uids": uids, "store_uid": store_uid,
            "config": config}


def test_a_v1_lab_with_runs_migrates_to_v3_and_the_bench_syncs_on_under_its_login(
        v1_lab, pg, tmp_path, capsys) -> None:
    url = v1_lab["url"]
    with psycopg.connect(url) as conn, pytest.raises(
            UserInputError, match="older than this magbench's v3; upgrade it with `magbench "
                                  "lab migrate`"):
        schema.check_version(conn)
    assert cli.main(["lab", "migrate", "--url", url]) == 0
    assert "lab store schema v3: upgraded from v1" in capsys.readouterr().out
    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT version, magbench_version, writers_from FROM "
                            "magbench_schema ORDER BY version").fetchall()
        # v2 (the certificates) is what older clients cannot write; v3 (the roles) is compatible
        assert rows == [(1, None, None), (2, __version__, 2), (3, __version__, 2)]
        [(n,)] = conn.execute("SELECT count(*) FROM arrivals").fetchall()
        assert n == 2
    for uid in v1_lab["uids"][:2]:  # the v1 runs read and verify from the lab as before
        assert cli.main(["show", uid, "--station", "B6", "--config",
                         str(v1_lab["config"])]) == 0
        out = capsys.readouterr().out
        assert "TAMPERED" not in out and (uid != v1_lab["uids"][0] or "chain intact" in out)
    with logins(pg, url, tmp_path) as add:
        bench_url = add("bench", "B6")
        (tmp_path / "login").mkdir()
        config = write_config(tmp_path / "login", v1_lab["path"], "B6", bench_url)
        assert cli.main(["sync", "--once", "--config", str(config)]) == 0
        assert f"arrived {v1_lab['uids'][2]} (sealed)" in capsys.readouterr().out
        with psycopg.connect(bench_url) as conn:
            assert_lab_equals_journal(conn, v1_lab["path"], v1_lab["store_uid"])
            with pytest.raises(psycopg.errors.InsufficientPrivilege):
                conn.execute("DELETE FROM samples")  # the v1 rows are guarded too


def test_a_client_older_than_a_compatible_step_works_and_an_incompatible_one_is_refused(
        lab_url, monkeypatch, capsys) -> None:
    as_client_of(monkeypatch, 2)  # v3 (the roles) changed nothing a v2 client writes
    with psycopg.connect(lab_url) as conn:
        assert schema.check_version(conn) == 3
    monkeypatch.undo()
    with psycopg.connect(lab_url, autocommit=True) as conn:  # a v4 no v3 client can write
        conn.execute("INSERT INTO magbench_schema (version, description, magbench_version, "
                     "writers_from) VALUES (4, 'later', '9.4.0', 4)")
    message = (r"^the lab store's schema is v4, newer than this magbench \S+ writes \(v3\); "
               r"install magbench 9\.4\.0 \(or newer\) on this bench$")
    with psycopg.connect(lab_url) as conn, pytest.raises(UserInputError, match=message):
        schema.check_version(conn)
    with pytest.raises(UserInputError, match=message):
        schema.migrate(lab_url)  # nor does it migrate what it does not know
    assert cli.main(["lab", "migrate", "--url", lab_url]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "install magbench 9.4.0" in err


def test_a_new_client_on_a_v1_lab_is_told_which_version_to_install(pg, monkeypatch) -> None:
    url = pg.new_database()
    as_client_of(monkeypatch, 1)  # a v1 magbench that records its version (as from v2 on)
    monkeypatch.setattr(schema, "__version__", "0.0.9")
    schema.migrate(url)
    monkeypatch.undo()
    with psycopg.connect(url) as conn, pytest.raises(
            UserInputError, match=r"^the lab store's schema is v1, older than this magbench's "
                                  r"v3; upgrade it with `magbench lab migrate`, or install "
                                  r"magbench 0\.0\.9 on this bench$"):
        schema.check_version(conn)
