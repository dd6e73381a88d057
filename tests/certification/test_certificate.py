"""A certificate issued as a lab would: as-found verification, multi-position calibration,
as-left verification on the simulated bench in lock-step, then ``magbench certificate
issue`` through the CLI.  The PDF's text is read back (pypdf) and compared with the store;
the DCC is validated; the files are the ones the store keeps."""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.lab_runs import lab_runs, write_config
from pypdf import PdfReader

from bench.app import cli
from bench.certification.builder import conformity_statement
from bench.certification.decision import Rule
from bench.config import load_config
from bench.store import Store
from reports.dcc import validate_dcc


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("lab")
    config_path = write_config(folder)
    yield {"folder": folder, "config": config_path, "runs": lab_runs(config_path)}


def issue(lab: dict[str, Any], capsys: Any, run: str, out: Path, *extra: str
          ) -> tuple[int, str, str]:
    out.mkdir(exist_ok=True)
    received = (dt.date.today() - dt.timedelta(days=3)).isoformat()
    code = cli.main(["certificate", "issue", run, "--customer", "Drillco Ltd, 5 Rig Street",
                     "--received", received, "--config", str(lab["config"]),
                     "--out", str(out), *extra])
    out_text, err = capsys.readouterr()
    return code, out_text, err


@pytest.fixture(scope="module")
def issued(lab: dict[str, Any]) -> dict[str, Any]:
    """One certificate of the as-left run (the CLI in-process, its output captured)."""
    import contextlib

    out = lab["folder"] / "issued"
    out.mkdir()
    stdout = io.StringIO()
    received = (dt.date.today() - dt.timedelta(days=3)).isoformat()
    with contextlib.redirect_stdout(stdout):
        code = cli.main(["certificate", "issue", lab["runs"]["as_left"], "--customer",
                         "Drillco Ltd, 5 Rig Street", "--received", received, "--config",
                         str(lab["config"]), "--out", str(out)])
    assert code == 0, stdout.getvalue()
    number = re.search(r"certificate (TCL-\d{4}-\d{4})", stdout.getvalue()).group(1)
    reader = PdfReader(out / f"{number}.pdf")
    pages = [page.extract_text() for page in reader.pages]
    return {"out": out, "number": number, "reader": reader, "pages": pages,
            "text": "\n".join(pages), "received": received, "stdout": stdout.getvalue()}


def test_the_number_and_page_x_of_y_are_on_every_page(issued: dict[str, Any]) -> None:
    number, pages = issued["number"], issued["pages"]
    assert number == f"TCL-{dt.date.today().year}-0001"
    for i, text in enumerate(pages, 1):
        assert f"Certificate {number}" in text
        assert f"Page {i} of {len(pages)}" in text


def test_every_required_item_is_present(issued: dict[str, Any], lab: dict[str, Any]) -> None:
    text = issued["text"]
    runs = lab["runs"]
    for phrase in ["Calibration Certificate", "Test calibration lab", "1 Bench Road, Testtown",
                   "CNAS L0000", "Drillco Ltd, 5 Rig Street", "serial SIM-000000",
                   f"Date of receipt {issued['received']}", "Date of calibration",
                   "Date of issue", "multi-position 1.0, verification 1.0",
                   "no deviation from the method", runs["calibration"], runs["as_left"],
                   runs["as_found"], "Operator tester", "Results as left",
                   "Results as found", "coverage factor k = 2", "95 %", "Coefficients",
                   "Temperature of the sub", "Reference field", "standard uncertainty",
                   "Metrological traceability", "encoders, certificate ENC-7",
                   "Decision rule", "Simple acceptance", "Approval", "pending approval",
                   "results relate only to the item calibrated",
                   "not be reproduced except in full", "End of certificate"]:
        assert phrase in text, phrase


def test_the_values_are_the_stored_ones(issued: dict[str, Any], lab: dict[str, Any]) -> None:
    text = issued["text"]
    with Store.open_reader(load_config(lab["config"]).store.path) as store:
        [auto] = [r for r in store.results(lab["runs"]["calibration"]) if r.method == "auto"]
        [cert] = store.certificates(lab["runs"]["as_left"])
        doc = cert.document
    for row in auto.K:  # K as printed (6 decimals) equals the stored K
        line = " ".join(f"{v:.6f}" for v in row)
        assert line in text, line
    assert " ".join(f"{v:.4f}" for v in auto.b) not in ("",)
    for v in auto.b:
        assert f"{v:.4f}" in text
    assert doc["number"] == issued["number"] and doc["item"]["serial"] == "SIM-000000"
    checks = doc["as_left"]["checks"]
    assert len(checks) == 24 and all(c["U"] > 0 for c in checks)
    # with the survey's small uncertainty every check is decided, and this sub conforms
    assert {c["verdict"] for c in checks} == {"pass"}
    assert "The item conforms: all 24 as-left checks" in text
    maxima = doc["max_U"]
    assert maxima["total field"] == max(c["U"] for c in checks
                                        if c["quantity"] == "total field")
    assert f"total field {maxima['total field']:.0f} nT" in text
    as_found = doc["as_found"]["checks"]
    assert any(c["verdict"] == "fail" for c in as_found)  # the raw sub does not conform


def test_the_dcc_validates_is_attached_and_the_store_keeps_every_file(
        issued: dict[str, Any], lab: dict[str, Any]) -> None:
    number, out = issued["number"], issued["out"]
    dcc = (out / f"{number}.dcc.xml").read_bytes()
    validate_dcc(dcc)
    assert issued["reader"].attachments[f"{number}.dcc.xml"] == [dcc]
    assert number.encode() in dcc and b"SIM-000000" in dcc
    with Store.open_reader(load_config(lab["config"]).store.path) as store:
        cert = store.certificate(number)
        assert set(cert.files) == {p.name for p in out.iterdir()}
        for name, digest in cert.files.items():
            data = (out / name).read_bytes()
            assert hashlib.sha256(data).hexdigest() == digest
            assert store.certificate_file(number, name) == data
    assert not list(out.glob("*.part")) and not list(out.glob(".*.part"))


def test_the_coefficients_carry_the_number_and_the_stored_k(
        issued: dict[str, Any], lab: dict[str, Any]) -> None:
    import json

    doc = json.loads((issued["out"] / f"{issued['number']}.coefficients.json").read_text())
    assert doc["certificate_number"] == issued["number"]
    with Store.open_reader(load_config(lab["config"]).store.path) as store:
        [auto] = [r for r in store.results(lab["runs"]["calibration"]) if r.method == "auto"]
    np.testing.assert_allclose(np.reshape(doc["K"], (3, 3)), auto.K, rtol=1e-8)


@pytest.mark.parametrize("which, words", [
    ("calibration", "is a multi-position run"),
    ("as_found", "applied no calibration"),
])
def test_a_run_that_cannot_be_certified_is_refused(
        lab: dict[str, Any], capsys: Any, which: str, words: str) -> None:
    out = lab["folder"] / f"refused-{which}"
    code, _, err = issue(lab, capsys, lab["runs"][which], out)
    assert code == 2
    [line] = err.splitlines()
    assert words in line
    assert list(out.iterdir()) == []


def test_received_after_the_calibration_and_an_empty_customer_are_refused(
        lab: dict[str, Any], capsys: Any) -> None:
    out = lab["folder"] / "refused-dates"
    out.mkdir()
    tomorrow = (dt.date.today() + dt.timedelta(days=1)).isoformat()
    code = cli.main(["certificate", "issue", lab["runs"]["as_left"], "--customer", "x",
                     "--received", tomorrow, "--config", str(lab["config"]), "--out",
                     str(out)])
    assert code == 2 and "after the calibration" in capsys.readouterr().err
    code = cli.main(["certificate", "issue", lab["runs"]["as_left"], "--customer", " ",
                     "--received", "2020-01-01", "--config", str(lab["config"]), "--out",
                     str(out)])
    assert code == 2 and "--customer" in capsys.readouterr().err
    assert list(out.iterdir()) == []


def test_undecided_checks_give_no_conformity_and_recommend_a_survey() -> None:
    from bench.certification import model as cm

    checks = (cm.Check("inc 30 az 0", "total field", "nT", 20.0, 300.0, 280.0, "undecided"),
              cm.Check("inc 30 az 0", "inclination", "deg", 0.01, 0.1, 0.02, "pass"))
    statement, recommendation = conformity_statement(cm.Results("R", "C", checks), Rule())
    assert statement.startswith("No statement of conformity can be made for total field")
    assert recommendation is not None and "site survey" in recommendation


def test_show_json_lists_the_runs_certificates(issued: dict[str, Any], lab: dict[str, Any],
                                                capsys: Any) -> None:
    import json

    capsys.readouterr()
    assert cli.main(["show", lab["runs"]["as_left"], "--json", "--config",
                     str(lab["config"])]) == 0
    doc = json.loads(capsys.readouterr().out)
    [cert] = [c for c in doc["certificates"] if c["number"] == issued["number"]]
    assert cert["verdict"] == "pass" and f"{issued['number']}.pdf" in cert["files"]
    assert cert["document"]["item"]["serial"] == "SIM-000000"


def stored_auto(**changes: Any) -> Any:
    """A stored auto result that may be certified, with ``changes``."""
    import dataclasses

    from bench.store.schema import StoredResult

    base = StoredResult(1, 1, "2026-12-16", "auto", "full", np.eye(3), np.zeros(3), 52.9,
                        53.9, {"field_error_rms_uT": 0.05},
                        {"identifiable": True, "rank": 12, "condition": 10.0,
                         "unobservable": []}, 0.1, 10, None, None, [])
    return dataclasses.replace(base, **changes)


@pytest.mark.parametrize("changes, words", [
    ({"observability": {"identifiable": False, "rank": 10, "condition": None,
                        "unobservable": ["z offset"]}}, "does not identify all 12"),
    ({"observability": {"identifiable": True, "rank": 12, "condition": 10.0,
                        "unobservable": ["handedness: gravity stayed in one plane"]}},
     "mirror-ambiguous"),
    ({"K": np.diag([1.0, 1.0, -1.0])}, "left-handed"),
    ({"warnings": ["bx ended within 1 % of the search box's bound"]}, "carries a warning"),
])
def test_a_calibration_that_cannot_be_certified_is_refused(changes: dict[str, Any],
                                                          words: str) -> None:
    from bench.certification.builder import refuse_uncertifiable
    from bench.errors import UserInputError

    refuse_uncertifiable("R-1", stored_auto())  # the unchanged one passes
    with pytest.raises(UserInputError, match=words):
        refuse_uncertifiable("R-1", stored_auto(**changes))
