"""Certificates under the lab's roles: a certificate issued and approved on a bench
arrives (the certificate, its files and its approval) under the bench's own login, and an
approver's login inserts a certificate action in the lab, nothing else."""

from __future__ import annotations

import datetime as dt
import sqlite3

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
