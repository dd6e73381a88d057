"""The run store: one SQLite file holding every run as it happens (append-only).

Why SQLite in WAL mode: one file a technician can copy, readers (``magbench runs``, the
console) never block the engine's writer, and with ``synchronous=NORMAL`` a commit does not
wait for the disk: a killed or crashed process loses nothing it committed; only a power cut
can lose the last commits (the file stays consistent either way).

Samples go through a ``SampleWriter``: ``add()`` only appends to a buffer (the acquisition
thread never waits for the disk) and a background thread commits whenever the oldest
buffered row is ``max_delay_s`` old (0.5 s) or ``max_rows`` are waiting, so a crash loses at
most the last half second.  Log lines are events with ``kind='log'`` and a ``level``.

Threads: one connection (``check_same_thread=False``) guarded by one lock; every write is
its own ``BEGIN IMMEDIATE`` transaction, and its audit entry goes in the same transaction.
Other processes may open the same file at the same time (SQLite serialises the writers).

Files: a new store is built under a temporary name and linked into place complete, so a
store file is never empty; an empty (0-byte) or foreign file at the path is refused, never
replaced.  The reading commands open a store they cannot write (read-only media, another
user's folder) read-only (``Store.open_reader``).  A run is refused when the store's disk
has less than ``FREE_SPACE_MARGIN_BYTES`` free (``Store.check_free_space``).
"""

from __future__ import annotations

from bench.store.certificates import CertificateNumberTaken, Certificates
from bench.store.chain_links import ChainLinks
from bench.store.files import (
    FREE_SPACE_MARGIN_BYTES,
    RunKey,
    StoreError,
    StoreFile,
    default_store_path,
)
from bench.store.run_data import EVENT_KINDS, LOG_LEVELS, RunData
from bench.store.runs import INTERRUPTED_OUTCOME, Runs
from bench.store.samples import Samples, SampleWriter, WriterStats
from bench.store.schema import (
    AuditEntry,
    CertificateAction,
    Event,
    Run,
    RunRef,
    StoredCertificate,
    StoredMeasurement,
    StoredResult,
    TrendRow,
)
from bench.store.trends import Trends


class Store(Runs, Samples, RunData, ChainLinks, Certificates, Trends, StoreFile):
    """The run store; open with ``Store.open(path)``, use as a context manager.

    One object for its users; each job is a class of its own module (runs, samples, run
    data, chain links, certificates, trends) over one ``StoreFile`` (the connection, its
    lock, transactions and the audit trail)."""


__all__ = ["EVENT_KINDS", "FREE_SPACE_MARGIN_BYTES", "INTERRUPTED_OUTCOME",
           "LOG_LEVELS", "AuditEntry", "CertificateAction", "CertificateNumberTaken",
           "Event", "Run", "RunKey", "RunRef", "SampleWriter", "Store", "StoreError",
           "StoredCertificate", "StoredMeasurement", "StoredResult", "TrendRow", "WriterStats",
           "default_store_path"]
