"""The lab's keys: its own certificate authority, the bench's key and the approvers' keys.

A ``KeyStore`` is a folder (by default ``keys/`` beside the run store) of PEM files; see
``docs/keys.md`` for the layout, for a lab that uses its real CA instead, and for revoking
and rotating.  Private keys are PKCS#8, encrypted with a passphrase, mode 0600 (created so,
never widened afterwards); the folder is 0700.  Certificates and the CRL are public.

Every key is EC P-256 (what PAdES signatures in every PDF reader accept).  A mistake the
user can fix (a wrong passphrase, a taken name) is a ``UserInputError`` and writes nothing.
"""

from __future__ import annotations

import datetime as dt
import os
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bench.errors import UserInputError

# Extended key usages of an approver's certificate: S/MIME, Microsoft's document signing
# (Adobe Acrobat's list of PDF signing usages) and RFC 9336 document signing.
MS_DOCUMENT_SIGNING = x509.ObjectIdentifier("1.3.6.1.4.1.311.10.3.12")
DOCUMENT_SIGNING = x509.ObjectIdentifier("1.3.6.1.5.5.7.3.36")
APPROVER_EKU = (ExtendedKeyUsageOID.EMAIL_PROTECTION, MS_DOCUMENT_SIGNING, DOCUMENT_SIGNING)

CA_DAYS = 10 * 365
BENCH_DAYS = 3 * 365
APPROVER_DAYS = 2 * 365
CRL_DAYS = 365  # the CRL is re-signed on every revocation; verifiers want a next update
MAX_NAME = 64  # X.520 upper bound of a common name and of a title

REVOCATION_REASONS = {
    "left": x509.ReasonFlags.cessation_of_operation,  # the approver left the lab
    "superseded": x509.ReasonFlags.superseded,  # the key was rotated
    "key-compromise": x509.ReasonFlags.key_compromise,  # the key (or passphrase) leaked
    "role-changed": x509.ReasonFlags.affiliation_changed,
}

_FORBIDDEN = set('/\\:*?"<>|')  # path separators and what Windows refuses in a file name


@dataclass(frozen=True)
class InitResult:
    created_ca: bool
    created_bench: bool
    ca_cert: Path
    bench_cert: Path

    def lines(self) -> list[str]:
        ca = "created the lab CA" if self.created_ca else "kept the existing lab CA"
        bench = ("created the bench key" if self.created_bench
                 else "kept the existing bench key")
        return [f"{ca}: {self.ca_cert}", f"{bench}: {self.bench_cert}"]


@dataclass(frozen=True)
class KeySigner:
    """A private key loaded (its passphrase given) with its certificate: seals runs
    (``bench.integrity.chain.Sealer``) and signs PDFs."""

    name: str  # the certificate's CN
    certificate: x509.Certificate
    key: ec.EllipticCurvePrivateKey

    @property
    def certificate_pem(self) -> str:
        return _cert_pem(self.certificate).decode()

    def sign(self, message: bytes) -> bytes:
        return self.key.sign(message, ec.ECDSA(hashes.SHA256()))


@dataclass(frozen=True)
class Approver:
    name: str
    role: str
    serial: int
    not_after: dt.datetime
    revoked: bool
    cert: Path

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "role": self.role, "serial": f"{self.serial:x}",
                "not_after": self.not_after.isoformat(), "revoked": self.revoked,
                "cert": str(self.cert)}


def validate_name(text: str, what: str) -> str:
    """A person's name or role: non-empty, printable, no path separators, at most 64."""
    name = text.strip()
    if not name:
        raise UserInputError(f"{what}: must not be empty")
    if len(name) > MAX_NAME:
        raise UserInputError(f"{what} {name!r}: at most {MAX_NAME} characters")
    if not name.isprintable() or _FORBIDDEN & set(name) or name.startswith("."):
        raise UserInputError(f"{what} {name!r}: use printable characters, no "
                             "/ \\ : * ? \" < > | and no leading dot")
    return name


def _check_passphrase(passphrase: str, what: str) -> bytes:
    if not passphrase:
        raise UserInputError(f"{what}: the passphrase must not be empty")
    return passphrase.encode("utf-8")


def load_private_key(path: Path, passphrase: str, what: str) -> ec.EllipticCurvePrivateKey:
    """An encrypted private key; a wrong passphrase is a UserInputError naming ``what``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserInputError(f"{what}: no key at {path}") from None
    except OSError as exc:
        raise UserInputError(f"{what}: cannot read {path} ({exc.strerror or exc})") from None
    try:
        key = serialization.load_pem_private_key(data, _check_passphrase(passphrase, what))
    except (ValueError, TypeError):
        raise UserInputError(f"{what}: wrong passphrase (or {path} is not an encrypted "
                             "private key)") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise UserInputError(f"{what}: {path} is not an EC key")
    return key


def _load_cert(path: Path, what: str) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise UserInputError(f"{what}: no certificate at {path}") from None
    except ValueError:
        raise UserInputError(f"{what}: {path} is not a PEM certificate") from None


def _revocation_reason(entry: x509.RevokedCertificate) -> x509.ReasonFlags | None:
    try:
        return entry.extensions.get_extension_for_class(x509.CRLReason).value.reason
    except x509.ExtensionNotFound:
        return None


def _attr(name: x509.Name, oid: x509.ObjectIdentifier) -> str:
    values = name.get_attributes_for_oid(oid)
    return str(values[0].value) if values else ""


def _now(now: dt.datetime | None) -> dt.datetime:
    return (now or dt.datetime.now(dt.UTC)).replace(microsecond=0)


def _key_pem(key: ec.EllipticCurvePrivateKey, passphrase: bytes) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.BestAvailableEncryption(passphrase))


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


class KeyStore:
    """The keys folder.  Nothing is read or created until a method is called."""

    def __init__(self, folder: Path | str):
        self.folder = Path(folder)
        self.ca_key = self.folder / "ca.key.pem"
        self.ca_cert = self.folder / "ca.cert.pem"
        self.crl_path = self.folder / "ca.crl.pem"
        self.bench_key = self.folder / "bench.key.pem"
        self.bench_cert = self.folder / "bench.cert.pem"
        self.approvers_dir = self.folder / "approvers"
        self.revoked_dir = self.approvers_dir / "revoked"

    # -- state ---------------------------------------------------------------------------

    @property
    def has_ca(self) -> bool:
        return self.ca_cert.exists()

    @property
    def has_bench(self) -> bool:
        return self.bench_cert.exists() and self.bench_key.exists()

    def ca_certificate(self) -> x509.Certificate:
        if not self.has_ca:
            raise UserInputError(f"no lab CA in {self.folder}: run `magbench keys init` first")
        return _load_cert(self.ca_cert, "the lab CA")

    def approver_cert_path(self, name: str) -> Path:
        return self.approvers_dir / f"{validate_name(name, 'approver name')}.cert.pem"

    def approver_key_path(self, name: str) -> Path:
        return self.approvers_dir / f"{validate_name(name, 'approver name')}.key.pem"

    # -- creating ------------------------------------------------------------------------

    def init_lab(self, ca_passphrase: str, lab_name: str, bench_name: str,
                 bench_passphrase: str | None = None, *,
                 now: dt.datetime | None = None) -> InitResult:
        """Create the lab CA (first use only) and the bench's key and certificate (when
        missing).  ``bench_passphrase`` protects the bench key; None: ``ca_passphrase``."""
        lab = validate_name(lab_name, "laboratory name")
        bench = validate_name(bench_name, "bench name")
        ca_pw = _check_passphrase(ca_passphrase, "the lab CA")
        bench_pw = _check_passphrase(bench_passphrase if bench_passphrase is not None
                                     else ca_passphrase, "the bench key")
        at = _now(now)
        created_ca = not self.has_ca
        if created_ca:
            if self.ca_key.exists():
                raise UserInputError(f"{self.ca_key} exists without {self.ca_cert}: restore "
                                     "the certificate or move the key away")
            ca_key = ec.generate_private_key(ec.SECP256R1())
            ca_cert = self._self_signed_ca(ca_key, lab, at)
        else:
            ca_cert = self.ca_certificate()
            ca_key = None
        created_bench = not self.has_bench
        if not created_bench:
            return InitResult(False, False, self.ca_cert, self.bench_cert)
        if ca_key is None:
            ca_key = self._ca_signing_key(ca_passphrase, ca_cert)
        bench_key = ec.generate_private_key(ec.SECP256R1())
        bench_cert = self._issue(
            ca_key, ca_cert, bench_key.public_key(),
            x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, bench),
                       x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, "bench"),
                       x509.NameAttribute(NameOID.ORGANIZATION_NAME,
                                          _attr(ca_cert.subject, NameOID.ORGANIZATION_NAME)
                                          or lab)]),
            at, BENCH_DAYS, eku=())
        files: dict[Path, tuple[bytes, int]] = {}
        if created_ca:
            files[self.ca_key] = (_key_pem(ca_key, ca_pw), 0o600)
            files[self.ca_cert] = (_cert_pem(ca_cert), 0o644)
            files[self.crl_path] = (self._crl_pem(ca_key, ca_cert, [], at, 1), 0o644)
        for path in (self.bench_key, self.bench_cert):  # a half pair left over: replace it
            if path.exists():
                path.unlink()
        files[self.bench_key] = (_key_pem(bench_key, bench_pw), 0o600)
        files[self.bench_cert] = (_cert_pem(bench_cert), 0o644)
        self._make_folders()
        self._publish(files)
        return InitResult(created_ca, True, self.ca_cert, self.bench_cert)

    def add_approver(self, name: str, role: str, ca_passphrase: str,
                     approver_passphrase: str, *,
                     now: dt.datetime | None = None) -> Approver:
        """Issue an approver's key and certificate, signed by the lab CA."""
        name = validate_name(name, "approver name")
        role = validate_name(role, "role")
        approver_pw = _check_passphrase(approver_passphrase, f"approver {name}'s key")
        ca_cert = self.ca_certificate()
        taken = {a.name.casefold() for a in self.approvers() if not a.revoked}
        if name.casefold() in taken or self.approver_cert_path(name).exists():
            raise UserInputError(f"approver {name!r} exists; revoke them first to issue a "
                                 "new key, or choose another name")
        ca_key = self._ca_signing_key(ca_passphrase, ca_cert)
        at = _now(now)
        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([
            x509.NameAttribute(NameOID.COMMON_NAME, name),
            x509.NameAttribute(NameOID.TITLE, role),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME,
                               _attr(ca_cert.subject, NameOID.ORGANIZATION_NAME) or "lab"),
        ])
        cert = self._issue(ca_key, ca_cert, key.public_key(), subject, at, APPROVER_DAYS,
                           eku=APPROVER_EKU)
        self._make_folders()
        self._publish({self.approver_key_path(name): (_key_pem(key, approver_pw), 0o600),
                       self.approver_cert_path(name): (_cert_pem(cert), 0o644)})
        return self._approver(self.approver_cert_path(name), cert, revoked=set())

    def revoke(self, name: str, ca_passphrase: str, reason: str = "left", *,
               now: dt.datetime | None = None) -> Approver:
        """Put the approver's certificate on the CA's CRL, move the certificate to
        ``approvers/revoked/`` (to verify what they signed before) and delete the key."""
        name = validate_name(name, "approver name")
        if reason not in REVOCATION_REASONS:
            raise UserInputError(f"reason {reason!r}: one of {', '.join(REVOCATION_REASONS)}")
        cert_path = self._current_cert_path(name)
        cert = _load_cert(cert_path, f"approver {name}")
        ca_cert = self.ca_certificate()
        ca_key = self._ca_signing_key(ca_passphrase, ca_cert)
        self._add_to_crl(ca_key, ca_cert, cert.serial_number, reason, _now(now))
        self.revoked_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        moved = self.revoked_dir / f"{cert_path.name[:-len('.cert.pem')]}." \
                                   f"{cert.serial_number:x}.cert.pem"
        cert_path.replace(moved)
        key_path = cert_path.with_name(cert_path.name.replace(".cert.pem", ".key.pem"))
        key_path.unlink(missing_ok=True)
        return self._approver(moved, cert, revoked={cert.serial_number})

    def rotate_bench(self, ca_passphrase: str, bench_passphrase: str,
                     reason: str = "superseded", *,
                     now: dt.datetime | None = None) -> Path:
        """A new bench key and certificate; the old certificate goes on the CRL and to
        ``retired/`` (to verify what it sealed before), the old key is deleted."""
        if reason not in REVOCATION_REASONS:
            raise UserInputError(f"reason {reason!r}: one of {', '.join(REVOCATION_REASONS)}")
        _check_passphrase(bench_passphrase, "the bench key")
        old = _load_cert(self.bench_cert, "the bench")
        ca_cert = self.ca_certificate()
        ca_key = self._ca_signing_key(ca_passphrase, ca_cert)
        at = _now(now)
        self._add_to_crl(ca_key, ca_cert, old.serial_number, reason, at)
        retired = self.folder / "retired"
        retired.mkdir(mode=0o700, exist_ok=True)
        kept = retired / f"bench.{old.serial_number:x}.cert.pem"
        self.bench_cert.replace(kept)
        self.bench_key.unlink(missing_ok=True)
        bench = _attr(old.subject, NameOID.COMMON_NAME) or "bench"
        self.init_lab(ca_passphrase, _attr(ca_cert.subject, NameOID.ORGANIZATION_NAME)
                      or "lab", bench, bench_passphrase, now=at)
        return kept

    # -- reading -------------------------------------------------------------------------

    def approvers(self) -> list[Approver]:
        """Every approver with a certificate here, current and revoked, by name."""
        revoked = {e.serial_number for e in self.crl() or ()}
        found: list[Approver] = []
        for folder in (self.approvers_dir, self.revoked_dir):
            for path in sorted(folder.glob("*.cert.pem")) if folder.is_dir() else ():
                found.append(self._approver(path, _load_cert(path, "approver"), revoked))
        return sorted(found, key=lambda a: (a.name.casefold(), a.revoked, a.serial))

    def crl(self) -> x509.CertificateRevocationList | None:
        """The CA's CRL, its signature checked; None where there is none yet."""
        if not self.crl_path.exists():
            return None
        try:
            crl = x509.load_pem_x509_crl(self.crl_path.read_bytes())
        except ValueError:
            raise UserInputError(f"{self.crl_path}: not a PEM CRL") from None
        ca = self.ca_certificate()
        if crl.issuer != ca.subject or not crl.is_signature_valid(ca.public_key()):
            raise UserInputError(f"{self.crl_path}: not signed by the lab CA in "
                                 f"{self.ca_cert}; restore the CA's own CRL")
        return crl

    def verify(self, cert: x509.Certificate) -> None:
        """Raise UserInputError unless ``cert`` was issued by the lab CA and is not revoked."""
        ca = self.ca_certificate()
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise UserInputError("the certificate was not issued by the lab CA") from None
        crl = self.crl()
        if crl is not None and crl.get_revoked_certificate_by_serial_number(
                cert.serial_number) is not None:
            raise UserInputError(f"certificate {cert.serial_number:x} is revoked")

    def trust_at(self, cert: x509.Certificate, at: str | dt.datetime) -> str | None:
        """None when the lab CA issued ``cert``, it was valid at ``at`` and not revoked by
        then (nor ever for a compromised key); else what is wrong, in a few words."""
        when = dt.datetime.fromisoformat(at) if isinstance(at, str) else at
        when = when if when.tzinfo else when.replace(tzinfo=dt.UTC)
        try:
            cert.verify_directly_issued_by(self.ca_certificate())
        except (ValueError, TypeError, InvalidSignature):
            return f"not issued by the lab CA in {self.ca_cert}"
        if not cert.not_valid_before_utc <= when <= cert.not_valid_after_utc:
            return (f"not valid at {when.isoformat()} (valid {cert.not_valid_before_utc:%Y-%m-%d}"
                    f" to {cert.not_valid_after_utc:%Y-%m-%d})")
        crl = self.crl()
        entry = None if crl is None else \
            crl.get_revoked_certificate_by_serial_number(cert.serial_number)
        if entry is not None:
            reason = _revocation_reason(entry)
            if entry.revocation_date_utc <= when or reason == x509.ReasonFlags.key_compromise:
                return (f"revoked on {entry.revocation_date_utc:%Y-%m-%d %H:%M} UTC"
                        + (f" ({reason.name})" if reason else ""))
        return None

    def bench_signer(self, passphrase: str) -> KeySigner:
        """The bench key, to seal runs with; a wrong passphrase is a UserInputError."""
        cert = _load_cert(self.bench_cert, "the bench key")
        key = load_private_key(self.bench_key, passphrase, "the bench key")
        return KeySigner(_attr(cert.subject, NameOID.COMMON_NAME), cert, key)

    def approver_signer(self, name: str, passphrase: str) -> KeySigner:
        """A current (registered, not revoked) approver's key; refused otherwise."""
        path = self._current_cert_path(name)
        cert = _load_cert(path, f"approver {name!r}")
        key = load_private_key(path.with_name(path.name.replace(".cert.pem", ".key.pem")),
                               passphrase, f"approver {name!r}'s key")
        return KeySigner(_attr(cert.subject, NameOID.COMMON_NAME), cert, key)

    # -- internals -----------------------------------------------------------------------

    def _current_cert_path(self, name: str) -> Path:
        for a in self.approvers():
            if not a.revoked and a.name.casefold() == name.casefold():
                return a.cert
        raise UserInputError(f"no current approver {name!r}; see `magbench approvers list`")

    def _approver(self, path: Path, cert: x509.Certificate, revoked: set[int]) -> Approver:
        return Approver(name=_attr(cert.subject, NameOID.COMMON_NAME),
                        role=_attr(cert.subject, NameOID.TITLE),
                        serial=cert.serial_number, not_after=cert.not_valid_after_utc,
                        revoked=cert.serial_number in revoked, cert=path)

    def _ca_signing_key(self, passphrase: str, ca_cert: x509.Certificate
                        ) -> ec.EllipticCurvePrivateKey:
        if not self.ca_key.exists():
            raise UserInputError(f"the lab CA's private key is not in {self.folder} (a real "
                                 "CA keeps its own): have that CA issue the certificate from "
                                 "a CSR, or revoke it on its CRL; see docs/keys.md")
        key = load_private_key(self.ca_key, passphrase, "the lab CA")
        if key.public_key() != ca_cert.public_key():
            raise UserInputError(f"{self.ca_key} does not belong to {self.ca_cert}")
        return key

    @staticmethod
    def _self_signed_ca(key: ec.EllipticCurvePrivateKey, lab: str,
                        at: dt.datetime) -> x509.Certificate:
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{lab} CA"[:MAX_NAME]),
                          x509.NameAttribute(NameOID.ORGANIZATION_NAME, lab)])
        public = key.public_key()
        return (x509.CertificateBuilder()
                .subject_name(name).issuer_name(name).public_key(public)
                .serial_number(x509.random_serial_number())
                .not_valid_before(at).not_valid_after(at + dt.timedelta(days=CA_DAYS))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(
                    digital_signature=False, content_commitment=False, key_encipherment=False,
                    data_encipherment=False, key_agreement=False, key_cert_sign=True,
                    crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(public),
                               critical=False)
                .sign(key, hashes.SHA256()))

    @staticmethod
    def _issue(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
               public: ec.EllipticCurvePublicKey, subject: x509.Name, at: dt.datetime,
               days: int, eku: Iterable[x509.ObjectIdentifier]) -> x509.Certificate:
        # content_commitment (nonRepudiation) too: pyhanko's validator wants it by default
        builder = (x509.CertificateBuilder()
                   .subject_name(subject).issuer_name(ca_cert.subject).public_key(public)
                   .serial_number(x509.random_serial_number())
                   .not_valid_before(at)
                   .not_valid_after(min(at + dt.timedelta(days=days),
                                        ca_cert.not_valid_after_utc))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None),
                                  critical=True)
                   .add_extension(x509.KeyUsage(
                       digital_signature=True, content_commitment=True,
                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                       key_cert_sign=False, crl_sign=False, encipher_only=False,
                       decipher_only=False), critical=True)
                   .add_extension(x509.SubjectKeyIdentifier.from_public_key(public),
                                  critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                       ca_cert.public_key()), critical=False))
        eku = list(eku)
        if eku:
            builder = builder.add_extension(x509.ExtendedKeyUsage(eku), critical=False)
        return builder.sign(ca_key, hashes.SHA256())

    @staticmethod
    def _crl_pem(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
                 entries: list[x509.RevokedCertificate], at: dt.datetime, number: int) -> bytes:
        builder = (x509.CertificateRevocationListBuilder()
                   .issuer_name(ca_cert.subject).last_update(at)
                   .next_update(at + dt.timedelta(days=CRL_DAYS))
                   .add_extension(x509.CRLNumber(number), critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                       ca_cert.public_key()), critical=False))
        for entry in entries:
            builder = builder.add_revoked_certificate(entry)
        return builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)

    def _add_to_crl(self, ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
                    serial: int, reason: str, at: dt.datetime) -> None:
        crl = self.crl()
        entries = list(crl) if crl is not None else []
        if not any(e.serial_number == serial for e in entries):
            entries.append(
                x509.RevokedCertificateBuilder()
                .serial_number(serial).revocation_date(at)
                .add_extension(x509.CRLReason(REVOCATION_REASONS[reason]), critical=False)
                .build())
        self._replace(self.crl_path, self._crl_pem(ca_key, ca_cert, entries, at,
                                                   self._crl_number(crl) + 1))

    @staticmethod
    def _crl_number(crl: x509.CertificateRevocationList | None) -> int:
        if crl is None:
            return 0
        try:
            return crl.extensions.get_extension_for_class(x509.CRLNumber).value.crl_number
        except x509.ExtensionNotFound:
            return 0

    def _make_folders(self) -> None:
        for folder in (self.folder, self.approvers_dir):
            if not folder.is_dir():
                folder.mkdir(mode=0o700, parents=True)
            mode = stat.S_IMODE(folder.stat().st_mode)
            if mode & 0o077:
                folder.chmod(0o700)

    @staticmethod
    def _write_new(path: Path, data: bytes, mode: int) -> None:
        """Create ``path`` with ``mode`` from the start (no window with a wider mode)."""
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        try:
            os.fchmod(fd, mode)  # the umask only narrows; make it exactly ``mode``
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)

    def _publish(self, files: dict[Path, tuple[bytes, int]]) -> None:
        """Write every file under a temporary name, then link each into place without
        replacing anything; on any failure none of them is left."""
        parts: dict[Path, Path] = {}
        placed: list[Path] = []
        try:
            for path, (data, mode) in files.items():
                part = path.with_name(f".{path.name}.{os.getpid()}.part")
                part.unlink(missing_ok=True)
                parts[path] = part
                self._write_new(part, data, mode)
            for path, part in parts.items():
                try:
                    os.link(part, path)
                except FileExistsError:
                    raise UserInputError(f"{path} exists (another process?); nothing "
                                         "was written") from None
                placed.append(path)
        except BaseException:
            for path in placed:
                path.unlink(missing_ok=True)
            raise
        finally:
            for part in parts.values():
                part.unlink(missing_ok=True)

    def _replace(self, path: Path, data: bytes) -> None:
        part = path.with_name(f".{path.name}.{os.getpid()}.part")
        part.unlink(missing_ok=True)
        try:
            self._write_new(part, data, 0o644)
            part.replace(path)
        finally:
            part.unlink(missing_ok=True)
