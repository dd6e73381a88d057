"""The certificate document's schema version (issue 23): version 2 added ``tool``.  A
certificate issued and approved in version 1's form (no ``tool`` key), as the release
before wrote it, still reads, verifies, amends and re-flashes; a new one is version 2."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import pytest
from helpers.approval_lab import (  # noqa: F401 (the module's lab fixture)
    ADA,
    ADA_PW,
    BENCH_PW,
    issue_draft,
    lab,
    magbench,
    verify,
)

from bench.certification import model as cm
from bench.store import Store

pytestmark = pytest.mark.slow  # the module's lab: three lock-step procedure runs


def version_1(cert: cm.Certificate) -> dict[str, Any]:
    """``to_dict`` as version 1 wrote it: no ``tool``."""
    doc = dataclasses.asdict(cert)
    del doc["tool"]
    return doc | {"schema_version": 1}


def document(lab: dict[str, Any], number: str) -> dict[str, Any]:  # noqa: F811
    with Store.open(lab["store"]) as store:
        return store.certificate(number).document


def test_a_version_1_certificate_still_verifies_amends_and_reflashes(
        lab: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: F811
    config = str(lab["config"])
    with monkeypatch.context() as old:  # issued and approved by the release before
        old.setattr(cm.Certificate, "to_dict", version_1)
        number = issue_draft(lab, tmp_path / "v1")
        old.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
        code, _, err = magbench("certificate", "approve", number, "--approver", ADA,
                                "--config", config, "--out", str(tmp_path / "v1"))
        assert code == 0, err
    doc = document(lab, number)
    assert doc["schema_version"] == 1 and "tool" not in doc
    assert cm.Certificate.from_dict(doc).tool is None

    code, out, _ = verify(tmp_path / "v1" / f"{number}.pdf", lab["config"], lab["keys"].folder)
    assert code == 0, out
    assert out.splitlines()[-1] == f"certificate {number}: verified"

    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", BENCH_PW)
    code, out, err = magbench("tool", "load", number, "--operator", "t", "--sim", "--config",
                              config)
    assert code == 0, err
    assert f"(certificate {number})" in out

    (tmp_path / "v2").mkdir()
    code, text, err = magbench("certificate", "amend", number, "--reason", "address",
                               "--config", config, "--out", str(tmp_path / "v2"))
    assert code == 0, err
    amended = re.search(r"certificate (TCL-\d{4}-\d{4}) replaces", text)[1]
    new = document(lab, amended)
    assert new["schema_version"] == cm.CERTIFICATE_SCHEMA_VERSION == 2
    assert new["tool"] is None  # written in today's form: the key is there, null
