"""The lab store off the local socket: TLS with ``sslmode=verify-full`` against the lab's
CA file, a SCRAM password from the login's 0600 file, and each way of getting it wrong
refused in one line.  A real server with ``ssl=on`` and a certificate made for the test."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from helpers.lab_bench import record_run, write_config
from helpers.tls import make_ca, write_cert

from bench.app import cli
from bench.lab.schema import migrate
from bench.store import Store

pytestmark = pytest.mark.postgres


@pytest.fixture
def tls_bench(pg_tls: Any, tmp_path: Path) -> dict[str, Any]:
    """Bench B4 with one run, its login's password file, and its configuration for the
    lab over TLS (URL without a password, ``[lab] ca_file``)."""
    url = pg_tls.new_database()
    migrate(url)
    db = url.split("/")[3].split("?")[0]
    pgpass = tmp_path / "b4.pgpass"
    assert cli.main(["lab", "add-bench", "B4", "--url", url, "--password-file",
                     str(pgpass)]) == 0
    path = tmp_path / "b4.sqlite"
    with Store.open(path) as store:
        uid = record_run(store, 30, code="B4")
    tcp = f"{pg_tls.tcp_url('magbench_bench_b4', db)}?passfile={pgpass}"
    config = write_config(tmp_path, path, "B4", tcp, ca_file=pg_tls.ca_file)
    yield {"config": config, "tcp": tcp, "path": path, "uid": uid, "tmp": tmp_path,
           "pgpass": pgpass}
    import psycopg

    with psycopg.connect(pg_tls.url(), autocommit=True) as conn:
        conn.execute("DROP ROLE IF EXISTS magbench_bench_b4")


def magbench(capsys: Any, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_bench_registers_and_syncs_over_tls_with_its_password_file(tls_bench,
                                                                    capsys) -> None:
    cfg = str(tls_bench["config"])
    assert magbench(capsys, "lab", "register", "--config", cfg)[0] == 0
    code, out, err = magbench(capsys, "sync", "--once", "--config", cfg)
    assert (code, err) == (0, "") and f"arrived {tls_bench['uid']}" in out


def test_config_check_reports_the_connections_tls_version(tls_bench, capsys) -> None:
    import json

    code, out, _ = magbench(capsys, "config", "check", "--sim", "--config",
                            str(tls_bench["config"]))
    assert code == 0
    [line] = [ln for ln in out.splitlines() if ln.startswith("lab store:")]
    assert "login magbench_bench_b4" in line and "TLS TLSv1." in line, line
    code, out, _ = magbench(capsys, "config", "check", "--sim", "--json", "--config",
                            str(tls_bench["config"]))
    lab = json.loads(out)["lab"]
    assert code == 0 and lab["ok"] and lab["tls"].startswith("TLSv1.")
    assert "passfile" not in lab["url"]


def test_a_wrong_ca_is_refused_in_one_line(tls_bench, capsys) -> None:
    other = write_cert(make_ca("not the lab's CA").cert, tls_bench["tmp"] / "other-ca.pem")
    (tls_bench["tmp"] / "w").mkdir()
    config = write_config(tls_bench["tmp"] / "w", tls_bench["path"], "B4", tls_bench["tcp"],
                          ca_file=other)
    code, out, err = magbench(capsys, "sync", "--once", "--config", str(config))
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "failed TLS verification against the CA file" in err
    assert "certificate verify failed" in err and str(other) in err
    code, out, _ = magbench(capsys, "config", "check", "--sim", "--config", str(config))
    assert code == 4 and "lab store: FAILED — the lab store at" in out


@pytest.mark.parametrize("change, message", [
    (lambda url: url, "set [lab] ca_file to the lab's CA certificate"),  # no CA file
    (lambda url: url + "&sslmode=require", "sslmode=require is refused"),
    (lambda url: url.replace("localhost", "127.0.0.1") + "&sslmode=disable",
     "sslmode=disable is refused")])
def test_the_network_without_verify_full_is_refused(tls_bench, capsys, change,
                                                    message) -> None:
    (tls_bench["tmp"] / "n").mkdir()
    config = write_config(tls_bench["tmp"] / "n", tls_bench["path"], "B4",
                          change(tls_bench["tcp"]))
    for argv in (["sync", "--once"], ["runs", "--station", "all"], ["config", "check",
                                                                    "--sim"]):
        code, out, err = magbench(capsys, *argv, "--config", str(config))
        assert code == 2 and err.count("\n") == 1 and message in err, (argv, err)


def test_a_password_in_the_url_is_refused_by_config_check(tls_bench, capsys,
                                                          monkeypatch) -> None:
    monkeypatch.setenv("MAGBENCH_LAB_URL", tls_bench["tcp"].replace("b4@", "b4:secret@"))
    code, _, err = magbench(capsys, "config", "check", "--sim", "--config",
                            str(tls_bench["config"]))
    assert code == 2 and "holds a password" in err and "secret" not in err
