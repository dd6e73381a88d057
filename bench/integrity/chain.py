"""Tamper evidence for runs: a digest chain over a run's records, sealed by the bench key.

Every transaction that writes a run's records (its start, a batch of samples, an event, a
result, a measurement, its end) also writes one *record* of the run's chain in the same
transaction: the SHA-256 of the rows it wrote (read back from the file, so the digest is
of exactly what is stored), and a digest that covers the previous record's.  A process
killed with ``kill -9`` leaves a chain that is whole up to its last commit.

When the run ends, the bench signs the last record's digest (the *head*) with its key:
the *seal*.  Anyone can recompute a chain, so a forger who edits a sample and recomputes
every digest after it gets a consistent chain, but not a seal over its new head: that
needs the bench key, whose certificate the lab CA issued.  An unsealed run (killed,
or run on a bench without a key) is shown as such, never as tampered, and cannot be
approved.  What the seal does not protect against is stated in ``docs/integrity.md``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec

CHAIN_FORMAT = "magbench-chain/1"
GENESIS = "0" * 64  # the "previous digest" of a run's first record

# Which columns of which table a record covers, in this order: frozen for CHAIN_FORMAT 1
# (a later migration that adds a column must not change what an old record's digest is of).
# ``runs`` is the run's row as it starts; ``runs.end`` how it ended (written once).
COVERED_COLUMNS: dict[str, tuple[str, str]] = {
    "runs": ("runs", "id, uid, procedure, procedure_version, parameters, bench_config, "
                     "devices, operator, software_version, started_at, pid, hostname, "
                     "process_start, station"),
    "runs.end": ("runs", "id, status, outcome, verdict, ended_at"),
    "samples": ("samples", "id, run_id, seq, t_host_s, t_device_s, gx, gy, gz, mx, my, mz, "
                           "temp_c, outer_deg, inner_deg, segment, flags, pair_bound_s"),
    "events": ("events", "id, run_id, t, kind, level, message, data"),
    "results": ("results", "id, run_id, method, model, K, b, field_ref_uT, dip_ref_deg, "
                           "metrics, observability, history, notes, runtime_s, evaluations, "
                           "seed, created_at, details"),
    "measurements": ("measurements", "id, run_id, name, value, unit, low, high, verdict, "
                                     "station, t"),
    "audit": ("audit", "id, t, actor, action, run_id, detail"),
}
# tables whose every row of a run must be in some record (audit rows written after the
# run ended, an export or a certificate's issue, are not part of the run)
WHOLLY_CHAINED = ("samples", "events", "results", "measurements")


_JSON = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def content_digest(rows: Iterable[tuple[str, Sequence[Any]]]) -> str:
    """SHA-256 of rows given as (covered name, the row's values in COVERED_COLUMNS order):
    of the compact JSON array ``[[name, value, ...], ...]`` (one encoder call: the C
    encoder does the work), a BLOB as ``{"blob": hex}`` and an infinity as ``{"real":
    "inf"}`` (no record holds either today, but an edited cell may)."""
    table = [[name, *row] for name, row in rows]
    try:
        text = _JSON.encode(table)
    except (ValueError, TypeError):  # the slow path only for such a cell
        text = _JSON.encode([[v if i == 0 else _plain(v) for i, v in enumerate(r)]
                             for r in table])
    return hashlib.sha256(text.encode()).hexdigest()


def _plain(value: Any) -> Any:
    """Tagged, so that no TEXT cell can stand for a BLOB or an infinity."""
    if isinstance(value, bytes):
        return {"blob": value.hex()}
    if isinstance(value, float) and not math.isfinite(value):
        return {"real": repr(value)}
    return value


def record_digest(previous: str, n: int, content: str) -> str:
    """The digest of record ``n``: it covers the previous record's digest."""
    return hashlib.sha256(f"{CHAIN_FORMAT}\n{previous}\n{n}\n{content}".encode()).hexdigest()


def seal_message(run_uid: str, n: int, head: str) -> bytes:
    """What the bench key signs: the run, how many records, and the last one's digest."""
    return f"{CHAIN_FORMAT} seal\n{run_uid}\n{n}\n{head}".encode()


class Sealer(Protocol):
    """The bench's signing key, as the store needs it to seal a run at its end."""

    name: str  # the bench certificate's CN
    certificate_pem: str

    def sign(self, message: bytes) -> bytes: ...


@dataclass(frozen=True)
class ChainRecord:
    """One record of a run's chain, as stored."""

    n: int
    covers: dict[str, list[int]]  # covered name → [first id, last id]
    content_sha256: str
    digest: str


@dataclass(frozen=True)
class Seal:
    """The bench's signature over a run's chain head, as stored."""

    run_uid: str
    n: int
    head: str
    signer: str
    certificate_pem: str
    signature: bytes
    sealed_at: str

    def to_dict(self) -> dict[str, Any]:
        return {"run": self.run_uid, "records": self.n, "head": self.head,
                "signer": self.signer, "signature": self.signature.hex(),
                "sealed_at": self.sealed_at}


# ``trust(certificate, at)`` → None when the lab CA issued it and had not revoked it at
# ``at`` (the seal's time), else what is wrong.  None as the function: no CA to ask.
Trust = Callable[[x509.Certificate, str], str | None]


@dataclass(frozen=True)
class ChainStatus:
    """What a run's chain and seal say, as ``magbench show`` prints it."""

    state: str  # sealed, unsealed, tampered, untrusted, none (recorded before chains)
    records: int  # records in the store
    verified: int  # records verified, from the first
    run_status: str
    signer: str | None = None
    problem: str | None = None  # for tampered and untrusted: the first thing wrong
    trusted: bool | None = None  # the signer checked against the lab CA (None: no CA given)
    head: str | None = None  # the recomputed head's digest

    @property
    def ok(self) -> bool:
        """Sealed, the chain intact and the seal's signer issued by the lab CA."""
        return self.state == "sealed" and self.trusted is True

    def describe(self) -> str:
        if self.state == "sealed":
            checked = "" if self.trusted else \
                " (its certificate not checked: no lab CA certificate given)"
            return f"chain intact, sealed by {self.signer}{checked}"
        if self.state == "untrusted":
            return f"chain intact, but the seal is not trusted: {self.problem}"
        if self.state == "tampered":
            return f"TAMPERED at record {self.verified + 1}: {self.problem}"
        if self.state == "none":
            return "no chain (recorded before magbench chained runs)"
        why = {"running": "running", "interrupted": "interrupted"}.get(
            self.run_status, "not sealed: no bench key")
        return f"unsealed ({why}), chain verified up to record {self.verified}"


def check_seal(seal: Seal, records: int, head: str) -> str | None:
    """None when ``seal`` signs this chain's head, else what is wrong."""
    if seal.n != records or seal.head != head:
        return (f"the bench sealed {seal.n} records ending in {seal.head[:12]}…, the chain "
                f"has {records} ending in {head[:12]}…"
                + (" (recomputed after a change)" if seal.n == records else ""))
    try:
        cert = x509.load_pem_x509_certificate(seal.certificate_pem.encode())
        key = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePublicKey):
            return "the seal's certificate is not an EC key"
        key.verify(seal.signature, seal_message(seal.run_uid, seal.n, seal.head),
                   ec.ECDSA(hashes.SHA256()))
    except (ValueError, InvalidSignature):
        return "the seal's signature does not verify"
    return None
