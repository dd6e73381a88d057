"""Approval, amendment, withdrawal and ``certificate verify``, as a lab does them: sealed
runs on the simulated bench (lock-step), a draft issued, approved through the CLI by a
registered approver who is not the operator, then a forger's every move against a copy of
the store and of the PDF."""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
from pathlib import Path
from typing import Any

import pytest
from helpers.approval_lab import (  # noqa: F401 (lab: the module's fixture)
    ADA,
    ADA_PW,
    BENCH_PW,
    CA_PW,
    TESTER_PW,
    issue_draft,
    lab,
    magbench,
    verify,
)
from helpers.chain_tamper import recompute_chain, tamper
from helpers.store_content import new_run
from pypdf import PdfReader

from bench.errors import UserInputError
from bench.integrity.keys import KeyStore
from bench.store import Store
from reports.pdf_signature import sign_pdf


@pytest.fixture(scope="module")
def approved(lab: dict[str, Any]) -> dict[str, Any]:
    """One certificate issued and approved by Dr Ada Lane through the CLI."""
    out = lab["folder"] / "approved"
    number = issue_draft(lab, out)
    draft = (out / f"{number}.pdf").read_bytes()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
        code, text, err = magbench("certificate", "approve", number, "--approver", ADA,
                                   "--config", str(lab["config"]), "--out", str(out))
    assert code == 0, err
    pdf = out / f"{number}.pdf"
    return {"number": number, "pdf": pdf, "draft": draft, "stdout": text,
            "pages": [p.extract_text() for p in PdfReader(pdf).pages]}


@pytest.fixture
def copy(lab: dict[str, Any], tmp_path: Path) -> dict[str, Path]:
    """A copy of the lab's store (to tamper with) and a configuration that points at it."""
    store = tmp_path / "store.sqlite"
    with sqlite3.connect(lab["store"]) as src, sqlite3.connect(store) as dst:
        src.backup(dst)
    config = tmp_path / "bench.toml"
    config.write_text(lab["config"].read_text().replace(str(lab["store"]), str(store)))
    return {"store": store, "config": config}


# --- draft and approval ------------------------------------------------------------------
def test_a_draft_says_draft_on_every_page_and_does_not_verify(lab: dict[str, Any],
                                                              tmp_path: Path) -> None:
    number = issue_draft(lab, tmp_path / "draft")
    pdf = tmp_path / "draft" / f"{number}.pdf"
    pages = [p.extract_text() for p in PdfReader(pdf).pages]
    assert len(pages) >= 2
    for text in pages:
        assert "DRAFT — NOT APPROVED, NOT VALID" in text
    assert "Records and integrity" in pages[-1] and "sealed by bench-1" in pages[-1]
    code, out, _ = verify(pdf, lab["config"], lab["keys"].folder)
    assert code == 1
    assert "it is not signed: a draft" in out and "NOT VERIFIED" in out


def test_the_approved_certificate_verifies(lab: dict[str, Any],
                                          approved: dict[str, Any]) -> None:
    assert "approved by Dr Ada Lane (Technical manager)" in approved["stdout"]
    for text in approved["pages"]:
        assert "DRAFT" not in text
    text = "\n".join(approved["pages"])
    assert f"Authorised by {ADA}" in text and "Role Technical manager" in text
    code, out, err = verify(approved["pdf"], lab["config"], lab["keys"].folder)
    assert code == 0, out + err
    assert out.splitlines()[-1] == f"certificate {approved['number']}: verified"
    assert out.count("\nok ") + out.startswith("ok ") == 7  # signature, DCC, 2 store, 3 runs
    code, out, _ = verify(approved["pdf"], lab["config"], lab["keys"].folder, "--json")
    doc = json.loads(out)
    assert code == 0 and doc["verified"] and doc["schema_version"] == 1


def test_the_certificate_carries_the_seals_and_the_dcc_digest(lab: dict[str, Any],
                                                             approved: dict[str, Any]) -> None:
    import hashlib

    reader = PdfReader(approved["pdf"])
    files = {name: data[-1] for name, data in reader.attachments.items()}
    record = json.loads(files[f"{approved['number']}.integrity.json"])
    dcc = files[f"{approved['number']}.dcc.xml"]
    assert record["dcc"]["sha256"] == hashlib.sha256(dcc).hexdigest()
    assert b"Dr Ada Lane" in dcc  # the DCC names the approver too
    with Store.open_reader(lab["store"]) as store:
        for run in record["runs"]:
            seal = store.seal(run["run"])
            assert (run["head"], run["signer"], run["signature"]) == (
                seal.head, "bench-1", seal.signature.hex())
        cert = store.certificate(approved["number"])
    assert cert.state == "approved" and cert.action("approve").actor == ADA
    assert {f"approved/{approved['number']}.pdf", f"approved/{approved['number']}.dcc.xml"} \
        <= set(cert.files)


def test_the_operator_cannot_approve_their_own_run(lab: dict[str, Any], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    number = issue_draft(lab, tmp_path)
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", TESTER_PW)
    code, _, err = magbench("certificate", "approve", number, "--approver", "tester",
                            "--config", str(lab["config"]), "--out", str(tmp_path))
    assert code == 2
    assert "tester is the operator of the as-left verification run" in err
    assert len(err.strip().splitlines()) == 1


def test_an_unregistered_name_cannot_approve(lab: dict[str, Any], tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    number = issue_draft(lab, tmp_path)
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
    code, _, err = magbench("certificate", "approve", number, "--approver", "Mallory",
                            "--config", str(lab["config"]), "--out", str(tmp_path))
    assert code == 2 and "'Mallory' is not a registered approver" in err
    with Store.open_reader(lab["store"]) as store:
        assert store.certificate(number).state == "draft"


def test_a_wrong_passphrase_approves_nothing(lab: dict[str, Any], tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    number = issue_draft(lab, tmp_path)
    before = (tmp_path / f"{number}.pdf").read_bytes()
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", "not-it")
    code, _, err = magbench("certificate", "approve", number, "--approver", ADA,
                            "--config", str(lab["config"]), "--out", str(tmp_path))
    assert code == 2 and "wrong passphrase" in err
    assert (tmp_path / f"{number}.pdf").read_bytes() == before
    assert not list(tmp_path.glob(".*.part"))


def test_a_run_whose_seal_does_not_verify_cannot_be_approved(
        lab: dict[str, Any], copy: dict[str, Path], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    number = issue_draft(lab, tmp_path / "out", copy["config"])
    with Store.open_reader(copy["store"]) as store:
        record = next(r for r in store.chain_records(lab["runs"]["calibration"])
                      if "samples" in r.covers)
    tamper(copy["store"], f"UPDATE samples SET mx = mx + 0.05 WHERE id = "
                          f"{record.covers['samples'][0]}")
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
    code, _, err = magbench("certificate", "approve", number, "--approver", ADA, "--config",
                            str(copy["config"]), "--keys", str(lab["keys"].folder),
                            "--out", str(tmp_path / "out"))
    assert code == 2
    assert f"calibration run {lab['runs']['calibration']}: TAMPERED at record {record.n}" in err
    assert "only sealed runs can be approved" in err


def test_an_approved_certificate_is_not_approved_twice(lab: dict[str, Any],
                                                      approved: dict[str, Any],
                                                      tmp_path: Path) -> None:
    code, _, err = magbench("certificate", "approve", approved["number"], "--approver", ADA,
                            "--config", str(lab["config"]), "--out", str(tmp_path))
    assert code == 2 and "it was approved by Dr Ada Lane" in err


# --- what verify catches -----------------------------------------------------------------
def test_a_flipped_byte_in_the_pdf_fails(lab: dict[str, Any], approved: dict[str, Any],
                                         tmp_path: Path) -> None:
    data = bytearray(approved["pdf"].read_bytes())
    for i, offset in enumerate((len(approved["draft"]) // 3, len(data) - 200)):
        flipped = data.copy()
        flipped[offset] ^= 0x01
        pdf = tmp_path / f"flipped{i}.pdf"
        pdf.write_bytes(bytes(flipped))
        code, out, _ = verify(pdf, lab["config"], lab["keys"].folder)
        assert code == 1, (offset, out)
        assert "FAIL" in out and "NOT VERIFIED" in out


@pytest.mark.parametrize("edit", [
    "UPDATE samples SET mx = mx + 0.05 WHERE id = (SELECT min(id) FROM samples WHERE "
    "run_id = (SELECT id FROM runs WHERE uid = '{calibration}'))",
    "UPDATE results SET K = '[[1,0,0],[0,1,0],[0,0,1]]' WHERE run_id = (SELECT id FROM runs "
    "WHERE uid = '{calibration}')",
    "UPDATE measurements SET value = value + 0.1 WHERE run_id = (SELECT id FROM runs "
    "WHERE uid = '{as_left}')",
    "DELETE FROM samples WHERE id = (SELECT max(id) FROM samples WHERE run_id = (SELECT id "
    "FROM runs WHERE uid = '{as_left}'))",
], ids=["sample edited", "result edited", "verification value edited", "sample deleted"])
def test_an_edited_store_fails(lab: dict[str, Any], approved: dict[str, Any],
                               copy: dict[str, Path], edit: str) -> None:
    tamper(copy["store"], edit.format(**lab["runs"]))
    code, out, _ = verify(approved["pdf"], copy["config"], lab["keys"].folder)
    assert code == 1, out
    assert re.search(r"FAIL +[\w -]+ run R-\d{8}-\d{4}: TAMPERED at record \d+", out), out


def test_a_chain_recomputed_after_an_edit_fails(lab: dict[str, Any], approved: dict[str, Any],
                                                copy: dict[str, Path]) -> None:
    uid = lab["runs"]["calibration"]
    with Store.open_reader(copy["store"]) as store:
        run_id = store.get_run(uid).id
    tamper(copy["store"], f"UPDATE samples SET mx = mx + 0.05 WHERE id = (SELECT min(id) "
                          f"FROM samples WHERE run_id = {run_id})")
    recompute_chain(copy["store"], run_id)
    code, out, _ = verify(approved["pdf"], copy["config"], lab["keys"].folder)
    assert code == 1
    assert f"calibration run {uid}: TAMPERED" in out and "recomputed after a change" in out


def test_a_pdf_signed_by_a_key_the_lab_ca_did_not_issue_fails(
        lab: dict[str, Any], approved: dict[str, Any], tmp_path: Path) -> None:
    forger = KeyStore(tmp_path / "forged")
    forger.init_lab("x" * 8, "Test calibration lab", "bench-1")
    forger.add_approver(ADA, "Technical manager", "x" * 8, "y" * 8)
    signed = sign_pdf(approved["draft"], forger.approver_signer(ADA, "y" * 8),
                      forger.ca_certificate(), reason="approval", location="here")
    pdf = tmp_path / "forged.pdf"
    pdf.write_bytes(signed)
    code, out, _ = verify(pdf, lab["config"], lab["keys"].folder)
    assert code == 1
    assert "the signer (Dr Ada Lane) has no certificate from the lab CA" in out


def test_a_withdrawn_certificate_fails(lab: dict[str, Any], approved: dict[str, Any],
                                       copy: dict[str, Path]) -> None:
    code, out, err = magbench("certificate", "withdraw", approved["number"], "--reason",
                              "wrong sub serial", "--config", str(copy["config"]))
    assert code == 0, err
    code, out, _ = verify(approved["pdf"], copy["config"], lab["keys"].folder)
    assert code == 1 and "WITHDRAWN" in out and "wrong sub serial" in out
    code, _, err = magbench("certificate", "withdraw", approved["number"], "--reason", "again",
                            "--config", str(copy["config"]))
    assert code == 2 and "it was withdrawn" in err


def test_an_amendment_replaces_the_certificate(lab: dict[str, Any], approved: dict[str, Any],
                                              copy: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "amended"
    out.mkdir()
    code, text, err = magbench("certificate", "amend", approved["number"], "--reason",
                               "customer address corrected", "--customer",
                               "Drillco Ltd, 7 Rig Street", "--config", str(copy["config"]),
                               "--out", str(out))
    assert code == 0, err
    new = re.search(r"certificate (TCL-\d{4}-\d{4}) replaces", text).group(1)
    assert new != approved["number"]
    pages = [p.extract_text() for p in PdfReader(out / f"{new}.pdf").pages]
    joined = "\n".join(pages)
    assert f"replaces certificate {approved['number']}" in joined
    assert "customer address corrected" in joined and "7 Rig Street" in joined
    assert all("DRAFT" in p for p in pages)
    with Store.open_reader(copy["store"]) as store:
        assert store.certificate(new).replaces == approved["number"]
        old = store.certificate(approved["number"])
        assert old.state == "replaced" and old.action("amend").data == {"replaced_by": new}
    code, text, _ = verify(approved["pdf"], copy["config"], lab["keys"].folder)
    assert code == 1 and f"REPLACED by {new}" in text


def test_a_store_without_the_runs_gives_4_and_still_checks_the_signature(
        lab: dict[str, Any], approved: dict[str, Any], tmp_path: Path) -> None:
    config = tmp_path / "other.toml"
    config.write_text(f'[store]\npath = "{tmp_path / "other.sqlite"}"\n')
    with Store.open(tmp_path / "other.sqlite"):
        pass
    code, out, _ = verify(approved["pdf"], config, lab["keys"].folder)
    assert code == 4, out
    assert out.startswith("ok      signature: Dr Ada Lane")
    assert "missing store: no certificate" in out


@pytest.mark.parametrize("content", [None, b"not a pdf at all", b""])
def test_bad_input_is_2(lab: dict[str, Any], tmp_path: Path, content: bytes | None) -> None:
    pdf = tmp_path / "x.pdf"
    if content is not None:
        pdf.write_bytes(content)
    code, out, err = verify(pdf, lab["config"], lab["keys"].folder)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1


def test_the_verify_result_is_the_same_without_the_keys_folders_private_parts(
        lab: dict[str, Any], approved: dict[str, Any], tmp_path: Path) -> None:
    public = tmp_path / "public"
    public.mkdir()
    for name in ("ca.cert.pem", "ca.crl.pem"):  # what a lab hands to a verifier
        shutil.copy(lab["keys"].folder / name, public / name)
    code, out, _ = verify(approved["pdf"], lab["config"], public)
    assert code == 0, out


def test_show_json_gives_the_certificate_state_and_actions(lab: dict[str, Any],
                                                          approved: dict[str, Any]) -> None:
    code, out, _ = magbench("show", lab["runs"]["as_left"], "--json", "--config",
                            str(lab["config"]))
    doc = json.loads(out)
    [cert] = [c for c in doc["certificates"] if c["number"] == approved["number"]]
    assert cert["state"] == "approved" and cert["replaces"] is None
    assert [(a["action"], a["actor"]) for a in cert["actions"]] == [("approve", ADA)]
    assert doc["integrity"]["state"] == "sealed" and doc["integrity"]["trusted"] is True


def test_an_unreachable_timestamp_server_approves_nothing(lab: dict[str, Any], tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on: the connection is refused
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    number = issue_draft(lab, tmp_path)
    monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
    code, _, err = magbench("certificate", "approve", number, "--approver", ADA, "--config",
                            str(lab["config"]), "--out", str(tmp_path), "--timestamp-url",
                            f"http://127.0.0.1:{port}/tsr")
    assert code == 2 and "no timestamp" in err and "PAdES B-B" in err
    with Store.open_reader(lab["store"]) as store:
        assert store.certificate(number).state == "draft"
    assert not list(tmp_path.glob(".*.part"))


def test_an_action_happens_to_a_certificate_once_even_between_processes(tmp_path: Path
                                                                        ) -> None:
    with Store.open(tmp_path / "s.sqlite") as store:
        ref = new_run(store)
        store.add_certificate("TCL-2026-0001", ref, {"number": "TCL-2026-0001"}, {})
        store.add_certificate_action("TCL-2026-0001", "approve", data={"approver": "a"})
        with Store.open(tmp_path / "s.sqlite") as other, \
                pytest.raises(UserInputError, match="approve was recorded meanwhile"):
            other.add_certificate_action("TCL-2026-0001", "approve", data={"approver": "b"})
        cert = store.certificate("TCL-2026-0001")
        assert [a.data for a in cert.actions] == [{"approver": "a"}]
        assert cert.state == "approved"
