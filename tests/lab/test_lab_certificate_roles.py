"""Certificates under the lab's roles: a certificate issued and approved on a bench
arrives (the certificate, its files and its approval) under the bench's own login, and an
approver's login inserts a certificate action in the lab, nothing else."""

from __future__ import annotations

import datetime as dt
import sqlite3
import uuid

import psycopg
import pytest
from helpers.approval_lab import ADA, ADA_PW, issue_draft, lab, magbench  # noqa: F401
from helpers.lab_bench import assert_lab_equals_journal
from helpers.lab_logins import logins

pytestmark = [pytest.mark.postgres, pytest.mark.slow]  # the lab's three lock-step runs


def test_an_approved_certificate_syncs_under_the_bench_login_and_an_approver_adds_an_action(
        lab, pg, lab_url, tmp_path, monkeypatch) -> None:  # noqa: F811
    out = tmp_path / "cert"
    number = issue_draft(lab, out)
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
    code, _, err = magbench("certificate", "approve", number, "--approver", ADA, "--config",
                            str(lab["config"]), "--out", str(out))
    assert code == 0, err
    with logins(pg, lab_url, tmp_path) as add:
        bench_url, approver_url = add("bench", "C1"), add("approver", "alane")
        config = tmp_path / "c1.toml"
        config.write_text(lab["config"].read_text() + '[station]\nname = "Cert bench"\n'
                          f'code = "C1"\n[lab]\nurl = "{bench_url}"\ntimeout_s = 3\n')
        for argv in (["lab", "register"], ["sync", "--once"]):
            code, _, err = magbench(*argv, "--config", str(config))
            assert code == 0, err
        journal = sqlite3.connect(lab["store"])
        [(store_uid,)] = journal.execute("SELECT store_uid FROM store_identity").fetchall()
        journal.close()
        with psycopg.connect(bench_url) as conn:
            assert_lab_equals_journal(conn, lab["store"], store_uid)
            [(cert_id, actions)] = conn.execute(
                "SELECT c.id, (SELECT count(*) FROM certificate_actions a WHERE "
                "a.store_uid = c.store_uid AND a.certificate_id = c.id) FROM certificates c "
                "WHERE c.number = %s", (number,)).fetchall()
            assert actions == 1  # the approval, pushed by the bench
        with psycopg.connect(approver_url) as conn:  # an approver's action, in the lab
            conn.execute("INSERT INTO certificate_actions (store_uid, id, certificate_id, "
                         "action, t, actor, reason) VALUES (%s, 1000000, %s, 'withdraw', %s, "
                         "'alane', 'a test')",
                         (store_uid, cert_id, dt.datetime.now(dt.UTC).isoformat()))
            conn.commit()
            with pytest.raises(psycopg.errors.InsufficientPrivilege):
                conn.execute("INSERT INTO certificates DEFAULT VALUES")


def test_lab_numbered_certificates_are_issued_under_the_bench_login_and_approved_under_an_approvers(
        lab, pg, lab_url, tmp_path) -> None:  # noqa: F811
    """Issue 25's numbering under issue 26's roles: a bench login issues a lab-numbered
    certificate of its own station's run (not of another's), an approver's login approves
    it from an office PC, and each row names the login that wrote it."""
    from helpers.approval_lab import ADA_PW
    from helpers.lab_certificates import issue_args, join_bench, office_config

    from bench.app import cli

    with logins(pg, lab_url, tmp_path) as add:
        bench_url, approver_url = add("bench", "L1"), add("approver", "alane")
        bench = join_bench(lab, tmp_path / "L1", "L1", bench_url)
        assert cli.main(issue_args(lab, bench, tmp_path / "L1" / "out")) == 0
        with psycopg.connect(lab_url) as conn:
            [(cert_id, number, store_uid, db_user)] = conn.execute(
                "SELECT id, number, store_uid, db_user FROM lab_certificates").fetchall()
        assert db_user == "magbench_bench_l1"
        secret = tmp_path / "pw"
        secret.write_text(ADA_PW)
        office, out = office_config(tmp_path, approver_url), tmp_path / "office-out"
        out.mkdir()
        assert cli.main(["certificate", "approve", number, "--approver", ADA,
                         "--passphrase-file", str(secret), "--keys", str(lab["keys"].folder),
                         "--config", str(office), "--out", str(out)]) == 0
        with psycopg.connect(lab_url) as conn:
            assert conn.execute("SELECT action, db_user FROM lab_certificate_actions WHERE "
                                "certificate_id = %s", (cert_id,)).fetchall() == \
                [("approve", "magbench_approver_alane")]
        with psycopg.connect(bench_url) as conn, pytest.raises(
                psycopg.errors.InsufficientPrivilege):  # another station's run: RLS
            conn.execute("INSERT INTO lab_certificates (number, prefix, year, seq, store_uid, "
                         "run_id, issued_at, issued_by, document) VALUES ('X-1', 'X', 2026, 1, "
                         "%s, 1, 't', 'me', '{}')", (str(uuid.uuid4()),))
        assert store_uid is not None
