"""Verifying a stored run: recompute its chain from the rows as they are now and check its
seal (``bench.integrity.chain`` is the format).  It reads the run through ``StoredChain``,
which the store implements, so the integrity package needs no store: the store writes the
chain with its format, and this checks what it wrote."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from cryptography import x509

from bench.integrity.chain import (
    GENESIS,
    ChainRecord,
    ChainStatus,
    Seal,
    Trust,
    check_seal,
    record_digest,
)


class StoredRun(Protocol):
    status: str


class StoredChain(Protocol):
    """What the verification reads of a run (``bench.store.Store`` has it)."""

    def get_run(self, key: Any) -> StoredRun: ...

    def chain_records(self, run: Any) -> list[ChainRecord]: ...

    def predates_chains(self, run: Any) -> bool: ...

    def chained_content(self, run: Any, covers: dict[str, Any]) -> str: ...

    def unchained_rows(self, run: Any, records: Sequence[ChainRecord]) -> dict[str, int]: ...

    def seal(self, run: Any) -> Seal | None: ...


def verify_run(store: StoredChain, run: Any, trust: Trust | None = None) -> ChainStatus:
    """Recompute a run's chain from its stored rows and check its seal."""
    found = store.get_run(run)
    records = store.chain_records(found)
    status = found.status
    if not records:
        return ChainStatus("none" if store.predates_chains(found) else "tampered", 0, 0,
                           status, problem="the run's chain is missing")
    previous, verified = GENESIS, 0
    for i, r in enumerate(records, start=1):
        if r.n != i:
            return ChainStatus("tampered", len(records), verified, status,
                               problem=f"record {i} is missing")
        if store.chained_content(found, r.covers) != r.content_sha256:
            return ChainStatus("tampered", len(records), verified, status,
                               problem=f"its rows ({_covers_text(r.covers)}) are not the "
                                       "rows its digest was made of")
        if record_digest(previous, r.n, r.content_sha256) != r.digest:
            return ChainStatus("tampered", len(records), verified, status,
                               problem="its digest does not follow from the record before")
        previous, verified = r.digest, i
    stray = store.unchained_rows(found, records)
    if stray:
        return ChainStatus("tampered", len(records), verified, status,
                           problem="rows in no record of the chain: " + ", ".join(
                               f"{n} {table}" for table, n in stray.items()))
    seal = store.seal(found)
    if seal is None:
        return ChainStatus("unsealed", len(records), verified, status, head=previous)
    problem = check_seal(seal, len(records), previous)
    if problem is not None:
        # a seal over fewer records: those after it were added; over more: the last were
        # removed; over as many with another head: the chain was recomputed after an edit
        at = min(seal.n, len(records)) - (seal.n == len(records))
        return ChainStatus("tampered", len(records), max(at, 0), status, seal.signer,
                           problem, head=previous)
    if trust is None:
        return ChainStatus("sealed", len(records), verified, status, seal.signer, None, None,
                           previous)
    cert = x509.load_pem_x509_certificate(seal.certificate_pem.encode())
    untrusted = trust(cert, seal.sealed_at)
    if untrusted is not None:
        return ChainStatus("untrusted", len(records), verified, status, seal.signer,
                           f"the seal's certificate ({seal.signer}): {untrusted}", False,
                           previous)
    return ChainStatus("sealed", len(records), verified, status, seal.signer, None, True,
                       previous)


def uncovered(ids: Sequence[int], ranges: Sequence[Sequence[int]]) -> int:
    """How many of ``ids`` lie in none of the ``[first, last]`` ranges (a store's
    ``unchained_rows`` counts a table's stray rows with it)."""
    import numpy as np

    a = np.asarray(ids, dtype=np.int64)
    r = np.array(ranges, dtype=np.int64).reshape(-1, 2)
    if not len(r):
        return int(a.size)
    r = r[np.argsort(r[:, 0], kind="stable")]
    # the range that starts last at or before each id: it covers the id or none does
    k = np.searchsorted(r[:, 0], a, side="right") - 1
    inside = (k >= 0) & (a <= r[np.maximum(k, 0), 1])
    return int(a.size - np.count_nonzero(inside))


def _covers_text(covers: dict[str, list[int]]) -> str:
    return ", ".join(f"{name} {a}" + (f"–{b}" if b != a else "")
                     for name, (a, b) in covers.items())
