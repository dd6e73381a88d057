"""``magbench web`` over a bench's journal, through Starlette's test client: every page, the
runs' filters and pages, files by number, and bad input (a 4xx page and one log line)."""

from __future__ import annotations

import base64
import logging
from pathlib import Path
from typing import Any

import pytest
from helpers import web_store
from helpers.web_store import SCRIPT
from starlette.testclient import TestClient

from bench.app.web.app import PAGE_CSP, REPORT_CSP, create_app
from bench.app.web.auth import PasswordFile, hash_password
from bench.app.web.source import JournalSource
from bench.errors import UserInputError


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return web_store.build(tmp_path_factory.mktemp("web") / "store.sqlite")


@pytest.fixture(scope="module")
def client(lab: dict[str, Any]):
    source = JournalSource(lab["path"], None)
    with TestClient(create_app(source)) as c:
        yield c
    source.close()


def test_start_page_links_every_page(client: TestClient) -> None:
    r = client.get("/")
    assert r.status_code == 200
    for page in ("/runs", "/certificates", "/approvals", "/nightly", "/benches"):
        assert f'href="{page}"' in r.text
        assert client.get(page).status_code == 200, page
    assert r.headers["content-security-policy"] == PAGE_CSP
    assert r.headers["x-frame-options"] == "DENY"


def test_runs_newest_first_and_escaped(client: TestClient, lab: dict[str, Any]) -> None:
    text = client.get("/runs").text
    uids = [lab["uids"][f"run{i}"] for i in range(7)]
    positions = [text.index(u) for u in reversed(uids)]
    assert positions == sorted(positions)
    assert SCRIPT not in text and "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "7 runs" in text


@pytest.mark.parametrize(("query", "expected"), [
    ("procedure=verification", {1, 3, 5}), ("status=aborted", {5}), ("status=running", {6}),
    ("verdict=fail", {3}), ("sub=SN-200", {4, 5, 6}), ("station=B2", set(range(7))),
    ("station=B3", set()), ("sub=SN-100&procedure=multi-position", {0, 2}),
    ("since=2000-01-01&until=2999-12-31", set(range(7))), ("since=2999-01-01", set()),
])
def test_runs_filters(client: TestClient, lab: dict[str, Any], query: str,
                      expected: set[int]) -> None:
    r = client.get(f"/runs?{query}")
    assert r.status_code == 200
    shown = {i for i in range(7) if f'href="/runs/{lab["uids"][f"run{i}"]}"' in r.text}
    assert shown == expected


def test_runs_pages(lab: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
                    client: TestClient) -> None:
    from bench.app.web import params

    monkeypatch.setattr(params, "PAGE_SIZE", 3)
    first, last = client.get("/runs?page=1").text, client.get("/runs?page=3").text
    assert "page 1 of 3" in first and 'rel="next"' in first
    assert lab["uids"]["run6"] in first and lab["uids"]["run0"] in last
    assert lab["uids"]["run0"] not in first
    assert client.get("/runs?page=4").status_code == 404


def test_run_page(client: TestClient, lab: dict[str, Any]) -> None:
    uid = lab["uids"]["run0"]
    r = client.get(f"/runs/{uid}")
    assert r.status_code == 200
    assert "chain verified up to record" in r.text and 'id="integrity"' in r.text
    assert f'src="/runs/{uid}/report"' in r.text and "sandbox" in r.text
    assert SCRIPT not in r.text  # the event and the operator, escaped
    assert client.get(f"/runs/{uid.lower()}").status_code == 200  # any case, as the CLI


def test_run_report_framed_in_its_own_policy_and_cached(client: TestClient,
                                                        lab: dict[str, Any]) -> None:
    uid = lab["uids"]["run0"]
    web = client.app.state.web
    before = web.reports.renders
    r = client.get(f"/runs/{uid}/report")
    assert r.status_code == 200 and "<html" in r.text
    assert r.headers["content-security-policy"] == REPORT_CSP
    assert r.headers["x-frame-options"] == "SAMEORIGIN"
    d = client.get(f"/runs/{uid}/report.html")
    assert d.content == r.content and "attachment" in d.headers["content-disposition"]
    assert web.reports.renders == before + 1  # the second one came from the cache


def test_certificates_list_and_states(client: TestClient) -> None:
    text = client.get("/certificates").text
    for number, state in (("TCL-2026-0001", "draft"), ("TCL-2026-0002", "approved"),
                          ("TCL-2026-0003", "withdrawn")):
        assert number in text and f'class="cstate {state}"' in text
    assert SCRIPT not in text and "Dr Ada Lane" in text


def test_certificate_page_files_and_checks(client: TestClient, lab: dict[str, Any]) -> None:
    text = client.get("/certificates/TCL-2026-0002").text
    assert 'href="/certificates/TCL-2026-0002/TCL-2026-0002.pdf"' in text
    assert 'href="/certificates/TCL-2026-0002/draft/TCL-2026-0002.pdf"' in text
    assert "no lab CA certificate" in text  # the checks need the keys folder
    assert f'href="/runs/{lab["uids"]["run3"]}"' in text
    draft = client.get("/certificates/TCL-2026-0001").text
    assert "not approved yet" in draft and "magbench certificate approve TCL-2026-0001" in draft
    withdrawn = client.get("/certificates/TCL-2026-0003").text
    assert "wrong customer" in withdrawn


def test_certificate_files_by_number(client: TestClient) -> None:
    signed = client.get("/certificates/TCL-2026-0002/TCL-2026-0002.pdf")
    assert signed.content == b"%PDF-1.7 signed"
    assert signed.headers["content-type"] == "application/pdf"
    assert "attachment" in signed.headers["content-disposition"]
    draft = client.get("/certificates/TCL-2026-0002/draft/TCL-2026-0002.pdf")
    assert draft.content == b"%PDF-1.7 draft"
    assert client.get("/certificates/TCL-2026-0001/TCL-2026-0001.coefficients.json"
                      ).content == b"{}"
    assert client.get("/certificates/TCL-2026-0001/TCL-2026-0002.pdf").status_code == 404


def test_approval_queue(client: TestClient) -> None:
    text = client.get("/approvals").text
    assert "TCL-2026-0001" in text and "TCL-2026-0002" not in text
    assert "S04 dip: undecided" in text and "thermal model off" in text
    assert "magbench certificate approve TCL-2026-0001 --approver NAME" in text


def test_nightly_trends_and_regression(client: TestClient) -> None:
    text = client.get("/nightly").text
    assert "azimuth-sweep/seed-1" in text and "data:image/png;base64," in text
    assert "regression: auto.azimuth_deg" in text and "2026-12-07" in text


def test_benches(client: TestClient) -> None:
    text = client.get("/benches").text
    assert "B2" in text and "bay 2" in text and "no bench key" in text


@pytest.mark.parametrize(("path", "status"), [
    ("/runs/R-20260101-9999", 404), ("/runs/999999", 404), ("/runs/99999999999999999999", 400),
    ("/runs/..%2F..%2Fetc%2Fpasswd", 404), ("/runs/../../etc/passwd", 404),
    ("/certificates/TCL-2026-9999", 404), ("/certificates/..%2Fstore", 400),
    ("/certificates/..store", 400),
    ("/certificates/TCL-2026-0001/..%2F..%2Fstore.sqlite", 404),
    ("/certificates/TCL-2026-0001/%2E%2E/x", 404), ("/static/..%2Fapp.py", 404),
    ("/runs?page=99999999999", 400), ("/runs?page=1000000", 404), ("/runs?page=-1", 400),
    ("/runs?page=abc", 400), (f"/runs?procedure={SCRIPT}", 400), (f"/runs?sub={SCRIPT}", 400),
    ("/runs?status=exploded", 400), ("/runs?since=2026-13-45", 400), ("/runs?x=1", 400),
    (f"/runs?{SCRIPT}=1", 400), ("/approvals?a=1", 400), ("/nowhere", 404),
])
def test_bad_input_is_a_4xx_page_and_one_log_line(client: TestClient, path: str, status: int,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="magbench.web"):
        r = client.get(path)
    assert r.status_code == status
    assert "<h1>" in r.text and "Traceback" not in r.text and SCRIPT not in r.text
    assert r.headers["content-security-policy"] == PAGE_CSP
    lines = [rec for rec in caplog.records if rec.name == "magbench.web"]
    assert len(lines) == 1 and f" {status} " in lines[0].getMessage()


def test_no_endpoint_writes(client: TestClient, lab: dict[str, Any]) -> None:
    before = Path(lab["path"]).read_bytes()
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        assert client.request(method, "/runs").status_code == 405
    assert Path(lab["path"]).read_bytes() == before


def test_a_fault_is_a_500_page_without_traceback(lab: dict[str, Any],
                                                 caplog: pytest.LogCaptureFixture) -> None:
    class Broken(JournalSource):
        def benches(self):
            raise RuntimeError("disk on fire")

    source = Broken(lab["path"], None)
    with TestClient(create_app(source)) as c, caplog.at_level(logging.INFO, "magbench.web"):
        r = c.get("/benches")
    source.close()
    assert r.status_code == 500 and "disk on fire" not in r.text
    assert "Traceback" not in r.text
    assert [x.getMessage() for x in caplog.records if x.name == "magbench.web"][-1].endswith(
        "RuntimeError: disk on fire")


def test_basic_auth(lab: dict[str, Any], tmp_path: Path) -> None:
    users = tmp_path / "users"
    users.write_text("# the lab's readers\n" + hash_password("qm", "s3cret") + "\n")
    source = JournalSource(lab["path"], None)
    with TestClient(create_app(source, PasswordFile(users))) as c:
        assert c.get("/runs").status_code == 401
        assert c.get("/runs", auth=("qm", "wrong")).status_code == 401
        assert c.get("/runs", auth=("nobody", "s3cret")).status_code == 401
        assert c.get("/runs", auth=("qm", "s3cret")).status_code == 200
        assert c.get("/static/web.css").status_code == 401
    source.close()


def test_cli_refuses_another_address_without_auth(capsys: pytest.CaptureFixture[str]) -> None:
    from bench.app import cli

    assert cli.main(["web", "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--auth FILE" in err


def test_cli_hash_password_line_is_accepted(capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch,
                                            tmp_path: Path) -> None:
    from bench.app import cli

    monkeypatch.setenv("MAGBENCH_WEB_PASSWORD", "pw")
    assert cli.main(["web", "--hash-password", "qm"]) == 0
    users = tmp_path / "users"
    users.write_text(capsys.readouterr().out)
    header = "Basic " + base64.b64encode(b"qm:pw").decode()
    assert PasswordFile(users).check(header) == "qm"
    users.write_text("qm:plain-text\n")
    with pytest.raises(UserInputError, match="line 1"):
        PasswordFile(users)


def test_a_long_run_is_checked_in_the_background_and_drawn_thinned(
        client: TestClient, lab: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    from bench.app.web import checks, report_cache

    monkeypatch.setattr(checks, "SYNC_SAMPLES", 100)  # run0 has 300 samples
    monkeypatch.setattr(checks, "DEFER_S", 0.0)
    monkeypatch.setattr(report_cache, "PAGE_SAMPLES", 100)
    web = client.app.state.web
    monkeypatch.setattr(web, "checks", checks.IntegrityChecks())
    uid = lab["uids"]["run0"]
    first = client.get(f"/runs/{uid}").text
    assert "checking the chain and seal of 300 samples" in first
    assert 'data-refresh="5"' in first and "one sample in 3" in first
    web.checks.wait()
    assert "chain verified up to record" in client.get(f"/runs/{uid}").text
    monkeypatch.setattr(web, "reports", report_cache.ReportCache())
    client.get(f"/runs/{uid}/report")
    client.get(f"/runs/{uid}/report.html")
    assert web.reports.renders == 2  # one from a third of the samples, one from them all


def test_samples_every_kth(lab: dict[str, Any]) -> None:
    from bench.store import Store

    with Store.open(lab["path"], read_only=True) as store:
        uid = lab["uids"]["run0"]
        every = store.samples(uid)
        third = store.samples(uid, stride=3)
        assert len(third) == 100 and len(store.sample_rows(uid, stride=3)) == 100
        assert set(third.t_s) <= set(every.t_s)


def test_nightly_last_nights_failures_from_its_folder(client: TestClient, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    web = client.app.state.web
    (tmp_path / "nightly.json").write_text(json.dumps({"night": "2026-12-07", "cases": [
        {"case_id": "ok-case", "passed": True, "checks": [], "regressions": []},
        {"case_id": "bad-case", "passed": False, "error": None, "regressions": [],
         "checks": [{"name": "azimuth", "value": 0.9, "op": "<=", "limit": 0.5,
                     "passed": False}], "kept": [f"{tmp_path}/kept/{SCRIPT}.sqlite"]}]}))
    monkeypatch.setattr(web, "nightly_dir", tmp_path)
    text = client.get("/nightly").text
    assert "bad-case" in text and "azimuth: 0.9 vs &lt;= 0.5" in text
    assert "ok-case" not in text.split("Last night")[1].split("<h2>azimuth")[0]
    assert SCRIPT not in text
    monkeypatch.setattr(web, "nightly_dir", tmp_path / "missing")
    assert "cannot read it" in client.get("/nightly").text


def test_cli_tls_needs_both_files(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from bench.app import cli

    assert cli.main(["web", "--tls-cert", str(tmp_path / "c.pem")]) == 2
    assert "--tls-cert and --tls-key together" in capsys.readouterr().err
    assert cli.main(["web", "--tls-cert", str(tmp_path / "c.pem"), "--tls-key",
                     str(tmp_path / "k.pem")]) == 2
    assert "no such file" in capsys.readouterr().err
