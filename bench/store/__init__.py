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

import contextlib
import getpass
import hashlib
import json
import math
import os
import shutil
import socket
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bench import __version__
from bench.errors import UserInputError
from bench.integrity.chain import (
    COVERED_COLUMNS,
    GENESIS,
    WHOLLY_CHAINED,
    ChainRecord,
    Seal,
    Sealer,
    content_digest,
    record_digest,
    seal_message,
)
from bench.ports import Sample
from bench.reference.samples import SampleSet, save_csv
from bench.store.schema import (
    RUN_STATUSES,
    SCHEMA_VERSION,
    AuditEntry,
    CertificateAction,
    Event,
    Measurement,
    Run,
    RunRef,
    StoredCertificate,
    StoredResult,
    TrendRow,
    check_identity,
    migrate,
)

if TYPE_CHECKING:
    from bench.calibration.api import CalibrationResult

EVENT_KINDS = ("step", "prompt", "answer", "fault", "recovery", "device", "info", "warning",
               "error", "log")
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
END_STATUSES = ("finished", "failed", "aborted")
VERDICTS = ("pass", "fail", "none")
INTERRUPTED_OUTCOME = "the process ended without closing the run (killed or crashed)"
BUSY_TIMEOUT_S = 10.0
READABLE_SINCE = 2  # a read-only store this old still reads (v3 only added certificates)
MB = 1024 * 1024
FREE_SPACE_MARGIN_BYTES = 200 * MB
"""Free space a run needs on the store's disk before it starts.

A stored sample takes about 145 bytes (row and index, measured on a lock-step sweep), so a
run at the sub's top rate (100 Hz) for two hours stores about 100 MB; while a reader (the
console, ``magbench runs``) holds a snapshot the WAL cannot be checkpointed and grows by as
much again.  200 MB covers that with room for events and results; at the default 20 Hz it
is ten hours.  Below it a run would likely stop half way with the disk full.
"""


def default_store_path() -> Path:
    """Where the store lives unless the configuration says otherwise (relative to cwd)."""
    return Path("magbench-data") / "magbench.sqlite"


class StoreError(RuntimeError):
    """The store could not write (disk full, file locked too long, ...)."""


RunKey = RunRef | Run | int | str


class Store:
    """The run store; open with ``Store.open(path)``, use as a context manager."""

    def __init__(self, conn: sqlite3.Connection, path: Path, actor: str,
                 read_only: bool = False, notes: Sequence[str] = ()) -> None:
        self.path = path
        self.actor = actor  # who the audit trail names for actions without an operator
        self.read_only = read_only  # opened with mode=ro: nothing is written, not even audit
        self.notes = list(notes)  # what a reader should be told about how it was opened
        self._conn = conn
        self._lock = threading.RLock()
        self._writers: set[SampleWriter] = set()

    # --- lifecycle ---------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path | None = None, actor: str | None = None, *,
             read_only: bool = False, immutable: bool | None = None) -> Store:
        """Open (creating folders and file as needed) and migrate to the current schema.

        ``read_only``: open with ``mode=ro`` and write nothing (no migration, no audit);
        ``immutable`` (with it) also tells SQLite the file cannot change, which it needs
        where the folder is not writable (no -wal/-shm can be made there); ``None`` decides
        from the folder.  ``open_reader`` chooses between the two for the reading commands.
        """
        path = Path(default_store_path() if path is None else path)
        if path.is_dir():
            raise UserInputError(f"{path}: is a folder; give the store's file name, e.g. "
                                 f"{path / 'magbench.sqlite'}")
        if read_only:
            return cls._open_read_only(path, actor, immutable)
        if not path.exists():
            cls._create(path, actor)
        _refuse_empty(path)
        return cls._open_rw(path, actor)

    @classmethod
    def open_reader(cls, path: str | Path | None = None, actor: str | None = None) -> Store:
        """For ``runs``, ``show``, ``export``: read-write where the store can be written
        (so runs left by a dead process are marked interrupted), read-only where it cannot
        (read-only media, another user's folder), instead of failing to open it."""
        path = Path(default_store_path() if path is None else path)
        folder_ok = not path.parent.is_dir() or _writable(path.parent)
        if path.is_file() and not (folder_ok and _writable(path)):
            return cls.open(path, actor, read_only=True, immutable=not folder_ok)
        if not path.exists() and not folder_ok:
            raise UserInputError(f"{path}: no store there, and its folder is not writable; "
                                 "give the path of an existing store")
        return cls.open(path, actor)

    @classmethod
    def _connect(cls, target: str | Path, label: Path, uri: bool = False
                 ) -> sqlite3.Connection:
        try:
            if not uri:
                label.parent.mkdir(parents=True, exist_ok=True)
            return sqlite3.connect(target, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   check_same_thread=False, uri=uri)
        except (OSError, sqlite3.Error) as exc:
            raise UserInputError(f"{label}: cannot open the store ({exc}); check the path "
                                 "and its permissions") from None

    @classmethod
    def _open_rw(cls, path: Path, actor: str | None, label: Path | None = None) -> Store:
        label = label or path
        conn = cls._connect(path, label)
        try:
            check_identity(conn, str(label))  # before WAL mode changes a foreign file
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode != "wal":
                raise UserInputError(f"{label}: SQLite cannot use WAL mode here (got {mode}); "
                                     "put the store on a local disk")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            before, after = migrate(conn, label=str(label))
        except sqlite3.OperationalError as exc:  # locked, read-only, disk I/O ...
            conn.close()
            raise UserInputError(f"{label}: cannot open the store ({exc})") from None
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise UserInputError(f"{label}: not a magbench store ({exc}); give the path of a "
                                 "store made by magbench, or a new file name") from None
        except BaseException:
            conn.close()
            raise
        conn.row_factory = sqlite3.Row
        store = cls(conn, path, actor or _default_actor())
        if before != after:
            try:
                with store._tx() as c:
                    store._audit(c, "store.create" if before == 0 else "store.migrate", None,
                                 {"from_version": before, "to_version": after})
            except sqlite3.Error as exc:
                store.close()
                raise UserInputError(f"{label}: cannot write the store ({exc}); "
                                     f"{_space_hint(label)}") from None
        return store

    @classmethod
    def _create(cls, path: Path, actor: str | None) -> None:
        """A new store, built under a temporary name and linked into place only once it is
        complete: a crash, a full disk or another process opening the same path at that
        moment never sees a half-made (empty) file."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserInputError(f"{path}: cannot create its folder ({exc.strerror or exc}); "
                                 "check the path and its permissions") from None
        tmp = path.with_name(f".{path.name}.new-{os.getpid()}-{threading.get_ident()}")
        try:
            cls._open_rw(tmp, actor, label=path).close()
            try:
                os.link(tmp, path)  # fails if another process made it meanwhile: keep theirs
            except FileExistsError:
                pass
            except OSError:  # no hard links on this file system (FAT, some shares)
                if not path.exists():
                    os.replace(tmp, path)
        finally:
            for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
                with contextlib.suppress(OSError):
                    leftover.unlink(missing_ok=True)

    @classmethod
    def _open_read_only(cls, path: Path, actor: str | None, immutable: bool | None) -> Store:
        if not path.is_file():
            raise UserInputError(f"{path}: no store there (opened read-only, so none is "
                                 "created); give the path of an existing store")
        _refuse_empty(path)
        folder_ok = _writable(path.parent)
        notes = [f"{path}: read-only, opened without changing it; a run it shows as "
                 "`running?` was not checked (it may have ended without being closed)"]
        wal = Path(f"{path}-wal")
        if immutable is None:
            immutable = not folder_ok
        if immutable and wal.is_file() and wal.stat().st_size > 0:
            # commits still in the WAL are invisible to an immutable open; a plain mode=ro
            # open reads them if the -shm file is there to be read
            try:
                return cls._read_only(path, actor, False, notes)
            except UserInputError:
                notes.append(f"{wal} holds commits SQLite cannot read without writing to "
                             "the folder; they are not shown (copy the store with its -wal "
                             "file to a writable folder to see them)")
        return cls._read_only(path, actor, immutable, notes)

    @classmethod
    def _read_only(cls, path: Path, actor: str | None, immutable: bool,
                   notes: list[str]) -> Store:
        uri = path.resolve().as_uri() + "?mode=ro" + ("&immutable=1" if immutable else "")
        conn = cls._connect(uri, path, uri=True)
        try:
            version = check_identity(conn, str(path))
            if version < READABLE_SINCE:
                raise UserInputError(
                    f"{path}: store schema v{version} is older than this magbench's "
                    f"v{SCHEMA_VERSION} and the store is read-only, so it cannot be upgraded; "
                    "copy it to a writable folder and open it there")
            conn.execute("SELECT count(*) FROM runs").fetchone()  # reads the WAL, if any
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise UserInputError(f"{path}: cannot read the store read-only ({exc}); copy it "
                                 "to a writable folder and open it there") from None
        except BaseException:
            conn.close()
            raise
        conn.row_factory = sqlite3.Row
        return cls(conn, path, actor or _default_actor(), read_only=True, notes=notes)

    def free_bytes(self) -> int:
        """Free space on the store's disk, as this user may use it."""
        return shutil.disk_usage(self.path.resolve().parent).free

    def check_free_space(self, margin_bytes: int | None = None) -> int:
        """Refuse (UserInputError) when the store's disk has less than ``margin_bytes``
        (default ``FREE_SPACE_MARGIN_BYTES``) free: a run started there would likely stop
        half way.  Returns the free bytes."""
        margin = FREE_SPACE_MARGIN_BYTES if margin_bytes is None else margin_bytes
        folder = self.path.resolve().parent
        try:
            free = self.free_bytes()
        except OSError as exc:
            raise UserInputError(f"{folder}: cannot tell the free space of the store's "
                                 f"folder ({exc.strerror or exc})") from None
        if free < margin:
            raise UserInputError(f"only {_mb(free)} free in {folder}, below the "
                                 f"{_mb(margin)} a run needs; free some space or set "
                                 "[store] path to another disk")
        return free

    def close(self) -> None:
        """Flush and close every open sample writer, then the connection."""
        error: BaseException | None = None
        for writer in list(self._writers):
            try:
                writer.close()
            except Exception as exc:  # close the rest and the file anyway
                error = error or exc
        with self._lock:
            self._conn.close()
        if error is not None:
            raise error

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.rollback()
                raise

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, args).fetchall()

    def _rows(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        """Plain tuples, for bulk reads (samples)."""
        with self._lock:
            cur = self._conn.execute(sql, args)
            cur.row_factory = None
            return cur.fetchall()

    def _audit(self, conn: sqlite3.Connection, action: str, run_id: int | None,
               detail: Any = None, actor: str | None = None) -> int:
        cur = conn.execute("INSERT INTO audit (t, actor, action, run_id, detail) VALUES "
                           "(?,?,?,?,?)", (_now(), actor or self.actor, action, run_id,
                                           _json_or_null(detail)))
        return int(cur.lastrowid)

    # --- the run's digest chain (bench.integrity.chain) ---------------------------------------
    def _link(self, conn: sqlite3.Connection, run_id: int,
              covers: dict[str, tuple[int, int]]) -> tuple[int, str]:
        """Add the run's next chain record over the rows just written (same transaction);
        returns its number and digest."""
        content = content_digest(self._covered_rows(conn, run_id, covers))
        last = conn.execute("SELECT n, digest FROM chain WHERE run_id = ? ORDER BY n DESC "
                            "LIMIT 1", (run_id,)).fetchone()
        n, previous = (1, GENESIS) if last is None else (last[0] + 1, last[1])
        digest = record_digest(previous, n, content)
        conn.execute("INSERT INTO chain (run_id, n, covers, content_sha256, digest) VALUES "
                     "(?,?,?,?,?)", (run_id, n, json.dumps({k: list(v) for k, v in
                                                           covers.items()}), content, digest))
        return n, digest

    @staticmethod
    def _covered_rows(conn: sqlite3.Connection, run_id: int,
                      covers: dict[str, Any]) -> Iterator[tuple[str, tuple[Any, ...]]]:
        for name, (first, last) in covers.items():
            table, columns = COVERED_COLUMNS[name]
            owner = "id" if table == "runs" else "run_id"
            # by the rowid range; `+` keeps SQLite off the (run_id, …) index, which would
            # scan every row of the run for each record
            cur = conn.execute(f"SELECT {columns} FROM {table} WHERE id BETWEEN ? AND ? AND "
                               f"+{owner} = ? ORDER BY id", (first, last, run_id))
            cur.row_factory = None
            for row in cur:
                yield name, row

    def chain_records(self, run: RunKey) -> list[ChainRecord]:
        """The run's chain as stored, in order (empty before schema v4)."""
        if not self._has_table("chain"):
            return []
        rows = self._query("SELECT n, covers, content_sha256, digest FROM chain WHERE "
                           "run_id = ? ORDER BY n", (self._ref(run).id,))
        return [ChainRecord(r["n"], json.loads(r["covers"]), r["content_sha256"],
                            r["digest"]) for r in rows]

    def chained_content(self, run: RunKey, covers: dict[str, Any]) -> str:
        """The digest of the rows a record covers, recomputed from the file as it is now."""
        ref = self._ref(run)
        with self._lock:
            return content_digest(list(self._covered_rows(self._conn, ref.id, covers)))

    def unchained_rows(self, run: RunKey, records: Sequence[ChainRecord]) -> dict[str, int]:
        """Rows of the run that no record covers, counted per table (none when intact)."""
        ref, stray = self._ref(run), {}
        for table in WHOLLY_CHAINED:
            ids = np.array([i for (i,) in self._rows(
                f"SELECT id FROM {table} WHERE run_id = ?", (ref.id,))], dtype=np.int64)
            ranges = np.array([r.covers[table] for r in records if table in r.covers],
                              dtype=np.int64).reshape(-1, 2)
            ranges = ranges[np.argsort(ranges[:, 0], kind="stable")]
            # the range that starts last at or before each id: it covers the id or none does
            k = np.searchsorted(ranges[:, 0], ids, side="right") - 1
            inside = (k >= 0) & (ids <= ranges[np.maximum(k, 0), 1]) if len(ranges) else \
                np.zeros(ids.shape, bool)
            n = int(ids.size - np.count_nonzero(inside))
            if n:
                stray[table] = n
        return stray

    def seal(self, run: RunKey) -> Seal | None:
        """The bench's seal of the run, or None (running, interrupted, or no bench key)."""
        if not self._has_table("seals"):
            return None
        found = self.get_run(run)
        rows = self._query("SELECT * FROM seals WHERE run_id = ?", (found.id,))
        if not rows:
            return None
        r = rows[0]
        return Seal(found.uid, r["n"], r["head"], r["signer"], r["certificate"],
                    bytes(r["signature"]), r["sealed_at"])

    def predates_chains(self, run: RunKey) -> bool:
        """True for a run that started before this store could chain records (schema v4)."""
        ref = self._ref(run)
        [(since,)] = self._rows("SELECT min(id) FROM audit WHERE action IN ('store.create', "
                                "'store.migrate') AND json_extract(detail, '$.to_version') "
                                ">= 4")
        [(started,)] = self._rows("SELECT min(id) FROM audit WHERE action = 'run.start' AND "
                                  "run_id = ?", (ref.id,))
        return since is None or (started is not None and started < since)

    # --- runs --------------------------------------------------------------------------
    def create_run(self, procedure: str, version: str, parameters: dict[str, Any],
                   bench_config: dict[str, Any], devices: dict[str, Any],
                   operator: str, station: str | None = None) -> RunRef:
        """Record the start of a run (status 'running', this process and host)."""
        pid, stat = os.getpid(), _proc_stat(os.getpid())
        record = (procedure, str(version), _json(parameters), _json(bench_config),
                  _json(devices), operator, __version__, pid, socket.gethostname(),
                  None if stat is None else stat[1])
        with self._tx() as conn:
            started = _now()
            prefix = f"R-{started[:10].replace('-', '')}-"
            last = conn.execute("SELECT uid FROM runs WHERE uid LIKE ? ORDER BY length(uid) "
                                "DESC, uid DESC LIMIT 1", (prefix + "%",)).fetchone()
            uid = f"{prefix}{int(last[0][len(prefix):]) + 1 if last else 1:04d}"
            cur = conn.execute(
                "INSERT INTO runs (uid, procedure, procedure_version, parameters, bench_config,"
                " devices, operator, software_version, pid, hostname, process_start, status,"
                " started_at, station) VALUES (?,?,?,?,?,?,?,?,?,?,?,'running',?,?)",
                (uid, *record, started, station))
            run_id = int(cur.lastrowid)
            audit = self._audit(conn, "run.start", run_id, {
                "uid": uid, "procedure": procedure, "version": str(version)}, actor=operator)
            self._link(conn, run_id, {"runs": (run_id, run_id), "audit": (audit, audit)})
        return RunRef(run_id, uid)

    def finish_run(self, run: RunKey, status: str, outcome: str,
                   verdict: str = "none", sealer: Sealer | None = None) -> None:
        """Record how a run ended and its verdict (pass, fail, none); a run ends once (a
        second call raises UserInputError).  With ``sealer`` (the bench key) the chain's
        head is signed in the same transaction: the run is sealed."""
        if status not in END_STATUSES:
            raise ValueError(f"status must be one of {END_STATUSES}, not {status!r}")
        if verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, not {verdict!r}")
        ref = self._ref(run)
        lost: StoreError | None = None
        for writer in [w for w in self._writers if w.run.id == ref.id]:
            try:
                writer.close()  # the run's last samples go in before it is closed
            except StoreError as exc:  # still record the end, then report it
                lost = lost or exc
        if lost is not None:
            outcome += f" (the last samples were not stored: {lost})"
        with self._tx() as conn:
            done = conn.execute("UPDATE runs SET status=?, outcome=?, verdict=?, ended_at=? "
                                "WHERE id=? AND status='running'",
                                (status, outcome, verdict, _now(), ref.id))
            if done.rowcount == 1:
                audit = self._audit(conn, "run.end", ref.id, {
                    "status": status, "outcome": outcome, "verdict": verdict,
                    "sealed_by": None if sealer is None else sealer.name})
                n, head = self._link(conn, ref.id, {"runs.end": (ref.id, ref.id),
                                                    "audit": (audit, audit)})
                if sealer is not None:
                    conn.execute(
                        "INSERT INTO seals (run_id, n, head, signer, certificate, signature, "
                        "sealed_at) VALUES (?,?,?,?,?,?,?)",
                        (ref.id, n, head, sealer.name, sealer.certificate_pem,
                         sealer.sign(seal_message(ref.uid, n, head)), _now()))
        if lost is not None:
            raise lost
        if done.rowcount == 1:
            return
        ended = self.get_run(ref.id)
        raise UserInputError(f"run {ended.uid} has already ended ({ended.status}: "
                             f"{ended.outcome}); a run is finished only once")

    def mark_interrupted(self, include_other_hosts: bool = False) -> list[RunRef]:
        """Close runs left 'running' by a process that is gone; call it at start-up.

        A run from another host is left alone unless ``include_other_hosts`` (its process
        cannot be checked from here).  The run's ``ended_at`` is when this was noticed.
        """
        if self.read_only:
            return []  # cannot be written: the readers show such runs as `running?`
        host = socket.gethostname()
        rows = self._query("SELECT id, uid, pid, hostname, process_start FROM runs "
                           "WHERE status='running' ORDER BY id")
        gone = [r for r in rows if (r["hostname"] == host and
                                    not _pid_alive(r["pid"], r["process_start"]))
                or (r["hostname"] != host and include_other_hosts)]
        marked: list[RunRef] = []
        if not gone:
            return marked
        try:
            with self._tx() as conn:
                for r in gone:
                    done = conn.execute("UPDATE runs SET status='interrupted', outcome=?, "
                                        "ended_at=? WHERE id=? AND status='running'",
                                        (INTERRUPTED_OUTCOME, _now(), r["id"]))
                    if done.rowcount:
                        self._audit(conn, "run.interrupted", r["id"],
                                    {"pid": r["pid"], "hostname": r["hostname"],
                                     "outcome": INTERRUPTED_OUTCOME})
                        marked.append(RunRef(r["id"], r["uid"]))
        except sqlite3.Error as exc:  # the disk full, or the file read-only after all
            raise UserInputError(f"{self.path}: cannot mark the runs left running as "
                                 f"interrupted ({exc}); {_space_hint(self.path)}") from None
        return marked

    _RUN_SQL = ("SELECT r.*, (SELECT count(*) FROM samples s WHERE s.run_id = r.id) "
                "AS sample_count FROM runs r")

    def get_run(self, key: RunKey) -> Run:
        """A run by integer id, its digits as text, or its uid (any case)."""
        if isinstance(key, RunRef | Run):
            key = key.id
        if isinstance(key, str) and key.strip().isdigit():
            key = int(key.strip())
        if isinstance(key, int) and not isinstance(key, bool):
            # beyond SQLite's 64-bit integers no run can have that id
            rows = self._query(self._RUN_SQL + " WHERE r.id = ?", (key,)) \
                if -2**63 <= key < 2**63 else []
        else:
            key = str(key).strip().upper()
            rows = self._query(self._RUN_SQL + " WHERE r.uid = ?", (key,))
        if not rows:
            raise UserInputError(f"no run {key}; `magbench runs` lists them")
        return _run(rows[0])

    def list_runs(self, limit: int = 50) -> list[Run]:
        """The newest ``limit`` (≥ 1) runs, newest first, with their sample counts."""
        if limit < 1:  # SQLite reads LIMIT -1 as "no limit"
            raise ValueError(f"limit must be at least 1, not {limit}")
        return [_run(r) for r in self._query(self._RUN_SQL + " ORDER BY r.id DESC LIMIT ?",
                                             (limit,))]

    def latest_run(self, procedure: str | None = None, status: str | None = None,
                   sensor_serial: str | None = None) -> Run | None:
        """The newest run of ``procedure`` with ``status`` on the sub ``sensor_serial``
        (each may be None: any)."""
        if status is not None and status not in RUN_STATUSES:
            raise ValueError(f"status must be one of {RUN_STATUSES}, not {status!r}")
        rows = self._query(self._RUN_SQL + " WHERE (?1 IS NULL OR r.procedure = ?1) AND "
                           "(?2 IS NULL OR r.status = ?2) AND (?3 IS NULL OR "
                           "json_extract(r.devices, '$.sensor.serial') = ?3) "
                           "ORDER BY r.id DESC LIMIT 1", (procedure, status, sensor_serial))
        return _run(rows[0]) if rows else None

    def _ref(self, run: RunKey) -> RunRef:
        if isinstance(run, RunRef):
            return run
        if isinstance(run, Run):
            return run.ref
        return self.get_run(run).ref

    # --- samples -----------------------------------------------------------------------
    def sample_writer(self, run: RunKey, max_delay_s: float = 0.5, max_rows: int = 1000
                      ) -> SampleWriter:
        """A buffered writer for a running run's samples (see ``SampleWriter``)."""
        found = self.get_run(run)
        if found.status != "running":
            raise UserInputError(f"run {found.uid} has ended ({found.status}); samples are "
                                 "recorded only while a run is running")
        writer = SampleWriter(self, found.ref, max_delay_s, max_rows)
        self._writers.add(writer)
        return writer

    def _insert_samples(self, run: RunRef, rows: list[tuple[Any, ...]]) -> None:
        """One run's rows in one transaction with their chain record (holding the write
        lock, their ids are consecutive after the file's largest)."""
        with self._tx() as conn:
            [(top,)] = conn.execute("SELECT coalesce(max(id), 0) FROM samples").fetchall()
            conn.executemany(
                "INSERT INTO samples (run_id, seq, t_host_s, t_device_s, gx, gy, gz, mx, my,"
                " mz, temp_c, outer_deg, inner_deg, pair_bound_s, segment, flags) VALUES "
                "(?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
            self._link(conn, run.id, {"samples": (top + 1, top + len(rows))})

    def _sample_query(self, columns: str, run: RunKey,
                      segments: str | Sequence[str] | None) -> list[tuple[Any, ...]]:
        sql, args = f"SELECT {columns} FROM samples WHERE run_id = ?", [self._ref(run).id]
        if segments is not None:
            wanted = [segments] if isinstance(segments, str) else list(segments)
            sql += f" AND segment IN ({','.join('?' * len(wanted))})"
            args += wanted
        return self._rows(sql + " ORDER BY id", args)

    def samples(self, run: RunKey, segments: str | Sequence[str] | None = None) -> SampleSet:
        """The run's samples in arrival order, t_s = device time; optionally some segments.

        An optional column (temperature, axis angles) is given only if every row has it.
        """
        rows = self._sample_query("t_device_s, gx, gy, gz, mx, my, mz, temp_c, outer_deg, "
                                  "inner_deg, pair_bound_s", run, segments)
        a = np.array(rows, dtype=float).reshape(len(rows), 11)

        def optional(i: int) -> np.ndarray | None:
            return None if np.isnan(a[:, i]).any() else a[:, i].copy()

        return SampleSet(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy(), optional(7),
                         optional(8), optional(9), optional(10))

    def sample_rows(self, run: RunKey, segments: str | Sequence[str] | None = None
                    ) -> list[Sample]:
        """Every stored sample of the run, in arrival order."""
        rows = self._sample_query("t_host_s, t_device_s, seq, gx, gy, gz, mx, my, mz, temp_c, "
                                  "flags, outer_deg, inner_deg, pair_bound_s, segment", run,
                                  segments)
        return [Sample(r[0], r[1], r[2], (r[3], r[4], r[5]), (r[6], r[7], r[8]), *r[9:])
                for r in rows]

    def segments(self, run: RunKey) -> list[str]:
        """The run's segment labels in the order they were first recorded."""
        rows = self._query("SELECT segment FROM samples WHERE run_id = ? AND segment IS NOT "
                           "NULL GROUP BY segment ORDER BY min(id)", (self._ref(run).id,))
        return [r[0] for r in rows]

    def export_csv(self, run: RunKey, path: str | Path,
                   segments: str | Sequence[str] | None = None) -> int:
        """Write the ``magbench calibrate`` CSV of a run's samples; returns the row count."""
        ref, path = self._ref(run), Path(path)
        data = self.samples(ref, segments)
        if len(data) == 0:
            which = "" if segments is None else f" in segment(s) {segments!r}"
            have = self.segments(ref)
            hint = f" (its segments: {', '.join(have)})" if segments is not None and have \
                else ""
            raise UserInputError(f"run {ref.uid} has no samples{which}{hint}; nothing to "
                                 "export")
        part = path.with_name(path.name + ".part")  # save_csv's temporary name
        try:
            save_csv(data, path)  # renamed into place once complete: never half a file
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as exc:
            part.unlink(missing_ok=True)
            raise UserInputError(f"{path}: cannot write the CSV ({exc.strerror or exc}); "
                                 "check that the folder exists, is writable and has space"
                                 ) from None
        if self.read_only:
            return len(data)  # the audit trail cannot be written; the notes say so
        try:
            with self._tx() as conn:
                self._audit(conn, "export.csv", ref.id, {"path": str(path.resolve()),
                                                         "rows": len(data), "sha256": digest,
                                                         "segments": segments})
        except sqlite3.Error as exc:  # every export is in the audit trail, or not done
            path.unlink(missing_ok=True)
            raise UserInputError(f"{path}: not exported: the store could not record the "
                                 f"export in its audit trail ({exc}); "
                                 f"{_space_hint(self.path)}") from None
        return len(data)

    # --- events, results, measurements, audit ------------------------------------------
    def add_event(self, run: RunKey, kind: str, message: str, data: Any = None,
                  level: str | None = None) -> int:
        """Append an event; log lines are ``kind='log'`` with a ``level``."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, not {kind!r}")
        if (kind == "log") != (level is not None) or (level and level not in LOG_LEVELS):
            raise ValueError(f"a log event needs a level in {LOG_LEVELS} (other kinds none)")
        ref = self._ref(run)
        with self._tx() as conn:
            cur = conn.execute("INSERT INTO events (run_id, t, kind, level, message, data) "
                               "VALUES (?,?,?,?,?,?)", (ref.id, _now(), kind, level, message,
                                                        _json_or_null(data)))
            event_id = int(cur.lastrowid)
            self._link(conn, ref.id, {"events": (event_id, event_id)})
        return event_id

    def add_log(self, run: RunKey, level: str, message: str, data: Any = None) -> int:
        return self.add_event(run, "log", message, data, level=level.lower())

    def events(self, run: RunKey, kind: str | None = None) -> list[Event]:
        rows = self._query("SELECT * FROM events WHERE run_id = ?1 AND (?2 IS NULL OR "
                           "kind = ?2) ORDER BY id", (self._ref(run).id, kind))
        return [Event(r["id"], r["run_id"], r["t"], r["kind"], r["level"], r["message"],
                      _load(r["data"])) for r in rows]

    def add_result(self, run: RunKey, result: CalibrationResult) -> int:
        """Store a calibration result against the run whose samples produced it."""
        ref = self._ref(run)
        obs = result.observability.to_dict()
        axis = result.observability.rotation_axis
        obs["rotation_axis"] = None if axis is None else np.asarray(axis).tolist()
        history = None if result.history is None else _json(np.asarray(result.history))
        o = result.outliers
        details = {"warnings": list(result.warnings), "bound_hits": list(result.bound_hits),
                   "outliers": {"t_s": list(o.t_s), "reason": list(o.reason),
                                "threshold_uT": o.threshold_uT,
                                "runs": [list(r) for r in o.runs]},
                   "thermal": result.thermal.to_dict()}
        with self._tx() as conn:
            cur = conn.execute(
                "INSERT INTO results (run_id, method, model, K, b, field_ref_uT, dip_ref_deg,"
                " metrics, observability, history, notes, runtime_s, evaluations, seed,"
                " created_at, details) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (ref.id, result.method, result.model, _json(result.K), _json(result.b),
                 float(result.field_ref_uT), float(result.dip_ref_deg), _json(result.metrics),
                 _json(obs), history, _json(list(result.notes)), float(result.runtime_s),
                 int(result.evaluations), None if result.seed is None else int(result.seed),
                 _now(), _json(details)))
            result_id = int(cur.lastrowid)
            audit = self._audit(conn, "result.add", ref.id, {"result_id": result_id,
                                                             "method": result.method,
                                                             "model": result.model})
            self._link(conn, ref.id, {"results": (result_id, result_id),
                                      "audit": (audit, audit)})
        return result_id

    def results(self, run: RunKey) -> list[StoredResult]:
        rows = self._query("SELECT * FROM results WHERE run_id = ? ORDER BY id",
                           (self._ref(run).id,))
        return [StoredResult(
            r["id"], r["run_id"], r["created_at"], r["method"], r["model"],
            np.array(json.loads(r["K"]), dtype=float), np.array(json.loads(r["b"]), dtype=float),
            r["field_ref_uT"], r["dip_ref_deg"], json.loads(r["metrics"]),
            json.loads(r["observability"]), r["runtime_s"], r["evaluations"], r["seed"],
            None if r["history"] is None else np.array(json.loads(r["history"]), dtype=float),
            json.loads(r["notes"]), **_details(r["details"])) for r in rows]

    def add_measurement(self, run: RunKey, name: str, value: float, unit: str,
                        low: float | None, high: float | None, verdict: str,
                        station: str | None = None) -> int:
        """Store a verification check as taken: value, unit, limits and the verdict given."""
        if verdict not in ("pass", "fail"):
            raise ValueError(f"verdict must be 'pass' or 'fail', not {verdict!r}")
        if not math.isfinite(value):
            raise ValueError(f"measurement {name!r}: value {value} is not a finite number")
        ref = self._ref(run)
        with self._tx() as conn:
            cur = conn.execute(
                "INSERT INTO measurements (run_id, name, value, unit, low, high, verdict, "
                "station, t) VALUES (?,?,?,?,?,?,?,?,?)",
                (ref.id, name, float(value), unit, _float_or_none(low), _float_or_none(high),
                 verdict, station, _now()))
            measurement_id = int(cur.lastrowid)
            self._link(conn, ref.id, {"measurements": (measurement_id, measurement_id)})
        return measurement_id

    def measurements(self, run: RunKey) -> list[Measurement]:
        rows = self._query("SELECT * FROM measurements WHERE run_id = ? ORDER BY id",
                           (self._ref(run).id,))
        return [Measurement(r["id"], r["run_id"], r["name"], r["value"], r["unit"], r["low"],
                            r["high"], r["verdict"], r["station"], r["t"]) for r in rows]

    def audit(self, run: RunKey | None = None) -> list[AuditEntry]:
        """The audit trail, oldest first: all of it, or one run's."""
        run_id = None if run is None else self._ref(run).id
        rows = self._query("SELECT * FROM audit WHERE ?1 IS NULL OR run_id = ?1 ORDER BY id",
                           (run_id,))
        return [AuditEntry(r["id"], r["t"], r["actor"], r["action"], r["run_id"],
                           _load(r["detail"])) for r in rows]


    # --- certificates ----------------------------------------------------------------------
    def next_certificate_number(self, prefix: str, year: int) -> str:
        """The number the next certificate of ``prefix`` in ``year`` would get."""
        [(seq,)] = self._rows("SELECT coalesce(max(seq), 0) FROM certificates WHERE prefix = ?"
                              " AND year = ?", (prefix, year))
        return f"{prefix}-{year:04d}-{int(seq) + 1:04d}"

    def add_certificate(self, number: str, run: RunKey, document: dict[str, Any],
                        files: dict[str, bytes], *, replaces: str | None = None,
                        reason: str | None = None) -> StoredCertificate:
        """Record an issued certificate with its files; a number taken meanwhile raises
        ``CertificateNumberTaken`` (render again with the next one).  An amendment names
        the certificate it ``replaces`` and why: that one gets its ``amend`` action in the
        same transaction."""
        prefix, year, seq = _certificate_parts(number)
        ref = self._ref(run)
        old = None if replaces is None else self.certificate(replaces)
        try:
            with self._tx() as conn:
                cur = conn.execute(
                    "INSERT INTO certificates (number, prefix, year, seq, run_id, issued_at, "
                    "issued_by, document, replaces) VALUES (?,?,?,?,?,?,?,?,?)",
                    (number, prefix, year, seq, ref.id, _now(), self.actor, _json(document),
                     replaces))
                cert_id = int(cur.lastrowid)
                self._add_files(conn, cert_id, files)
                self._audit(conn, "certificate.issue", ref.id,
                            {"number": number, "files": sorted(files), "replaces": replaces})
                if old is not None:
                    self._add_action(conn, old, "amend", reason, {"replaced_by": number})
        except sqlite3.IntegrityError as exc:
            if "certificates." in str(exc):  # the number (or its sequence) is taken
                raise CertificateNumberTaken(number) from None
            if "certificate_actions." in str(exc):
                raise UserInputError(f"certificate {replaces} was amended meanwhile (by "
                                     "another process); nothing was issued") from None
            raise
        return self.certificate(number)

    def add_certificate_action(self, number: str, action: str, reason: str | None = None,
                               data: Any = None, files: dict[str, bytes] | None = None,
                               actor: str | None = None) -> StoredCertificate:
        """Record an approval (with the signed files) or a withdrawal of a certificate."""
        cert = self.certificate(number)
        try:
            with self._tx() as conn:
                self._add_action(conn, cert, action, reason, data, actor)
                self._add_files(conn, cert.id, files or {})
        except sqlite3.IntegrityError:  # the same action by another process meanwhile
            raise UserInputError(f"certificate {number}: {action} was recorded meanwhile "
                                 "by another process; nothing was changed") from None
        return self.certificate(number)

    def _add_action(self, conn: sqlite3.Connection, cert: StoredCertificate, action: str,
                    reason: str | None, data: Any, actor: str | None = None) -> None:
        conn.execute("INSERT INTO certificate_actions (certificate_id, action, t, actor, "
                     "reason, data) VALUES (?,?,?,?,?,?)",
                     (cert.id, action, _now(), actor or self.actor, reason,
                      _json_or_null(data)))
        self._audit(conn, f"certificate.{action}", cert.run_id,
                    {"number": cert.number, "reason": reason}, actor=actor)

    @staticmethod
    def _add_files(conn: sqlite3.Connection, cert_id: int, files: dict[str, bytes]) -> None:
        conn.executemany("INSERT INTO certificate_files (certificate_id, name, sha256, "
                         "content) VALUES (?,?,?,?)",
                         [(cert_id, name, hashlib.sha256(data).hexdigest(), data)
                          for name, data in files.items()])

    def _has_table(self, name: str) -> bool:
        """False for a table a read-only older store does not have yet."""
        return bool(self._rows("SELECT 1 FROM sqlite_master WHERE type = 'table' AND "
                               "name = ?", (name,)))

    def _has_certificates(self) -> bool:
        """False for a read-only v2 store (no certificates table, none issued)."""
        return self._has_table("certificates")

    def certificate(self, number: str) -> StoredCertificate:
        rows = self._query("SELECT * FROM certificates WHERE number = ?", (number,)) \
            if self._has_certificates() else []
        if not rows:
            raise UserInputError(f"no certificate {number}; `magbench show RUN` lists a "
                                 "run's certificates")
        return self._certificate(rows[0])

    def certificates(self, run: RunKey | None = None) -> list[StoredCertificate]:
        """Certificates issued on ``run`` (its as-left verification), or all, oldest first."""
        if not self._has_certificates():
            return []
        if run is None:
            rows = self._query("SELECT * FROM certificates ORDER BY id")
        else:
            rows = self._query("SELECT * FROM certificates WHERE run_id = ? ORDER BY id",
                               (self._ref(run).id,))
        return [self._certificate(r) for r in rows]

    def certificate_file(self, number: str, name: str) -> bytes:
        cert = self.certificate(number)
        [(content,)] = self._rows("SELECT content FROM certificate_files WHERE "
                                  "certificate_id = ? AND name = ?", (cert.id, name)) or \
            [(None,)]
        if content is None:
            raise UserInputError(f"certificate {number} has no file {name!r}; it has "
                                 f"{', '.join(cert.files)}")
        return bytes(content)

    def _certificate(self, r: sqlite3.Row) -> StoredCertificate:
        files = {name: digest for name, digest in self._rows(
            "SELECT name, sha256 FROM certificate_files WHERE certificate_id = ? ORDER BY id",
            (r["id"],))}
        actions = tuple(
            CertificateAction(a["id"], a["action"], a["t"], a["actor"], a["reason"],
                              _load(a["data"]))
            for a in (self._query("SELECT * FROM certificate_actions WHERE certificate_id = ? "
                                  "ORDER BY id", (r["id"],))
                      if self._has_table("certificate_actions") else []))
        return StoredCertificate(r["id"], r["number"], r["run_id"], r["issued_at"],
                                 r["issued_by"], _load(r["document"]), files,
                                 r["replaces"] if "replaces" in r.keys() else None,  # noqa: SIM118 (a Row)
                                 actions)


# --- the nightly campaign's trends ----------------------------------------------------------
    def add_trends(self, rows: Iterable[TrendRow]) -> int:
        """Append one night's figures in one transaction; returns how many were stored."""
        batch = [(r.night, r.campaign, r.case_id, r.metric, _float_or_none(r.value), r.unit,
                  r.better, r.software_version, r.git_sha, _now()) for r in rows]
        if any(b[6] not in ("lower", "higher") for b in batch):
            raise ValueError("a trend row's `better` must be 'lower' or 'higher'")
        with self._tx() as conn:
            conn.executemany(
                "INSERT INTO trends (night, campaign, case_id, metric, value, unit, better, "
                "software_version, git_sha, t) VALUES (?,?,?,?,?,?,?,?,?,?)", batch)
            self._audit(conn, "trends.add", None, {"rows": len(batch),
                                                   "campaigns": sorted({b[1] for b in batch})})
        return len(batch)

    def trends(self, case_id: str | None = None, metric: str | None = None) -> list[TrendRow]:
        """Stored trend rows (optionally one case's, one metric's), oldest night first."""
        if not self._has_table("trends"):
            return []
        rows = self._query("SELECT * FROM trends WHERE (?1 IS NULL OR case_id = ?1) AND "
                           "(?2 IS NULL OR metric = ?2) ORDER BY night, id", (case_id, metric))
        return [TrendRow(r["night"], r["campaign"], r["case_id"], r["metric"], r["value"],
                         r["unit"], r["better"], r["software_version"], r["git_sha"], r["id"])
                for r in rows]


@dataclass
class WriterStats:
    rows_committed: int = 0
    commits: int = 0
    total_commit_s: float = 0.0
    max_commit_s: float = 0.0


class SampleWriter:
    """Buffers one run's samples and commits them from a background thread.

    ``add()`` never touches the disk, so the acquisition thread is not held up by a commit
    or by a reader.  A commit happens once the oldest buffered row is ``max_delay_s`` old or
    ``max_rows`` rows are waiting, and on ``flush()`` / ``close()``.  If a commit fails the
    rows stay buffered and are retried; ``add()`` and ``flush()`` raise ``StoreError`` until
    a retry succeeds, so the engine learns of it at once.
    """

    def __init__(self, store: Store, run: RunRef, max_delay_s: float = 0.5,
                 max_rows: int = 1000) -> None:
        self.store, self.run = store, run
        self.max_delay_s, self.max_rows = max_delay_s, max_rows
        self.stats = WriterStats()
        self._cond = threading.Condition()
        self._buffer: list[tuple[Any, ...]] = []
        self._oldest = 0.0  # monotonic arrival time of the oldest buffered row
        self._added = self._committed = self._wanted = 0  # row counts
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, daemon=True,
                                        name=f"sample-writer-{run.uid}")
        self._thread.start()

    def add(self, rows: Sample | Iterable[Sample]) -> None:
        """Take one sample or many; ValueError for a non-finite value (nothing is taken)."""
        batch = [self._clean(rows)] if isinstance(rows, Sample) else \
            [self._clean(r) for r in rows]
        with self._cond:
            self._check()
            if not self._buffer:
                self._oldest = time.monotonic()
                self._cond.notify_all()  # start the clock of the flusher
            self._buffer.extend(batch)
            self._added += len(batch)
            lagging = len(self._buffer) >= self.max_rows
            if lagging:
                self._cond.notify_all()
        if lagging:  # let the flusher in: a tight producer would otherwise starve it
            time.sleep(0)

    def flush(self, timeout_s: float = 30.0) -> None:
        """Return once every row added so far is committed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            target = self._wanted = max(self._wanted, self._added)
            self._cond.notify_all()
            while self._committed < target:
                if self._error is not None:
                    raise StoreError(f"run {self.run.uid}: samples not stored: "
                                     f"{self._error}") from self._error
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StoreError(f"run {self.run.uid}: samples not committed within "
                                     f"{timeout_s:g} s")
                self._cond.wait(min(0.1, remaining))

    def close(self) -> None:
        """Commit what is buffered and stop the thread; later ``add()`` calls raise."""
        try:
            if not self._closed:
                self.flush()
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()
            self._thread.join()
            self.store._writers.discard(self)

    def __enter__(self) -> SampleWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check(self) -> None:
        if self._closed:
            raise StoreError(f"run {self.run.uid}: the sample writer is closed")
        if self._error is not None:
            raise StoreError(f"run {self.run.uid}: samples not stored: {self._error}") \
                from self._error

    def _clean(self, r: Sample) -> tuple[Any, ...]:
        """Plain Python types, checked here: a bad row must not poison a whole batch."""
        required = (float(r.host_time_s), float(r.device_time_s), *map(float, r.g_ms2),
                    *map(float, r.m_uT))
        if len(required) != 8 or not all(map(math.isfinite, required)):
            raise ValueError(f"sample seq={r.seq}: non-finite value in {required}")
        return (self.run.id, None if r.seq is None else int(r.seq), *required,
                _float_or_none(r.temp_c), _float_or_none(r.outer_deg),
                _float_or_none(r.inner_deg), _float_or_none(r.pair_bound_s), r.segment,
                int(r.status))

    def _due(self) -> bool:
        return bool(self._buffer) and (
            len(self._buffer) >= self.max_rows or self._wanted > self._committed
            or time.monotonic() >= self._oldest + self.max_delay_s)

    def _loop(self) -> None:
        with self._cond:
            while not (self._closed and not self._due()):
                if not self._due():
                    wait = self._oldest + self.max_delay_s - time.monotonic() \
                        if self._buffer else None
                    self._cond.wait(wait)
                    continue
                rows, self._buffer = self._buffer, []
                self._cond.release()  # add() goes on while the rows are written
                try:
                    start = time.perf_counter()
                    self.store._insert_samples(self.run, rows)
                    elapsed, error = time.perf_counter() - start, None
                except Exception as exc:  # keep the rows, retry after max_delay_s
                    elapsed, error = 0.0, exc
                finally:
                    self._cond.acquire()
                if error is None:
                    self._committed += len(rows)
                    self._error = None
                    s = self.stats
                    s.rows_committed, s.commits = s.rows_committed + len(rows), s.commits + 1
                    s.total_commit_s += elapsed
                    s.max_commit_s = max(s.max_commit_s, elapsed)
                else:
                    self._buffer = rows + self._buffer
                    self._error = error
                    self._oldest = time.monotonic()
                    self._cond.notify_all()
                    if self._closed:
                        return
                    self._cond.wait(self.max_delay_s)
                self._cond.notify_all()


# --- helpers ---------------------------------------------------------------------------
class CertificateNumberTaken(Exception):
    """Another process issued this number first."""


def _certificate_parts(number: str) -> tuple[str, int, int]:
    prefix, year, seq = number.rsplit("-", 2)
    return prefix, int(year), int(seq)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _default_actor() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no login name in some containers
        return "unknown"


def _mb(n: int) -> str:
    return f"{n / MB:.0f} MB" if n >= 10 * MB else f"{n / MB:.1f} MB"


def _writable(path: Path) -> bool:
    """May this process write ``path`` (a file, or a folder to make files in)?  A read-only
    mount says no even to root."""
    return os.access(path, os.W_OK)


def _space_hint(path: Path) -> str:
    """What to do about a store that cannot be written, with the free space if known."""
    folder = path.resolve().parent
    try:
        free = f" ({_mb(shutil.disk_usage(folder).free)} free)"
    except OSError:
        free = ""
    return f"free space in {folder}{free} or check its permissions, then try again"


def _refuse_empty(path: Path) -> None:
    """An empty file is never a store (``Store._create`` links only complete ones): most
    likely a store lost in a copy or a full disk, so it is refused rather than refilled."""
    with contextlib.suppress(OSError):
        if path.is_file() and path.stat().st_size == 0:
            raise UserInputError(
                f"{path}: the file is empty (0 bytes), so it holds no magbench store; if it "
                "should hold runs, restore it from a backup, otherwise delete it or give "
                "another file name and magbench makes a new store")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, set | frozenset):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} cannot be stored as JSON")


def _json(value: Any) -> str:
    return json.dumps(value, default=_json_default, ensure_ascii=False)


def _json_or_null(value: Any) -> str | None:
    return None if value is None else _json(value)


def _load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _float_or_none(value: float | None) -> float | None:
    """None for a missing value (SQLite would store NaN as NULL anyway)."""
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) else value


def _details(text: str | None) -> dict[str, Any]:
    """A result's warnings, outliers, bound hits and thermal model (empty before v2)."""
    d = _load(text) or {}
    return {k: d[k] for k in ("warnings", "outliers", "bound_hits", "thermal") if k in d}


def _run(r: sqlite3.Row) -> Run:
    return Run(r["id"], r["uid"], r["procedure"], r["procedure_version"],
               json.loads(r["parameters"]), json.loads(r["bench_config"]),
               json.loads(r["devices"]), r["operator"], r["software_version"], r["status"],
               r["outcome"], r["started_at"], r["ended_at"], r["pid"], r["hostname"],
               r["sample_count"], r["verdict"], r["station"])


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state, boot id + start tick) of ``pid`` from Linux /proc; None where unknown.

    The start tick tells the run's own process from a later one given the same pid (pids
    are reused, and after a reboot they start again from low numbers).
    """
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # the name in parentheses may hold spaces
    return fields[0], f"{boot}:{fields[19]}"  # fields 3 (state) and 22 (starttime)


def _pid_alive(pid: int, process_start: str | None) -> bool:
    """Is the process that started a run still running?  When unsure, say yes."""
    if pid <= 0 or os.name != "posix":  # os.kill(pid, 0) would terminate on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, belongs to another user
    stat = _proc_stat(pid)
    if stat is None:
        return True
    state, start = stat
    if state in ("Z", "X"):  # killed, not yet reaped by its parent
        return False
    return process_start is None or start == process_start


__all__ = ["END_STATUSES", "EVENT_KINDS", "FREE_SPACE_MARGIN_BYTES", "INTERRUPTED_OUTCOME",
           "LOG_LEVELS", "AuditEntry", "CertificateNumberTaken",
           "Event", "Measurement", "Run", "RunRef", "SampleWriter", "Store",
           "StoreError", "StoredCertificate", "StoredResult", "WriterStats",
           "default_store_path"]
