"""Pushing a bench's journal into the lab store, exactly once, through faults.

Each ended run goes over whole, in order: its row, chain, seal, samples (in chunks),
events, results, measurements, audit, certificates with their files and actions.  Each
chunk is one transaction: ``COPY`` into a temporary table, then ``INSERT … ON CONFLICT DO
NOTHING``.  Where fewer rows went in than were sent, the lab's rows are compared with the
sent ones, and any difference stops the sync (``LabConflict``, naming the table and key):
nothing is ever overwritten.  Then the run's chain and seal are verified **on the lab
copy** (through the reader protocol) and its arrival recorded; readers see only arrived
runs, so a half-pushed run never shows, and a crashed push is redone whole, inserting
nothing twice.  Rows added to an arrived run later (an export's audit entry, a certificate
and its actions) and the store's own audit entries follow on each sync.  Last, the bench's
heartbeat: its clock, journal head, newest run, pending runs, and its key's certificate.

The lab's state is the sync's only state: the next sync resumes where one stopped.
"""

from __future__ import annotations

import contextlib
import json
import socket
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from bench import __version__
from bench.errors import LabConflict, UserInputError
from bench.integrity.verification import verify_run
from bench.lab.connection import lab_errors
from bench.lab.journal import Journal
from bench.lab.reader import LabStore, Station, lab_uid
from bench.lab.schema import check_version, column_list, mirror_columns

CHUNK_ROWS = 10_000
# what belongs to one run, in the order it is pushed: (table, the journal's WHERE for run ?)
RUN_PARTS: tuple[tuple[str, str], ...] = (
    ("runs", "id = ?"), ("chain", "run_id = ?"), ("seals", "run_id = ?"),
    ("samples", "run_id = ?"), ("events", "run_id = ?"), ("results", "run_id = ?"),
    ("measurements", "run_id = ?"), ("audit", "run_id = ?"), ("certificates", "run_id = ?"),
    ("certificate_files", "certificate_id IN (SELECT id FROM certificates WHERE run_id = ?)"),
    ("certificate_actions",
     "certificate_id IN (SELECT id FROM certificates WHERE run_id = ?)"))
# rows that arrive after their run (or belong to none): (table, WHERE for the arrived ids)
_ARRIVED = "(SELECT value FROM json_each(?))"
TAIL_PARTS: tuple[tuple[str, str], ...] = (
    ("audit", f"run_id IS NULL OR run_id IN {_ARRIVED}"),
    ("certificates", f"run_id IN {_ARRIVED}"),
    ("certificate_files", "certificate_id IN (SELECT id FROM certificates WHERE run_id IN "
                          f"{_ARRIVED})"),
    ("certificate_actions", "certificate_id IN (SELECT id FROM certificates WHERE run_id "
                            f"IN {_ARRIVED})"))


@dataclass
class SyncReport:
    """What one sync did."""

    arrived: list[tuple[str, str]] = field(default_factory=list)  # (lab uid, chain state)
    rows_sent: int = 0
    rows_inserted: int = 0
    chunks: int = 0
    pending: int = 0  # ended runs still not arrived (none after a sync that returned)
    seconds: float = 0.0


@dataclass(frozen=True)
class BenchKey:
    """The bench key's certificate as the heartbeat reports it (None: no key)."""

    serial: str | None = None
    expiry: str | None = None


# The share of the wall clock a sync may work while the bench records a run: the rest of
# each chunk's time it sleeps.  A sync at full speed, even at nice 19, doubles the p95 of
# the bench's sample commits on a two-core PC (measured on this machine kind: its commits
# are CPU, not disk, with synchronous=NORMAL); at a quarter it adds about a tenth
# (benchmarks/lab_sync.py), and between runs it works at full speed.
RECORDING_DUTY = 0.25


class Sync:
    """One bench's sync into the lab store over one connection (``conn``, not autocommit).

    ``on_chunk(table, rows)`` is called after each committed chunk (progress, and the fault
    tests' hook).  ``duty()`` is the share of the wall clock the sync may work at the
    moment (1: no pause); after each chunk it sleeps for the rest."""

    def __init__(self, journal: Journal, conn: Any, station: Station, url: str, *,
                 chunk_rows: int = CHUNK_ROWS, key: BenchKey | None = None,
                 on_chunk: Callable[[str, int], None] | None = None,
                 duty: Callable[[], float] | None = None) -> None:
        self.journal, self.conn, self.station, self.url = journal, conn, station, url
        self.chunk_rows, self.key = chunk_rows, key or BenchKey()
        self.on_chunk = on_chunk
        self.duty = duty
        self._temp_ready = False

    def once(self) -> SyncReport:
        """Push every ended run not yet arrived, then the later rows and the heartbeat;
        ``LabUnreachable`` when the connection fails (nothing lost: the next sync redoes
        the run it was on), ``LabConflict`` on a difference."""
        try:
            with lab_errors(self.url):
                return self._once()
        except (LabConflict, UserInputError):
            self._rollback()
            raise

    def _rollback(self) -> None:
        with contextlib.suppress(Exception):  # the connection is gone too: nothing to undo
            self.conn.rollback()

    def _once(self) -> SyncReport:
        start, report = time.perf_counter(), SyncReport()
        check_version(self.conn)
        self._prepare()
        arrived = self._arrived()
        self._check_arrived(arrived)
        cursors = {t: self._lab_max(t) for t, _ in TAIL_PARTS}
        for run_id, uid in self.journal.ended_runs():
            if run_id not in arrived:
                state = self.push_run(run_id, uid, report)
                arrived[run_id] = None
                report.arrived.append((lab_uid(self.station.code, uid), state))
        ids = json.dumps(sorted(arrived))
        for table, where in TAIL_PARTS:
            self._push(table, where, (ids,), report, after_id=cursors[table])
        self._heartbeat(len(self.journal.ended_runs()) - len(arrived))
        report.seconds = time.perf_counter() - start
        return report

    def push_run(self, run_id: int, uid: str, report: SyncReport) -> str:
        """Push one ended run whole, verify it on the lab copy, record its arrival; returns
        the chain's state there (sealed, unsealed, none)."""
        for table, where in RUN_PARTS:
            self._push(table, where, (run_id,), report)
        lab = LabStore(self.conn, self.station, arrived_only=False)
        status = verify_run(lab, run_id)
        if status.state == "tampered":
            self._rollback()
            raise LabConflict(f"run {lab_uid(self.station.code, uid)}: its chain does not "
                              f"verify on the lab copy ({status.describe()}); the sync stops "
                              "(compare the lab's rows with the bench's journal)")
        self.conn.execute("INSERT INTO arrivals (store_uid, run_id, state, records, head) "
                          "VALUES (%s, %s, %s, %s, %s) ON CONFLICT DO NOTHING",
                          (self.station.store_uid, run_id, status.state, status.records,
                           status.head))
        self.conn.commit()
        return status.state

    # --- chunks ---------------------------------------------------------------------
    def _prepare(self) -> None:
        """The session's temporary tables, one a mirrored table (emptied at each commit)."""
        if not self._temp_ready:
            for table in mirror_columns():
                self.conn.execute(f"CREATE TEMP TABLE IF NOT EXISTS tmp_{table} (LIKE "
                                  f"{table}) ON COMMIT DELETE ROWS")
            self.conn.commit()
            self._temp_ready = True

    def _push(self, table: str, where: str, args: tuple[Any, ...], report: SyncReport,
              after_id: int = 0) -> None:
        for rows in self.journal.chunks(table, where, args, self.chunk_rows, after_id):
            began = time.perf_counter()
            inserted = self._chunk(table, rows)
            self._pace(time.perf_counter() - began)
            report.chunks += 1
            report.rows_sent += len(rows)
            report.rows_inserted += inserted
            if self.on_chunk is not None:
                self.on_chunk(table, len(rows))

    def _pace(self, worked_s: float) -> None:
        """Sleep so that the chunk just done took no more than ``duty()`` of the time."""
        share = 1.0 if self.duty is None else self.duty()
        if 0.0 < share < 1.0:
            time.sleep(worked_s * (1.0 / share - 1.0))

    def _chunk(self, table: str, rows: list[tuple[Any, ...]]) -> int:
        """One transaction: COPY into the temporary table, insert what is new, and compare
        the rest with what the lab holds."""
        columns = mirror_columns()[table]
        cols = "store_uid, " + column_list(columns)
        uid = uuid.UUID(self.station.store_uid)
        with self.conn.cursor() as cur:
            # binary: no text round trip of each float (bit-exact either way, faster so)
            with cur.copy(f"COPY tmp_{table} ({cols}) FROM STDIN (FORMAT BINARY)") as copy:
                copy.set_types(["uuid", *(c.copy_type for c in columns)])
                for row in rows:
                    copy.write_row((uid, *row))
            cur.execute(f"INSERT INTO {table} ({cols}) SELECT {cols} FROM tmp_{table} "
                        "ON CONFLICT DO NOTHING")
            inserted = cur.rowcount
            if inserted < len(rows):
                self._compare(cur, table)
        self.conn.commit()
        return inserted

    def _compare(self, cur: Any, table: str) -> None:
        """Every sent row the lab did not take must be there, equal; else stop."""
        names = [c.name for c in mirror_columns()[table]]
        t_cols = ", ".join(f't."{n}"' for n in names)
        s_cols = ", ".join(f's."{n}"' for n in names)
        found = cur.execute(
            f"SELECT s.id, t.id IS NULL FROM tmp_{table} s LEFT JOIN {table} t ON "
            f"t.store_uid = s.store_uid AND t.id = s.id WHERE t.id IS NULL OR "
            f"ROW({t_cols}) IS DISTINCT FROM ROW({s_cols}) ORDER BY s.id LIMIT 1").fetchone()
        if found is None:
            return
        row_id, missing = found
        why = "another row holds one of its unique keys" if missing else \
            "the lab store holds a different row under this key"
        self._rollback()
        raise LabConflict(f"{table} (store_uid {self.station.store_uid}, id {row_id}) of "
                          f"station {self.station.code}: {why} (a copied store, or a lab "
                          "row edited); nothing was overwritten and the sync stops")

    # --- lab state -----------------------------------------------------------------------
    def _arrived(self) -> dict[int, str | None]:
        """The arrived runs of this store: their ids and chain heads."""
        rows = self.conn.execute("SELECT run_id, head FROM arrivals WHERE store_uid = %s",
                                 (self.station.store_uid,)).fetchall()
        self.conn.commit()
        return dict(rows)

    def _check_arrived(self, arrived: dict[int, str | None]) -> None:
        """Each arrived run's chain head is the journal's: else the lab holds another
        store's run under this store's uid (a copy that went its own way) or the journal
        was changed after the run arrived."""
        heads = self.journal.chain_heads()
        uids = dict(self.journal.ended_runs())
        for run_id, head in sorted(arrived.items()):
            if heads.get(run_id) != head:
                uid = uids.get(run_id, f"id {run_id}")
                raise LabConflict(
                    f"run {lab_uid(self.station.code, str(uid))} (store_uid "
                    f"{self.station.store_uid}, id {run_id}) of station {self.station.code}: "
                    "the lab's copy ends in another chain head than this journal's (a "
                    "copied store, or a journal changed after the sync); nothing was "
                    "overwritten and the sync stops")

    def _lab_max(self, table: str) -> int:
        [(top,)] = self.conn.execute(f"SELECT coalesce(max(id), 0) FROM {table} WHERE "
                                     "store_uid = %s", (self.station.store_uid,)).fetchall()
        self.conn.commit()
        return int(top)

    def _heartbeat(self, pending: int) -> None:
        audit, last = self.journal.head()
        self.conn.execute(
            "INSERT INTO heartbeats (store_uid, bench_time, journal_head, last_run, pending, "
            "key_serial, key_expiry, software_version) VALUES (%s,%s,%s,%s,%s,%s,%s,%s)",
            (self.station.store_uid, datetime.now(UTC).isoformat(timespec="milliseconds"),
             audit, None if last is None else lab_uid(self.station.code, last), pending,
             self.key.serial, self.key.expiry, __version__))
        self.conn.commit()


def registered_station(conn: Any, store_uid: str, code: str | None) -> Station:
    """This store's station in the lab, refused (one line) when it is not registered, when
    the configuration names another code (a copied store), or without a code."""
    if not code:
        raise UserInputError("[station] code is not set; give the bench its lab code (e.g. "
                             'code = "B2") and register it with `magbench lab register`')
    row = conn.execute("SELECT code, name FROM stations WHERE store_uid = %s",
                       (store_uid,)).fetchone()
    conn.commit()
    if row is None:
        raise UserInputError(f"this store ({store_uid}) is not registered with the lab; run "
                             "`magbench lab register` on this bench first")
    if row[0] != code:
        raise LabConflict(f"this store ({store_uid}) is registered to station {row[0]}, but "
                          f"this bench is configured as {code}: a copied store; nothing was "
                          "synced (give this bench a store of its own)")
    return Station(store_uid, row[0], row[1])


def register(conn: Any, store_uid: str, code: str, name: str) -> bool:
    """Register the store as station ``code`` once; True when it was new, False when it
    was registered so already.  A store registered to another code (a copied store) and a
    code held by another store are refused."""
    cur = conn.execute("INSERT INTO stations (store_uid, code, name, hostname) VALUES "
                       "(%s, %s, %s, %s) ON CONFLICT DO NOTHING",
                       (store_uid, code, name, socket.gethostname()))
    new = cur.rowcount == 1
    by_uid = conn.execute("SELECT code FROM stations WHERE store_uid = %s",
                          (store_uid,)).fetchone()
    by_code = conn.execute("SELECT store_uid::text FROM stations WHERE code = %s",
                           (code,)).fetchone()
    conn.commit()
    if by_uid is not None and by_uid[0] != code:
        raise UserInputError(f"this store ({store_uid}) is already registered to station "
                             f"{by_uid[0]}: a copied store cannot be registered as {code}; "
                             "give this bench a store of its own ([store] path)")
    if by_code is not None and by_code[0] != store_uid:
        raise UserInputError(f"station code {code} is registered to another store "
                             f"({by_code[0]}); choose another [station] code")
    return new


__all__ = ["BenchKey", "Sync", "SyncReport", "register", "registered_station"]
