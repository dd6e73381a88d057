"""``magbench certificate issue | approve | amend | withdraw``: a certificate's life.

``issue`` renders the certificate of an as-left verification as a draft (DRAFT on every
page): the PDF with its DCC and integrity record attached, the DCC beside it, the
coefficient files for the firmware and the uncertainty budget, all kept in the store under
the number.  ``approve`` re-renders it with the approval block filled and signs the PDF
(PAdES) with a registered approver's key; ``amend`` issues a new number that replaces it;
``withdraw`` records that it is no longer valid.  Each is a record in the store.
``certificate verify`` is in ``certificate_verify``.

The renderers and the signer (ReportLab, pyhanko, the DCC schema) load when a certificate is
rendered or signed, not when the command line is built.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
from pathlib import Path
from typing import Any

from bench.app.arguments import Subparsers, date, lazy
from bench.app.key_commands import KEY_ENV, lab_keys, lab_trust, read_passphrase
from bench.app.lab_certificates import bench_book, lab_configured, office_book
from bench.certification.builder import build_certificate, certificate_runs, run_integrity, today
from bench.certification.model import (
    CERTIFICATE_SCHEMA_VERSION,
    Approval,
    Certificate,
    Integrity,
)
from bench.config import BenchConfig, load_config
from bench.errors import UserInputError
from bench.integrity.chain import Trust
from bench.integrity.keys import Approver, KeyStore
from bench.store import CertificateNumberTaken, Store, StoredCertificate

NUMBER_ATTEMPTS = 5  # another process may take the number between reading and recording
APPROVED = "approved/"  # the store's name prefix of the approved (signed) files


def add_parsers(sub: Subparsers) -> None:
    """``magbench certificate issue | approve | amend | withdraw | verify`` (``verify``'s
    module, with pypdf, loads when it runs)."""
    cert = sub.add_parser("certificate", help="calibration certificates")
    actions = cert.add_subparsers(dest="certificate_command", required=True, metavar="ACTION")
    issue_p = actions.add_parser("issue", help="issue the certificate of an as-left "
                                               "verification (PDF with its DCC, coefficients)")
    issue_p.add_argument("run", metavar="RUN", help="the as-left verification run (id or uid)")
    issue_p.add_argument("--customer", required=True, metavar="TEXT",
                         help="the customer's name and address")
    issue_p.add_argument("--received", required=True, type=date, metavar="YYYY-MM-DD",
                         help="the date the item was received")
    issue_p.add_argument("--as-found", metavar="RUN",
                         help="the as-found verification (default: the sub's latest one "
                              "before the as-left run that did not apply its calibration)")
    _out_option(issue_p)
    _config_option(issue_p)
    issue_p.set_defaults(func=cmd_issue)

    approve_p = actions.add_parser("approve", help="approve a certificate: sign its PDF with "
                                                   "a registered approver's key")
    approve_p.add_argument("number", metavar="NUMBER", help="the certificate number")
    approve_p.add_argument("--approver", required=True, metavar="NAME",
                           help="a registered approver (`magbench approvers list`)")
    approve_p.add_argument("--passphrase-file", type=Path, metavar="FILE",
                           help="the approver key's passphrase (or "
                                "MAGBENCH_KEY_PASSPHRASE; default: a prompt)")
    approve_p.add_argument("--keys", type=Path, metavar="DIR",
                           help="the keys folder (default: keys/ beside the store)")
    approve_p.add_argument("--timestamp-url", metavar="URL",
                           help="an RFC 3161 time-stamping authority: PAdES B-T instead of "
                                "B-B (docs/integrity.md)")
    approve_p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                           help="folder for the signed PDF and its DCC (default: the current "
                                "folder; a draft there of the same name is replaced)")
    _config_option(approve_p)
    approve_p.set_defaults(func=cmd_approve)

    amend_p = actions.add_parser("amend", help="issue a new certificate that replaces one")
    amend_p.add_argument("number", metavar="NUMBER", help="the certificate it replaces")
    amend_p.add_argument("--reason", required=True, metavar="TEXT", help="why, as printed")
    amend_p.add_argument("--customer", metavar="TEXT", help="a corrected customer")
    amend_p.add_argument("--received", type=date, metavar="YYYY-MM-DD",
                         help="a corrected date of receipt")
    _out_option(amend_p)
    _config_option(amend_p)
    amend_p.set_defaults(func=cmd_amend)

    withdraw_p = actions.add_parser("withdraw", help="record that a certificate is withdrawn")
    withdraw_p.add_argument("number", metavar="NUMBER")
    withdraw_p.add_argument("--reason", required=True, metavar="TEXT", help="why, as recorded")
    _config_option(withdraw_p)
    withdraw_p.set_defaults(func=cmd_withdraw)

    verify_p = actions.add_parser("verify", help="check a certificate PDF: signature, DCC, "
                                                 "the runs' seals, not withdrawn")
    verify_p.add_argument("pdf", type=Path, metavar="FILE.pdf")
    verify_p.add_argument("--config", type=Path, metavar="FILE",
                          help="bench configuration: the store to check the runs against")
    verify_p.add_argument("--keys", type=Path, metavar="DIR",
                          help="the keys folder with the lab CA's certificate and CRL "
                               "(default: keys/ beside the store)")
    verify_p.add_argument("--json", action="store_true", help="print the checks as JSON")
    verify_p.set_defaults(func=lazy("certificate_verify", "cmd_verify"))


def _out_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                        help="folder for the files (default: the current folder)")


def _config_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE", help="bench configuration")


def integrity_name(number: str) -> str:
    return f"{number}.integrity.json"


def certificate_files(cert: Certificate, integrity_runs: Any) -> tuple[bytes, bytes]:
    """The PDF (the DCC and the integrity record attached) and the DCC."""
    from reports.certificate_pdf import certificate_pdf
    from reports.dcc import dcc_xml

    n = cert.number
    dcc = dcc_xml(cert, country_code=cert.laboratory.country_code)
    integrity = Integrity(tuple(integrity_runs), f"{n}.dcc.xml",
                          hashlib.sha256(dcc).hexdigest())
    record = (json.dumps(integrity.to_dict(n), indent=2) + "\n").encode()
    pdf = certificate_pdf(cert, {f"{n}.dcc.xml": dcc, integrity_name(n): record}, integrity)
    return pdf, dcc


def render(cert: Certificate, budget_doc: dict, integrity_runs: Any = ()) -> dict[str, bytes]:
    """Every file of the certificate, by name."""
    from reports.coefficients import coefficients_csv, coefficients_json

    n = cert.number
    pdf, dcc = certificate_files(cert, integrity_runs)
    return {
        f"{n}.pdf": pdf,
        f"{n}.dcc.xml": dcc,
        f"{n}.coefficients.json": coefficients_json(cert),
        f"{n}.coefficients.csv": coefficients_csv(cert),
        f"{n}.uncertainty.json": (json.dumps({"certificate": n, **budget_doc}, indent=2,
                                             allow_nan=False) + "\n").encode(),
    }


def issue(store: Store, config: BenchConfig, run: str, *, customer: str,
          received: dt.date, as_found: str | None, out: Path,
          issued: str | None = None, trust: Trust | None = None
          ) -> tuple[Certificate, dict[str, Path]]:
    """Build, render, record and write one certificate (a draft); returns it and its
    files.  ``trust`` checks the runs' seals for the record the PDF prints."""
    if not customer.strip():
        raise UserInputError("--customer: give the customer's name and address")
    _check_out(out)
    issued = issued or store_today(store)
    prefix = config.laboratory.certificate_prefix
    number = store.next_certificate_number(prefix, int(issued[:4]))
    cert, budget = build_certificate(store, config, run, number=number, customer=customer,
                                     received=received, as_found=as_found, issued=issued)
    return _record(store, cert, budget.to_dict(), out, run_integrity(store, cert, trust)[0])


def amend(store: Store, number: str, *, reason: str, out: Path,
          customer: str | None = None, received: dt.date | None = None,
          issued: str | None = None, trust: Trust | None = None
          ) -> tuple[Certificate, dict[str, Path]]:
    """A new certificate (a new number, a draft) that replaces ``number``, from the content
    it was issued with; ``customer`` and ``received`` correct those two items."""
    reason = _reason(reason)
    old = store.certificate(number)
    _refuse_unless(old, ("draft", "approved"), "amended")
    _check_out(out)
    issued = issued or store_today(store)
    cert = Certificate.from_dict(old.document)
    prefix = old.number.rsplit("-", 2)[0]  # the amendment keeps the original's series
    cert = dataclasses.replace(
        cert, number=store.next_certificate_number(prefix, int(issued[:4])), issued=issued,
        schema_version=CERTIFICATE_SCHEMA_VERSION,  # written in today's form
        approval=Approval(), replaces=old.number, amendment=reason,
        customer=customer.strip() if customer and customer.strip() else cert.customer,
        received=received.isoformat() if received else cert.received)
    budget = json.loads(store.certificate_file(number, f"{number}.uncertainty.json"))
    budget.pop("certificate", None)
    return _record(store, cert, budget, out, run_integrity(store, cert, trust)[0],
                   replaces=old.number, reason=reason)


def withdraw(store: Store, number: str, *, reason: str) -> StoredCertificate:
    """Record that the certificate is withdrawn (no longer valid); it stays in the store."""
    reason = _reason(reason)
    cert = store.certificate(number)
    _refuse_unless(cert, ("draft", "approved", "replaced"), "withdrawn")
    return store.add_certificate_action(number, "withdraw", reason)


def approve(store: Store, keys: KeyStore, number: str, approver: str, *, out: Path,
            passphrase: Any, now: dt.datetime | None = None,
            timestamp_url: str | None = None) -> tuple[Certificate, dict[str, Path]]:
    """Sign the certificate as ``approver``; refused (UserInputError) unless they are a
    current approver, operated none of its runs, and every run is sealed and trusted.
    ``passphrase()`` is asked only once everything else has been checked."""
    from reports.pdf_signature import sign_pdf

    stored = store.certificate(number)
    _refuse_unless(stored, ("draft",), "approved")
    cert = Certificate.from_dict(stored.document)
    person = _registered(keys, approver)
    for role, uid in certificate_runs(cert):
        operator = store.get_run(uid).operator
        if _same_person(operator, person.name):
            raise UserInputError(f"{person.name} is the operator of the {role} run {uid}: "
                                 "the person who made the measurement cannot approve it; "
                                 "ask another approver")
    runs, problems = run_integrity(store, cert, keys.trust_at)
    if problems:
        raise UserInputError(f"certificate {number} cannot be approved: {problems[0]}"
                             + (f" (and {len(problems) - 1} more)" if len(problems) > 1
                                else "") + "; only sealed runs can be approved")
    _check_out(out)
    signer = keys.approver_signer(person.name, passphrase())
    at = (now or store_now(store)).replace(microsecond=0)
    approved = dataclasses.replace(cert, approval=Approval(person.name, person.role,
                                                           at.isoformat()))
    pdf, dcc = certificate_files(approved, runs)
    try:
        signed = sign_pdf(pdf, signer, keys.ca_certificate(),
                          reason=f"Approval of calibration certificate {number}",
                          location=cert.laboratory.site or cert.laboratory.name,
                          timestamp_url=timestamp_url)
    except Exception as exc:  # a TSA not reachable or refusing: nothing is written
        if timestamp_url is None:
            raise
        raise UserInputError(f"--timestamp-url {timestamp_url}: no timestamp ({exc}); "
                             "approve without it for PAdES B-B") from None
    files = {f"{number}.pdf": signed, f"{number}.dcc.xml": dcc}
    parts = _write_parts(out, files)
    try:
        store.add_certificate_action(
            number, "approve", None,
            {"approver": person.name, "role": person.role, "serial": f"{person.serial:x}",
             "approved_at": at.isoformat(), "document": approved.to_dict(),
             "pdf_sha256": hashlib.sha256(signed).hexdigest(),
             "dcc_sha256": hashlib.sha256(dcc).hexdigest()},
            {APPROVED + name: data for name, data in files.items()}, actor=person.name)
    except BaseException:
        _remove(parts)
        raise
    return approved, {name: part.replace(out / name) for name, part in parts.items()}


# --- helpers -----------------------------------------------------------------------------
def store_today(store: Any) -> str:
    """The issue date: the lab server's date where the store is the lab's, else this PC's."""
    server_today = getattr(store, "server_today", None)
    return server_today() if server_today is not None else today()


def store_now(store: Any) -> dt.datetime:
    """The approval time: the lab server's clock where the store is the lab's."""
    server_now = getattr(store, "server_now", None)
    return server_now() if server_now is not None else dt.datetime.now(dt.UTC)


def _record(store: Store, cert: Certificate, budget_doc: dict, out: Path, runs: Any, *,
            replaces: str | None = None, reason: str | None = None
            ) -> tuple[Certificate, dict[str, Path]]:
    """Render, record and write under the next free number: read, rendered and recorded
    under the store's numbering (the lab's lock per series), retried if taken meanwhile."""
    prefix, year = cert.number.rsplit("-", 2)[0], int(cert.issued[:4])
    with store.numbering(prefix, year):
        for _ in range(NUMBER_ATTEMPTS):
            cert = dataclasses.replace(cert,
                                       number=store.next_certificate_number(prefix, year))
            files = render(cert, budget_doc, runs)
            taken = [out / name for name in files if (out / name).exists()]
            if taken:
                raise UserInputError(f"{taken[0]} exists; choose another --out folder")
            parts = _write_parts(out, files)
            try:
                store.add_certificate(cert.number, cert.as_left.run, cert.to_dict(), files,
                                      replaces=replaces, reason=reason)
            except CertificateNumberTaken:
                _remove(parts)
                continue
            except BaseException:
                _remove(parts)
                raise
            return cert, {name: part.replace(out / name) for name, part in parts.items()}
    raise UserInputError("could not get a certificate number: other processes keep taking "
                         "them; try again")


def _registered(keys: KeyStore, name: str) -> Approver:
    current = [a for a in keys.approvers() if not a.revoked]
    for a in current:
        if _same_person(a.name, name):
            return a
    known = ", ".join(a.name for a in current) or "none yet"
    raise UserInputError(f"{name!r} is not a registered approver (registered: {known}); "
                         "the lab registers approvers with `magbench approvers add`")


def _same_person(a: str, b: str) -> bool:
    return " ".join(a.split()).casefold() == " ".join(b.split()).casefold()


def _refuse_unless(cert: StoredCertificate, states: tuple[str, ...], doing: str) -> None:
    if cert.state in states:
        return
    why = {"approved": f"it was approved by {_actor(cert, 'approve')}",
           "withdrawn": f"it was withdrawn ({_reason_of(cert, 'withdraw')})",
           "replaced": f"it was replaced by {replaced_by(cert)}",
           "draft": "it is a draft (not approved)"}[cert.state]
    raise UserInputError(f"certificate {cert.number} cannot be {doing}: {why}")


def replaced_by(cert: StoredCertificate) -> str | None:
    """The number of the amendment that replaced ``cert``, if any."""
    amended = cert.action("amend")
    return None if amended is None else (amended.data or {}).get("replaced_by")


def _actor(cert: StoredCertificate, action: str) -> str:
    a = cert.action(action)
    return "?" if a is None else f"{a.actor} at {a.t[:16]}"


def _reason_of(cert: StoredCertificate, action: str) -> str:
    a = cert.action(action)
    return "?" if a is None else f"{a.t[:10]}: {a.reason}"


def _reason(text: str) -> str:
    if not text.strip():
        raise UserInputError("--reason: say why (it is printed on the record)")
    return " ".join(text.split())


def _check_out(out: Path) -> None:
    if not out.is_dir():
        raise UserInputError(f"--out {out}: no such folder; create it or choose another")


def _write_parts(out: Path, files: dict[str, bytes]) -> dict[str, Path]:
    """Each file under a temporary name first: no half-written certificate is left."""
    parts: dict[str, Path] = {}
    try:
        for name, data in files.items():
            part = out / f".{name}.part"
            part.write_bytes(data)
            parts[name] = part
    except OSError as exc:
        _remove(parts)
        raise UserInputError(f"--out {out}: cannot write ({exc.strerror or exc}); free space "
                             "or choose another folder") from None
    return parts


def _remove(parts: dict[str, Path]) -> None:
    for part in parts.values():
        part.unlink(missing_ok=True)


# --- the commands ------------------------------------------------------------------------
def _issuing_store(config: BenchConfig, run: str) -> contextlib.AbstractContextManager[Any]:
    """The lab store (this bench synced first) where there is one, else the bench's."""
    if lab_configured(config):
        return bench_book(config, run)
    return Store.open(config.store.path)


def certificate_store(config: BenchConfig, number: str
                      ) -> contextlib.AbstractContextManager[Any]:
    """The store that holds certificate ``number``: the lab's where there is one (from any
    PC: the office's too), else the bench's."""
    if lab_configured(config):
        return office_book(config, number)
    return Store.open(config.store.path)


def _verdict_text(cert: Certificate) -> str:
    return {"pass": "conforms", "fail": "does NOT conform",
            "undecided": "conformity undecided"}[cert.as_left.verdict]


def _print_files(paths: dict[str, Path]) -> None:
    for path in paths.values():
        print(f"  {path}")


def cmd_issue(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    with _issuing_store(config, args.run) as store:
        cert, paths = issue(store, config, args.run, customer=args.customer,
                            received=args.received, as_found=args.as_found, out=args.out,
                            trust=lab_trust(args, config))
    print(f"certificate {cert.number} for sub {cert.item.serial} ({_verdict_text(cert)}); "
          "a DRAFT, not valid until approved (`magbench certificate approve`)")
    _print_files(paths)
    if cert.recommendation:
        print(f"recommendation: {cert.recommendation}")
    return 0


def cmd_approve(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    keys = lab_keys(args, config, "approvers need the lab's keys (`magbench keys init`)")
    with certificate_store(config, args.number) as store:
        cert, paths = approve(
            store, keys, args.number, args.approver, out=args.out,
            passphrase=lambda: read_passphrase(args.passphrase_file, KEY_ENV,
                                               f"Passphrase of {args.approver}'s key: "),
            timestamp_url=args.timestamp_url)
    level = "B-T" if args.timestamp_url else "B-B"
    print(f"certificate {cert.number} approved by {cert.approval.name} "
          f"({cert.approval.role}) at {cert.approval.approved_at}; signed (PAdES {level})")
    _print_files(paths)
    return 0


def cmd_amend(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    with certificate_store(config, args.number) as store:
        cert, paths = amend(store, args.number, reason=args.reason, out=args.out,
                            customer=args.customer, received=args.received,
                            trust=lab_trust(args, config))
    print(f"certificate {cert.number} replaces {args.number} ({cert.amendment}); a DRAFT, "
          f"not valid until approved; {args.number} is no longer valid")
    _print_files(paths)
    return 0


def cmd_withdraw(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    with certificate_store(config, args.number) as store:
        cert = withdraw(store, args.number, reason=args.reason)
    print(f"certificate {cert.number} withdrawn: {_reason_of(cert, 'withdraw')}; tell the "
          "customer, and verify will report it withdrawn")
    return 0
