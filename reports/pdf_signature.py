"""PAdES signatures of certificate PDFs (pyhanko): signing with an approver's key, and
checking a signature against the lab CA.

The signature is PAdES B-B (``ETSI.CAdES.detached``, SHA-256, the signing certificate in
the signed attributes) over the whole file.  B-T would add an RFC 3161 timestamp from a
time-stamping authority, which needs the network: ``sign_pdf(..., timestamp_url=URL)``
does it where one is reachable (``docs/integrity.md``).  Revocation is checked here, not by
pyhanko: an approver revoked *after* signing (they left) still verifies, one revoked before,
or for a compromised key, does not (``bench.integrity.keys.KeyStore.trust_at``).
"""

from __future__ import annotations

import datetime as dt
import io
import logging
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

from asn1crypto import keys as asn1_keys
from asn1crypto import x509 as asn1_x509
from cryptography import x509
from cryptography.hazmat.primitives import serialization

with warnings.catch_warnings():  # pyhanko imports DSA, which cryptography deprecates
    warnings.simplefilter("ignore")
    from pyhanko.pdf_utils.incremental_writer import IncrementalPdfFileWriter
    from pyhanko.pdf_utils.reader import PdfFileReader
    from pyhanko.sign import fields, signers
    from pyhanko.sign.timestamps import HTTPTimeStamper
    from pyhanko.sign.validation import validate_pdf_signature
    from pyhanko.sign.validation.status import SignatureCoverageLevel
    from pyhanko_certvalidator import ValidationContext
    from pyhanko_certvalidator.registry import SimpleCertificateStore

from bench.integrity.keys import KeySigner

# pyhanko logs a failed path validation with its traceback; the result says it in one line
logging.getLogger("pyhanko").addHandler(logging.NullHandler())
logging.getLogger("pyhanko").propagate = False

FIELD_NAME = "Approval"


def _asn1_cert(cert: x509.Certificate) -> asn1_x509.Certificate:
    return asn1_x509.Certificate.load(cert.public_bytes(serialization.Encoding.DER))


def sign_pdf(pdf: bytes, signer: KeySigner, ca: x509.Certificate, *, reason: str,
             location: str, timestamp_url: str | None = None) -> bytes:
    """``pdf`` signed by ``signer`` (PAdES B-B; B-T with ``timestamp_url``)."""
    key = asn1_keys.PrivateKeyInfo.load(signer.key.private_bytes(
        serialization.Encoding.DER, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    pdf_signer = signers.SimpleSigner(
        signing_cert=_asn1_cert(signer.certificate), signing_key=key,
        cert_registry=SimpleCertificateStore.from_certs([_asn1_cert(ca)]))
    meta = signers.PdfSignatureMetadata(
        field_name=FIELD_NAME, reason=reason, location=location, name=signer.name,
        subfilter=fields.SigSeedSubFilter.PADES, md_algorithm="sha256")
    stamper = HTTPTimeStamper(timestamp_url) if timestamp_url else None
    out = signers.sign_pdf(IncrementalPdfFileWriter(io.BytesIO(pdf)), meta,
                           signer=pdf_signer, timestamper=stamper)
    return out.getvalue()


@dataclass
class SignatureCheck:
    """What a PDF's approval signature says; ``problems`` empty means it verifies."""

    signed: bool = False
    signer: str | None = None
    signer_certificate: x509.Certificate | None = None
    signed_at: dt.datetime | None = None  # as the signer's clock said (B-B: no timestamp)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.signed and not self.problems


# ``trust(certificate, at)`` → None or what is wrong (``bench.integrity.keys.KeyStore.trust_at``)
Trust = Callable[[x509.Certificate, dt.datetime], str | None]


def check_pdf_signature(pdf: bytes, ca: x509.Certificate | None,
                        trust: Trust | None = None) -> SignatureCheck:
    """Check the approval signature of ``pdf``: intact, by a key the lab CA issued (``ca``;
    None: the signature alone is checked), not revoked at signing (``trust``), and covering
    the whole file (nothing appended after it)."""
    result = SignatureCheck()
    try:
        reader = PdfFileReader(io.BytesIO(pdf), strict=False)
        signatures = reader.embedded_signatures
    except Exception as exc:  # pyhanko raises many types for a damaged file
        result.problems.append(f"the file cannot be read as a PDF ({exc})")
        return result
    if not signatures:
        result.problems.append("it is not signed: a draft, not an approved certificate")
        return result
    result.signed = True
    if len(signatures) > 1:
        result.problems.append(f"it has {len(signatures)} signatures; an approved "
                               "certificate has one")
    sig = signatures[-1]
    context = ValidationContext(trust_roots=[_asn1_cert(ca)] if ca is not None else [],
                                allow_fetching=False, revocation_mode="soft-fail")
    try:
        status = validate_pdf_signature(sig, context)
    except Exception as exc:  # a damaged signature dictionary: any pyhanko error type
        result.problems.append(f"its signature cannot be checked ({type(exc).__name__}: "
                               f"{exc})")
        return result
    cert = x509.load_der_x509_certificate(status.signing_cert.dump())
    result.signer_certificate = cert
    result.signer = status.signing_cert.subject.native.get("common_name")
    result.signed_at = status.signer_reported_dt
    if not status.intact:
        result.problems.append("the file was changed after it was signed (its digest does "
                               "not match the signature)")
        return result  # whoever the signer claims to be, this is not what they signed
    if not status.valid:
        result.problems.append("the signature does not verify with the signer's key")
        return result
    if status.coverage != SignatureCoverageLevel.ENTIRE_FILE:
        result.problems.append("the signature does not cover the whole file: something was "
                               "added after signing")
    if ca is not None and not status.trusted:
        result.problems.append(f"the signer ({result.signer}) has no certificate from the "
                               f"lab CA ({ca.subject.rfc4514_string()})")
    elif ca is not None and trust is not None and result.signed_at is not None:
        untrusted = trust(cert, result.signed_at)
        if untrusted is not None:
            result.problems.append(f"the signer's certificate: {untrusted}")
    return result
