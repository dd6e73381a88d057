"""``magbench certificate verify FILE.pdf``: is this the certificate the lab approved, and do
the runs it rests on still hold what was approved?

The checks, each one line: the PDF's signature (intact, over the whole file, by a key the
lab CA issued and had not revoked when it signed); the attached DCC against the digest the
signed integrity record gives; in the store, the approval of exactly this file, that the
certificate is neither withdrawn nor replaced, and each run's chain and seal, which must be
the seal the certificate carries.  Exit 0: all hold; 1: one does not (it says which); 2: bad
input; 4: the certificate or a run is not in the given store (the signature is still
checked and reported).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pypdf import PdfReader

from bench.app.certificate_commands import APPROVED, integrity_name, replaced_by
from bench.app.key_commands import lab_keys
from bench.app.lab_certificates import lab_configured
from bench.app.lab_commands import lab_connection
from bench.certification.model import INTEGRITY_SCHEMA_VERSION
from bench.config import load_config
from bench.errors import UserInputError
from bench.integrity.keys import KeyStore
from bench.integrity.verification import verify_run
from bench.store import Store
from reports.pdf_signature import check_pdf_signature

EXIT_MISMATCH, EXIT_NOT_IN_STORE = 1, 4
VERIFY_SCHEMA_VERSION = 1


@dataclass
class Verification:
    """Every check made, in order: (``ok`` | ``FAIL`` | ``missing``, what)."""

    file: Path
    number: str | None = None
    checks: list[tuple[str, str]] = field(default_factory=list)

    def ok(self, text: str) -> None:
        self.checks.append(("ok", text))

    def fail(self, text: str) -> None:
        self.checks.append(("FAIL", text))

    def missing(self, text: str) -> None:
        self.checks.append(("missing", text))

    @property
    def exit_code(self) -> int:
        states = {s for s, _ in self.checks}
        return EXIT_MISMATCH if "FAIL" in states else \
            EXIT_NOT_IN_STORE if "missing" in states else 0

    def summary(self) -> str:
        name = f"certificate {self.number}" if self.number else str(self.file)
        failed = sum(s == "FAIL" for s, _ in self.checks)
        if failed:
            return f"{name}: NOT VERIFIED ({failed} check{'s' * (failed > 1)} failed)"
        if self.exit_code == EXIT_NOT_IN_STORE:
            return f"{name}: signature checked; not verified against this store"
        return f"{name}: verified"

    def to_dict(self) -> dict[str, Any]:
        return {"schema_version": VERIFY_SCHEMA_VERSION, "file": str(self.file),
                "certificate": self.number, "exit_code": self.exit_code,
                "verified": self.exit_code == 0,
                "checks": [{"result": s, "text": t} for s, t in self.checks]}


def read_pdf(path: Path) -> bytes:
    """The file's bytes; a file that is not there or not a PDF at all is bad input."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserInputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise UserInputError(f"{path}: is a folder; give the certificate's PDF") from None
    except OSError as exc:
        raise UserInputError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not data.startswith(b"%PDF-"):
        raise UserInputError(f"{path}: not a PDF file; give the certificate's PDF")
    return data


NO_STORE = "no store to check the runs against; give --config with the lab's store"


def verify_certificate(path: Path, keys: KeyStore, store: Store | None,
                       no_store: str = NO_STORE) -> Verification:
    """All checks of one certificate PDF (``store`` None: there is no store to check, for
    the reason ``no_store`` gives)."""
    return verify_pdf(read_pdf(path), path, keys, store, no_store)


def verify_pdf(data: bytes, path: Path, keys: KeyStore, store: Any,
               no_store: str = NO_STORE) -> Verification:
    """The checks of a PDF's bytes (``path``: its name in the messages); ``store`` is any
    run reader with certificates (the journal, the lab store's view of one bench), or None
    for the reason ``no_store`` gives."""
    result = Verification(path)
    ca = keys.ca_certificate()
    signature = check_pdf_signature(data, ca, keys.trust_at)
    if signature.ok:
        result.ok(f"signature: {signature.signer}, signed "
                  f"{signature.signed_at:%Y-%m-%d %H:%M} UTC (its own clock), certificate "
                  f"issued by the lab CA ({ca.subject.rfc4514_string()}), not revoked")
    for problem in signature.problems:
        result.fail(f"signature: {problem}")
    record = _integrity_record(data, result)
    if record is None:
        return result
    result.number = record["certificate"]
    if store is None:
        result.missing(no_store)
        return result
    _check_store(result, store, record, hashlib.sha256(data).hexdigest(), keys)
    return result


def _integrity_record(data: bytes, result: Verification) -> dict[str, Any] | None:
    """The attached integrity record, its DCC checked against it (None: not usable)."""
    try:
        attachments = PdfReader(io.BytesIO(data)).attachments
        files = {name: contents[-1] for name, contents in attachments.items()}
    except Exception as exc:  # a damaged file: pypdf raises many error types
        result.fail(f"attachments: the file cannot be read ({type(exc).__name__}: {exc})")
        return None
    names = [n for n in files if n.endswith(".integrity.json")]
    if len(names) != 1:
        result.fail("attachments: no integrity record; not a certificate magbench approved")
        return None
    try:
        record = json.loads(files[names[0]])
        number, dcc = record["certificate"], record["dcc"]
        if record.get("schema_version") != INTEGRITY_SCHEMA_VERSION or \
                names[0] != integrity_name(number):
            raise ValueError("unknown layout")
    except (ValueError, KeyError, TypeError) as exc:
        result.fail(f"attachments: the integrity record cannot be read ({exc})")
        return None
    attached = files.get(dcc["name"])
    if attached is None:
        result.fail(f"DCC: {dcc['name']} is not attached")
    elif hashlib.sha256(attached).hexdigest() != dcc["sha256"]:
        result.fail(f"DCC: the attached {dcc['name']} is not the one the certificate was "
                    "signed with (its SHA-256 differs)")
    else:
        result.ok(f"DCC: {dcc['name']} matches its SHA-256 {dcc['sha256'][:16]}…")
    return record


def _check_store(result: Verification, store: Store, record: dict[str, Any], sha256: str,
                 keys: KeyStore) -> None:
    number = record["certificate"]
    try:
        cert = store.certificate(number)
    except UserInputError:
        result.missing(f"store: no certificate {number} in {_where(store)}")
        return
    approval = cert.action("approve")
    if approval is None:
        result.fail(f"store: {number} was never approved there")
    elif (approval.data or {}).get("pdf_sha256") != sha256 or \
            cert.files.get(f"{APPROVED}{number}.pdf") != sha256:
        result.fail(f"store: this PDF is not the one recorded as approved by "
                    f"{approval.actor} on {approval.t[:10]}")
    else:
        result.ok(f"store: approved by {approval.actor} on {approval.t[:16]} (this file)")
    if cert.state == "withdrawn":
        withdrawn = cert.action("withdraw")
        assert withdrawn is not None
        result.fail(f"store: WITHDRAWN on {withdrawn.t[:10]} by {withdrawn.actor}: "
                    f"{withdrawn.reason}")
    elif cert.state == "replaced":
        amended = cert.action("amend")
        assert amended is not None
        result.fail(f"store: REPLACED by {replaced_by(cert)} on {amended.t[:10]}: "
                    f"{amended.reason}")
    else:
        result.ok("store: not withdrawn, not replaced")
    for run in record["runs"]:
        _check_run(result, store, run, keys)


def _check_run(result: Verification, store: Store, run: dict[str, Any],
               keys: KeyStore) -> None:
    uid, role = run["run"], run["role"]
    try:
        store.get_run(uid)
    except UserInputError:
        result.missing(f"{role} run {uid}: not in {_where(store)}")
        return
    status = verify_run(store, uid, keys.trust_at)
    seal = store.seal(uid)
    if not status.ok:
        result.fail(f"{role} run {uid}: {status.describe()}")
    elif seal is None or seal.head != run["head"] or seal.signature.hex() != run["signature"]:
        result.fail(f"{role} run {uid}: its seal is not the one the certificate carries")
    else:
        result.ok(f"{role} run {uid}: {status.describe()}, as approved ({status.records} "
                  "records)")


def _verify_in_lab(pdf: Path, data: bytes, keys: KeyStore, config: Any) -> Verification:
    """Against the lab store: the certificate's station found by its number (any PC)."""
    from bench.lab.certificates import LabBook, station_of_certificate

    record = _integrity_record(data, Verification(pdf))
    if record is None:
        return verify_certificate(pdf, keys, None)
    number = record["certificate"]
    with lab_connection(config) as (conn, url):
        try:
            station = station_of_certificate(conn, number)
        except UserInputError as exc:  # not the lab's number (or a legacy one)
            return verify_certificate(pdf, keys, None, f"store: {exc}")
        return verify_certificate(pdf, keys, LabBook(conn, station, url, "verify"))


def cmd_verify(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    keys = lab_keys(args, config, "verify needs the lab's ca.cert.pem and ca.crl.pem")
    data = read_pdf(args.pdf)  # bad input before any store is opened
    path = Path(config.store.path)
    if lab_configured(config):
        result = _verify_in_lab(args.pdf, data, keys, config)
    elif not path.exists():
        result = verify_certificate(args.pdf, keys, None)
    else:
        with Store.open_reader(path) as store:
            for note in store.notes:
                print(f"magbench: note: {note}", file=sys.stderr)
            result = verify_certificate(args.pdf, keys, store)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, ensure_ascii=False))
    else:
        for state, text in result.checks:
            print(f"{state:7} {text}")
        print(result.summary())
    return result.exit_code


def _where(store: Any) -> str:
    """The store as the messages name it: the journal's path, or the lab store."""
    return str(getattr(store, "path", None) or "the lab store")
