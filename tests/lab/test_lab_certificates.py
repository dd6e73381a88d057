"""Certificate numbers from the lab store (issue 25), against a real PostgreSQL: benches
issuing at the same moment get unique, gapless numbers; a bench with another prefix is
refused; the lab away is exit 4 with nothing written anywhere; legacy numbers stay below the
lab's; the server's date is used and the bench's clock offset recorded."""

from __future__ import annotations

import datetime as dt
import json
import sqlite3
import threading
from pathlib import Path

import psycopg
import pytest
from helpers.approval_lab import lab  # noqa: F401 (the module-scoped fixture)
from helpers.lab_certificates import (
    bench_config,
    copy_journal,
    issue_args,
    join_bench,
    office_config,
)

from bench.app import cli

pytestmark = [pytest.mark.postgres, pytest.mark.slow]  # lock-step runs, PDFs rendered


def lab_numbers(url: str) -> list[tuple[str, int, str]]:
    """(number, seq, store_uid) of the lab's certificates, by seq."""
    with psycopg.connect(url) as conn:
        return [(n, s, str(u)) for n, s, u in conn.execute(
            "SELECT number, seq, store_uid FROM lab_certificates ORDER BY seq")]


def journal_count(path: Path, table: str) -> int:
    conn = sqlite3.connect(path)
    try:
        return conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
    finally:
        conn.close()


@pytest.mark.parametrize("benches", [2, 5])
def test_benches_issuing_at_the_same_moment_get_unique_gapless_numbers(
        lab, lab_url, tmp_path, benches) -> None:  # noqa: F811
    configs = [join_bench(lab, tmp_path / f"B{i}", f"B{i}", lab_url) for i in range(benches)]
    barrier, codes = threading.Barrier(benches), [None] * benches

    def bench(i: int) -> None:
        args = issue_args(lab, configs[i], tmp_path / f"B{i}" / "out")
        barrier.wait()
        codes[i] = cli.main(args)

    threads = [threading.Thread(target=bench, args=(i,)) for i in range(benches)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == [0] * benches
    found = lab_numbers(lab_url)
    year = dt.datetime.now(dt.UTC).year
    assert [s for _, s, _ in found] == list(range(1, benches + 1))
    assert sorted(n for n, _, _ in found) == [f"TCL-{year}-{i:04d}" for i in
                                              range(1, benches + 1)]
    assert len({u for _, _, u in found}) == benches  # one certificate a bench
    for i in range(benches):  # each bench's files carry its number; its journal none
        out = tmp_path / f"B{i}" / "out"
        [pdf] = out.glob("*.pdf")
        assert pdf.stem in {n for n, _, _ in found}
        assert journal_count(tmp_path / f"B{i}" / f"B{i}.sqlite", "certificates") == 0


def test_a_bench_configured_with_another_prefix_is_refused(lab, lab_url, tmp_path,  # noqa: F811
                                                           capsys) -> None:
    first = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    assert cli.main(issue_args(lab, first, tmp_path / "B1" / "out")) == 0
    other = join_bench(lab, tmp_path / "B2", "B2", lab_url, prefix="XYZ")
    capsys.readouterr()
    out = tmp_path / "B2" / "out"
    assert cli.main(issue_args(lab, other, out)) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "magbench: error: [laboratory] certificate_prefix is 'XYZ', but the lab issues its "
        "certificates as 'TCL': set certificate_prefix = \"TCL\" on this bench (nothing was "
        "issued)"]
    assert [n for n, _, _ in lab_numbers(lab_url)] == [
        f"TCL-{dt.datetime.now(dt.UTC).year}-0001"]
    assert list(out.iterdir()) == []


def test_the_lab_unreachable_at_issue_is_exit_4_and_nothing_is_written(
        lab, tmp_path, capsys) -> None:  # noqa: F811
    away = "postgresql://magbench_admin@/lab?host=/nonexistent-socket-folder"
    config = bench_config(lab, tmp_path, "B1", away)
    journal = tmp_path / "B1.sqlite"
    copy_journal(Path(lab["store"]), journal)
    before = {t: journal_count(journal, t) for t in ("certificates", "audit", "runs")}
    out = tmp_path / "out"
    assert cli.main(issue_args(lab, config, out)) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("magbench: lab store unreachable: cannot "
                                               "reach the lab store at postgresql://"), err
    assert list(out.iterdir()) == []
    assert {t: journal_count(journal, t) for t in before} == before  # no local numbering


def test_legacy_numbers_stay_theirs_and_the_lab_numbers_above_them(
        lab, lab_url, tmp_path, capsys) -> None:  # noqa: F811
    year = dt.datetime.now(dt.UTC).year
    configs = []
    for code in ("B1", "B2"):  # each issued TCL-…-0001 on its own before the lab
        folder = tmp_path / code
        config = bench_config(lab, folder, code, "")
        copy_journal(Path(lab["store"]), folder / f"{code}.sqlite")
        assert cli.main(issue_args(lab, config, folder / "old")) == 0
        config.write_text(config.read_text().replace('url = ""', f'url = "{lab_url}"'))
        assert cli.main(["lab", "register", "--config", str(config)]) == 0
        configs.append(config)
    assert cli.main(["sync", "--once", "--config", str(configs[1])]) == 0
    assert cli.main(issue_args(lab, configs[0], tmp_path / "B1" / "new")) == 0  # syncs B1
    with psycopg.connect(lab_url) as conn:
        legacy = conn.execute("SELECT st.code, c.number FROM certificates c JOIN stations st "
                              "USING (store_uid) ORDER BY st.code").fetchall()
    assert legacy == [("B1", f"TCL-{year}-0001"), ("B2", f"TCL-{year}-0001")]
    assert [n for n, _, _ in lab_numbers(lab_url)] == [f"TCL-{year}-0002"]
    capsys.readouterr()
    code = cli.main(["show", lab["runs"]["as_left"], "--station", "B1", "--json",
                     "--config", str(configs[1])])
    shown = json.loads(capsys.readouterr().out)["certificates"]
    assert code == 0 and [(c["number"], c["station_code"], c["numbered_by"]) for c in shown] \
        == [(f"TCL-{year}-0001", "B1", "bench"), (f"TCL-{year}-0002", "B1", "lab")]


@pytest.mark.parametrize("days", [-1, 1])
def test_the_servers_date_is_used_and_the_benchs_offset_recorded(
        lab, lab_url, tmp_path, monkeypatch, days) -> None:  # noqa: F811
    import time

    import bench.lab.certificates as lab_certificates

    monkeypatch.setattr(lab_certificates, "_pc_clock", lambda: time.time() + days * 86400)
    config = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    assert cli.main(issue_args(lab, config, tmp_path / "B1" / "out")) == 0
    with psycopg.connect(lab_url) as conn:
        [(number, issued_at, bench_time, offset, document, server_today)] = conn.execute(
            "SELECT number, issued_at, bench_time, clock_offset_s, document, "
            "(now() AT TIME ZONE 'UTC')::date FROM lab_certificates").fetchall()
    assert abs(offset - days * 86400) < 60
    assert issued_at[:10] == server_today.isoformat()
    assert bench_time[:10] == (server_today + dt.timedelta(days=days)).isoformat()
    assert f'"issued": "{server_today.isoformat()}"' in document
    assert number.startswith(f"TCL-{server_today.year}-")


def test_an_office_pc_approves_a_benchs_draft_and_verify_passes_there_and_on_the_bench(
        lab, lab_url, tmp_path, capsys) -> None:  # noqa: F811
    from helpers.approval_lab import ADA, ADA_PW, TESTER_PW

    bench = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    assert cli.main(issue_args(lab, bench, tmp_path / "B1" / "out")) == 0
    [(number, _, _)] = lab_numbers(lab_url)
    office, keys = office_config(tmp_path, lab_url), str(lab["keys"].folder)
    out = tmp_path / "office-out"
    out.mkdir()
    secret = tmp_path / "pw"

    def approve(who: str, pw: str) -> int:
        secret.write_text(pw)
        return cli.main(["certificate", "approve", number, "--approver", who,
                         "--passphrase-file", str(secret), "--keys", keys, "--config",
                         str(office), "--out", str(out)])

    capsys.readouterr()
    assert approve("tester", TESTER_PW) == 2  # the runs' operator: the rule holds here too
    assert "cannot approve it" in capsys.readouterr().err
    assert approve(ADA, ADA_PW) == 0
    with psycopg.connect(lab_url) as conn:
        [(action, actor, db_user)] = conn.execute(
            "SELECT action, actor, db_user FROM lab_certificate_actions").fetchall()
        [(audit_user,)] = conn.execute("SELECT db_user FROM lab_audit WHERE action = "
                                       "'certificate.approve'").fetchall()
    assert (action, actor, db_user, audit_user) == ("approve", ADA, "magbench_admin",
                                                    "magbench_admin")
    pdf = out / f"{number}.pdf"
    verify = ["certificate", "verify", str(pdf), "--keys", keys, "--config"]
    capsys.readouterr()
    assert cli.main([*verify, str(office)]) == 0, capsys.readouterr().out
    assert cli.main(["sync", "--once", "--config", str(bench)]) == 0
    capsys.readouterr()
    assert cli.main([*verify, str(bench)]) == 0, capsys.readouterr().out
    assert f"store: approved by {ADA}" in capsys.readouterr().out
    assert cli.main(["runs", "--station", "all", "--config", str(office)]) == 0
    capsys.readouterr()
    assert cli.main(["show", f"B1:{lab['runs']['as_left']}", "--station", "all", "--json",
                     "--config", str(office)]) == 0
    [shown] = json.loads(capsys.readouterr().out)["certificates"]
    assert (shown["number"], shown["state"], shown["numbered_by"], shown["db_user"]) == \
        (number, "approved", "lab", "magbench_admin")
    assert [(a["action"], a["actor"], a["db_user"]) for a in shown["actions"]] == \
        [("approve", ADA, "magbench_admin")]
    assert cli.main(["certificate", "withdraw", number, "--reason", "wrong customer",
                     "--config", str(office)]) == 0
    capsys.readouterr()
    assert cli.main([*verify, str(bench)]) != 0
    assert "WITHDRAWN" in capsys.readouterr().out


def test_the_office_amends_a_lab_certificate_under_the_next_lab_number(
        lab, lab_url, tmp_path) -> None:  # noqa: F811
    bench = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    assert cli.main(issue_args(lab, bench, tmp_path / "B1" / "out")) == 0
    [(number, seq, _)] = lab_numbers(lab_url)
    out = tmp_path / "amended"
    out.mkdir()
    assert cli.main(["certificate", "amend", number, "--reason", "customer's address",
                     "--customer", "Drillco Ltd, 2 Rig Lane", "--out", str(out),
                     "--config", str(office_config(tmp_path, lab_url))]) == 0
    found = lab_numbers(lab_url)
    assert [s for _, s, _ in found] == [seq, seq + 1]
    with psycopg.connect(lab_url) as conn:
        [(replaces,)] = conn.execute("SELECT replaces FROM lab_certificates WHERE seq = %s",
                                     (seq + 1,)).fetchall()
        [(amend,)] = conn.execute("SELECT action FROM lab_certificate_actions").fetchall()
    assert (replaces, amend) == (number, "amend")


def test_a_bench_loads_a_certificate_the_office_approved_in_the_lab(
        lab, lab_url, tmp_path, capsys) -> None:  # noqa: F811
    from helpers.approval_lab import ADA, ADA_PW

    bench = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    assert cli.main(issue_args(lab, bench, tmp_path / "B1" / "out")) == 0
    [(number, _, _)] = lab_numbers(lab_url)
    secret = tmp_path / "pw"
    secret.write_text(ADA_PW)
    assert cli.main(["certificate", "approve", number, "--approver", ADA, "--passphrase-file",
                     str(secret), "--keys", str(lab["keys"].folder), "--config",
                     str(office_config(tmp_path, lab_url)), "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert cli.main(["tool", "load", number, "--operator", "t", "--sim", "--config",
                     str(bench)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"loaded calibration {lab['runs']['calibration']} (certificate "
                            f"{number}) into sub SIM-000000")


def test_a_run_that_has_not_arrived_is_refused_with_the_sync_to_run(
        lab, lab_url, tmp_path, capsys) -> None:  # noqa: F811
    from helpers.lab_bench import record_run

    from bench.store import Store

    config = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    with Store.open(tmp_path / "B1" / "B1.sqlite") as store:
        running = record_run(store, 5, code=None, end=False)  # not ended: not synced
    out = tmp_path / "out"
    args = issue_args(lab, config, out)
    args[2] = running
    capsys.readouterr()
    assert cli.main(args) == 2
    assert capsys.readouterr().err == (f"magbench: error: run {running} is not in the lab "
                                       "store yet; run `magbench sync` on B1\n")
    assert list(out.iterdir()) == [] and lab_numbers(lab_url) == []


def test_a_legacy_certificate_is_read_in_the_lab_and_approved_only_on_its_bench(
        lab, lab_url, tmp_path, capsys) -> None:  # noqa: F811
    year = dt.datetime.now(dt.UTC).year
    config = bench_config(lab, tmp_path / "B1", "B1", "")
    copy_journal(Path(lab["store"]), tmp_path / "B1" / "B1.sqlite")
    assert cli.main(issue_args(lab, config, tmp_path / "B1" / "old")) == 0
    config.write_text(config.read_text().replace('url = ""', f'url = "{lab_url}"'))
    assert cli.main(["lab", "register", "--config", str(config)]) == 0
    assert cli.main(["sync", "--once", "--config", str(config)]) == 0
    capsys.readouterr()
    code = cli.main(["certificate", "withdraw", f"TCL-{year}-0001", "--reason", "x",
                     "--config", str(office_config(tmp_path, lab_url))])
    assert code == 2
    assert capsys.readouterr().err == (
        f"magbench: error: certificate TCL-{year}-0001 was numbered by station B1 before it "
        "joined the lab (a legacy number, not the lab's): approve, amend or withdraw it on "
        "that bench, without [lab] url\n")


def test_a_series_held_too_long_by_another_issue_is_refused_and_nothing_written(
        lab, lab_url, tmp_path, monkeypatch, capsys) -> None:  # noqa: F811
    import bench.lab.certificates as lab_certificates

    monkeypatch.setattr(lab_certificates, "LOCK_WAIT_S", 1)
    config = join_bench(lab, tmp_path / "B1", "B1", lab_url)
    year = dt.datetime.now(dt.UTC).year
    out = tmp_path / "out"
    with psycopg.connect(lab_url, autocommit=True) as holder:  # an issue stuck under the lock
        holder.execute("SELECT pg_advisory_lock(%s, %s)",
                       lab_certificates.series_lock_key("TCL", year))
        capsys.readouterr()
        assert cli.main(issue_args(lab, config, out)) == 2
    assert capsys.readouterr().err == (
        f"magbench: error: the lab's numbering of TCL {year} has been held by another issue "
        "for 1 s (a bench stuck while rendering?); nothing was issued; try again\n")
    assert list(out.iterdir()) == [] and lab_numbers(lab_url) == []
    assert cli.main(issue_args(lab, config, out)) == 0  # the holder gone, the lock with it


def test_the_web_pages_over_the_lab_show_a_lab_numbered_certificate_and_serve_its_files(
        lab, lab_url, tmp_path) -> None:  # noqa: F811
    from starlette.testclient import TestClient

    from bench.app.web.app import create_app
    from bench.app.web.lab_source import LabSource
    from bench.config import load_config

    bench = join_bench(lab, tmp_path / "W1", "W1", lab_url)
    assert cli.main(issue_args(lab, bench, tmp_path / "W1" / "out")) == 0
    [(number, _, _)] = lab_numbers(lab_url)
    source = LabSource.connect(load_config(bench), None)
    try:
        with TestClient(create_app(source)) as client:
            assert number in client.get("/certificates").text
            page = client.get(f"/certificates/{number}")
            assert page.status_code == 200 and "W1" in page.text
            pdf = client.get(f"/certificates/{number}/{number}.pdf")
            assert pdf.status_code == 200 and pdf.content.startswith(b"%PDF")
            assert pdf.content == (tmp_path / "W1" / "out" / f"{number}.pdf").read_bytes()
    finally:
        source.close()
