"""The web pages over a real lab's journal: sealed lock-step runs, a certificate approved
through the CLI (the checks of ``certificate verify`` all hold on its page), a draft in the
queue, and a tampered copy of the store shown as TAMPERED."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from helpers.chain_tamper import tamper
from helpers.web_lab import lab, web_lab  # noqa: F401 (the module's fixtures)
from starlette.testclient import TestClient

from bench.app.web.app import create_app
from bench.app.web.source import JournalSource
from bench.integrity.keys import KeyStore

pytestmark = pytest.mark.slow  # the module's lab: three lock-step procedure runs


def _client(store: Path, keys: KeyStore) -> TestClient:
    return TestClient(create_app(JournalSource(store, keys)))


def test_approved_certificate_verifies_on_its_page(web_lab: dict[str, Any]) -> None:
    c = _client(web_lab["store"], web_lab["keys"])
    text = c.get(f"/certificates/{web_lab['approved']}").text
    assert text.count('<li class="ok">') >= 5 and 'class="fail"' not in text
    assert "approved by Dr Ada Lane" in text and "(this file)" in text
    pdf = c.get(f"/certificates/{web_lab['approved']}/{web_lab['approved']}.pdf")
    assert pdf.content.startswith(b"%PDF") and pdf.content == (
        web_lab["folder"] / "certificates" / f"{web_lab['approved']}.pdf").read_bytes()


def test_runs_sealed_and_draft_queued(web_lab: dict[str, Any]) -> None:
    c = _client(web_lab["store"], web_lab["keys"])
    run = c.get(f"/runs/{web_lab['runs']['as_left']}").text
    assert "sealed by" in run and web_lab["approved"] in run
    queue = c.get("/approvals").text
    assert web_lab["draft"] in queue and web_lab["approved"] not in queue
    assert "bench key" in c.get("/benches").text
    report = c.get(f"/runs/{web_lab['runs']['calibration']}/report")
    assert report.status_code == 200 and "data:image/png;base64," in report.text


def test_a_tampered_run_shows_tampered(web_lab: dict[str, Any], tmp_path: Path) -> None:
    store = tmp_path / "store.sqlite"
    shutil.copy(web_lab["store"], store)
    uid = web_lab["runs"]["as_left"]
    tamper(store, f"UPDATE measurements SET value = value + 1 WHERE run_id = (SELECT id FROM "
                  f"runs WHERE uid = '{uid}')")
    c = _client(store, web_lab["keys"])
    assert "TAMPERED at record" in c.get(f"/runs/{uid}").text
    cert = c.get(f"/certificates/{web_lab['approved']}").text
    assert '<li class="fail"><strong>FAIL</strong> as-left verification run' in cert
