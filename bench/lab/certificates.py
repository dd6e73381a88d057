"""The lab's certificates (issue 25): numbered once for the whole lab, approved from anywhere.

With a lab store, only the lab numbers certificates: under a session advisory lock per
(prefix, year) the number is max + 1 over the lab's own certificates **and** every legacy
certificate (one a bench issued before it joined, pushed by its sync with its store_uid) of
that prefix and year; the certificate is rendered, inserted with its files and audit in one
transaction, and the lock released.  UNIQUE(prefix, year, seq) stays the backstop (the
caller's retry).  The issue date is the server's; the issuing PC's clock offset is recorded.
The lab records the prefix it issues under and refuses a bench configured with another.

``LabBook`` is one station's runs (``LabStore``) with the certificate methods of the
bench's store, so ``certificate issue | approve | amend | withdraw | verify`` run against it
unchanged; each action records the database user beside the approver.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
import time
import zlib
from collections.abc import Iterator
from typing import Any

from bench.errors import UserInputError
from bench.lab.connection import redacted
from bench.lab.reader import LabStore, Station
from bench.store import CertificateNumberTaken
from bench.store.schema import CertificateAction, StoredCertificate

PREFIX_SETTING = "certificate_prefix"
LOCK_WAIT_S = 120  # the longest wait for a series' lock (others render under it, ~1-2 s each)
# the server's clock as the journal writes times (ISO 8601, UTC, milliseconds)
SERVER_NOW = ("to_char(clock_timestamp() AT TIME ZONE 'UTC', "
              "'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"+00:00\"')")


def series_lock_key(prefix: str, year: int) -> tuple[int, int]:
    """The two int4 keys of the (prefix, year) advisory lock (the migration's lock is a
    one-bigint key: another space)."""
    crc = zlib.crc32(f"magbench-certificate:{prefix}".encode())
    return crc - 2**32 if crc >= 2**31 else crc, year


def record_prefix(conn: Any, prefix: str) -> str:
    """The prefix the lab issues under: ``prefix`` if the lab has none yet; a bench
    configured with another is refused (one line)."""
    conn.execute("INSERT INTO lab_settings (name, value) VALUES (%s, %s) ON CONFLICT DO "
                 "NOTHING", (PREFIX_SETTING, prefix))
    [(held,)] = conn.execute("SELECT value FROM lab_settings WHERE name = %s",
                             (PREFIX_SETTING,)).fetchall()
    conn.commit()
    if held != prefix:
        raise UserInputError(f"[laboratory] certificate_prefix is {prefix!r}, but the lab "
                             f"issues its certificates as {held!r}: set certificate_prefix "
                             f'= "{held}" on this bench (nothing was issued)')
    return str(held)


def _pc_clock() -> float:
    """This PC's clock (seconds since the epoch): what the offset is of."""
    return time.time()


def clock_offset_s(conn: Any) -> float:
    """This PC's clock minus the server's, in seconds (read at the round trip's middle)."""
    before = _pc_clock()
    [(server,)] = conn.execute("SELECT extract(epoch FROM clock_timestamp())").fetchall()
    after = _pc_clock()
    conn.commit()
    return (before + after) / 2 - float(server)


def station_of_certificate(conn: Any, number: str) -> Station:
    """The station whose run a lab-numbered certificate rests on (refused when none)."""
    row = conn.execute("SELECT s.store_uid::text, s.code, s.name FROM lab_certificates c "
                       "JOIN stations s ON s.store_uid = c.store_uid WHERE c.number = %s",
                       (number,)).fetchone()
    legacy = [c for (c,) in conn.execute(
        "SELECT s.code FROM certificates c JOIN stations s ON s.store_uid = c.store_uid "
        "WHERE c.number = %s ORDER BY s.code", (number,))] if row is None else []
    conn.commit()
    if legacy:
        raise UserInputError(f"certificate {number} was numbered by station "
                             f"{', '.join(legacy)} before it joined the lab (a legacy "
                             "number, not the lab's): approve, amend or withdraw it on that "
                             "bench, without [lab] url")
    if row is None:
        raise UserInputError(f"no certificate {number} in the lab store; `magbench show RUN "
                             "--station CODE` lists a run's certificates")
    return Station(*row)


class LabCertificates(LabStore):
    """One station's runs and every certificate on them, read: the lab-numbered ones and
    the legacy ones pushed from its journal (the web pages and ``LabBook`` read through
    this; it writes nothing)."""

    def certificate(self, number: str) -> StoredCertificate:
        """A lab-numbered certificate of this station, else a legacy one (pushed from its
        journal: read only here; its id negative, so that it is never taken for a lab
        row)."""
        rows = self._query("SELECT * FROM lab_certificates WHERE store_uid = %(s)s AND "
                           "number = %(n)s", {"n": number})
        if rows:
            return self._lab_certificate(rows[0])
        return _legacy(LabStore.certificate(self, number))

    def certificates(self, run: Any = None) -> list[StoredCertificate]:
        """The legacy certificates (oldest first), then the lab's."""
        legacy = [_legacy(c) for c in LabStore.certificates(self, run)]
        where = "" if run is None else "AND run_id = %(r)s"
        rows = self._query(f"SELECT * FROM lab_certificates WHERE store_uid = %(s)s {where} "
                           "ORDER BY id", {} if run is None else {"r": self._id(run)})
        return legacy + [self._lab_certificate(r) for r in rows]

    @staticmethod
    def numbered_by(cert: StoredCertificate) -> str:
        """``lab`` (lab-wide numbers) or ``bench`` (a legacy number, unique per station)."""
        return "lab" if cert.id > 0 else "bench"

    def certificate_file(self, number: str, name: str) -> bytes:
        cert = self.certificate(number)
        table, key = ("lab_certificate_files", "certificate_id = %(c)s") if cert.id > 0 else \
            ("certificate_files", "store_uid = %(s)s AND certificate_id = %(c)s")
        rows = self._tuples(f"SELECT content FROM {table} WHERE {key} AND name = %(f)s",
                            {"c": abs(cert.id), "f": name})
        if not rows:
            raise UserInputError(f"certificate {number} has no file {name!r}; it has "
                                 f"{', '.join(cert.files)}")
        return bytes(rows[0][0])

    def _lab_certificate(self, r: dict[str, Any]) -> StoredCertificate:
        args = {"c": r["id"]}
        files = dict(self._tuples("SELECT name, sha256 FROM lab_certificate_files WHERE "
                                  "certificate_id = %(c)s ORDER BY id", args))
        actions = tuple(
            CertificateAction(a["id"], a["action"], a["t"], a["actor"], a["reason"],
                              None if a["data"] is None else json.loads(a["data"]))
            for a in self._query("SELECT * FROM lab_certificate_actions WHERE "
                                 "certificate_id = %(c)s ORDER BY id", args))
        return StoredCertificate(r["id"], r["number"], r["run_id"], r["issued_at"],
                                 r["issued_by"], json.loads(r["document"]), files,
                                 r["replaces"], actions)

    def lab_record(self, cert: StoredCertificate) -> dict[str, Any]:
        """What the lab adds to a certificate it numbered (nothing for a legacy one): the
        database user of its issue and of each action, the issuing PC's clock and offset."""
        if cert.id < 0:
            return {}
        [row] = self._query("SELECT db_user, bench_time, clock_offset_s FROM lab_certificates "
                            "WHERE id = %(c)s", {"c": cert.id})
        users = dict(self._tuples("SELECT id, db_user FROM lab_certificate_actions WHERE "
                                  "certificate_id = %(c)s", {"c": cert.id}))
        return {**row, "action_db_users": [users[a.id] for a in cert.actions]}


class LabBook(LabCertificates):
    """One station's runs and the lab's certificates on them (the bench store's certificate
    methods), over a connection that is not autocommit."""

    def __init__(self, conn: Any, station: Station, url: str, actor: str) -> None:
        super().__init__(conn, station)
        self.path = f"the lab store ({redacted(url)})"  # for messages, as a Store's path
        self.actor = actor
        self.offset_s = clock_offset_s(conn)
        self.last_wait_s = 0.0  # how long the last numbering waited for its lock

    def server_now(self) -> dt.datetime:
        """The server's clock (UTC): a certificate's issue date, an approval's time."""
        [(now,)] = self.conn.execute("SELECT clock_timestamp()").fetchall()
        self.conn.commit()
        return now.astimezone(dt.UTC)

    def server_today(self) -> str:
        return self.server_now().date().isoformat()

    # --- numbering ----------------------------------------------------------------------
    @contextlib.contextmanager
    def numbering(self, prefix: str, year: int) -> Iterator[None]:
        """Hold the (prefix, year) advisory lock (a session lock: it goes with the
        connection if this process dies) while the number is read and the certificate
        rendered and inserted; refused (one line) after ``LOCK_WAIT_S`` of waiting."""
        import psycopg

        record_prefix(self.conn, prefix)
        start = time.perf_counter()
        try:
            self.conn.execute(f"SET LOCAL lock_timeout = '{LOCK_WAIT_S}s'")
            self.conn.execute("SELECT pg_advisory_lock(%s, %s)", series_lock_key(prefix, year))
            self.conn.commit()
        except psycopg.errors.LockNotAvailable:
            self.conn.rollback()
            raise UserInputError(f"the lab's numbering of {prefix} {year} has been held by "
                                 f"another issue for {LOCK_WAIT_S} s (a bench stuck while "
                                 "rendering?); nothing was issued; try again") from None
        self.last_wait_s = time.perf_counter() - start
        try:
            yield
        finally:
            with contextlib.suppress(Exception):  # a lost connection took the lock with it
                self.conn.rollback()
                self.conn.execute("SELECT pg_advisory_unlock(%s, %s)",
                                  series_lock_key(prefix, year))
                self.conn.commit()

    def next_certificate_number(self, prefix: str, year: int) -> str:
        """max + 1 over the lab's certificates and every legacy one of the series."""
        [(seq,)] = self.conn.execute(
            "SELECT greatest((SELECT max(seq) FROM lab_certificates WHERE prefix = %(p)s AND "
            "year = %(y)s), (SELECT max(seq) FROM certificates WHERE prefix = %(p)s AND "
            "year = %(y)s), 0)", {"p": prefix, "y": year}).fetchall()
        return f"{prefix}-{year:04d}-{int(seq) + 1:04d}"

    # --- writing -------------------------------------------------------------------------
    def add_certificate(self, number: str, run: Any, document: dict[str, Any],
                        files: dict[str, bytes], *, replaces: str | None = None,
                        reason: str | None = None) -> StoredCertificate:
        """Insert the certificate, its files and audit (and the replaced one's ``amend``)
        in one transaction; ``CertificateNumberTaken`` when the backstop fires."""
        import psycopg

        prefix, year, seq = number.rsplit("-", 2)
        old = None if replaces is None else self.certificate(replaces)
        run_id = self._id(run)
        bench_time = dt.datetime.fromtimestamp(_pc_clock(), dt.UTC).isoformat(
            timespec="milliseconds")
        try:
            [(cert_id,)] = self.conn.execute(
                "INSERT INTO lab_certificates (number, prefix, year, seq, store_uid, run_id, "
                f"issued_at, issued_by, bench_time, clock_offset_s, document, replaces) "
                f"VALUES (%s,%s,%s,%s,%s,%s,{SERVER_NOW},%s,%s,%s,%s,%s) RETURNING id",
                (number, prefix, int(year), int(seq), self._uid, run_id, self.actor,
                 bench_time, self.offset_s, json.dumps(document), replaces)).fetchall()
            self._add_files(cert_id, files)
            self._audit("certificate.issue", run_id,
                        {"number": number, "files": sorted(files), "replaces": replaces,
                         "clock_offset_s": round(self.offset_s, 3),
                         "lock_wait_s": round(self.last_wait_s, 3)})
            if old is not None:
                self._add_action(old, "amend", reason, {"replaced_by": number}, self.actor)
            self.conn.commit()
        except psycopg.errors.UniqueViolation as exc:
            self.conn.rollback()
            if exc.diag.table_name == "lab_certificates":
                raise CertificateNumberTaken(number) from None
            raise UserInputError(f"certificate {replaces} was amended meanwhile (by "
                                 "another user); nothing was issued") from None
        except BaseException:
            self.conn.rollback()
            raise
        return self.certificate(number)

    def add_certificate_action(self, number: str, action: str, reason: str | None = None,
                               data: Any = None, files: dict[str, bytes] | None = None,
                               actor: str | None = None) -> StoredCertificate:
        import psycopg

        cert = self.certificate(number)
        if cert.id < 0:
            raise UserInputError(f"certificate {number} was issued by station "
                                 f"{self.station.code} before it joined the lab; "
                                 f"{action} it on that bench")
        try:
            self._add_action(cert, action, reason, data, actor or self.actor)
            self._add_files(cert.id, files or {})
            self.conn.commit()
        except psycopg.errors.UniqueViolation:
            self.conn.rollback()
            raise UserInputError(f"certificate {number}: {action} was recorded meanwhile "
                                 "by another user; nothing was changed") from None
        except BaseException:
            self.conn.rollback()
            raise
        return self.certificate(number)

    def _add_action(self, cert: StoredCertificate, action: str, reason: str | None,
                    data: Any, actor: str) -> None:
        self.conn.execute(
            "INSERT INTO lab_certificate_actions (certificate_id, action, t, actor, reason, "
            f"data) VALUES (%s, %s, {SERVER_NOW}, %s, %s, %s)",
            (cert.id, action, actor, reason, None if data is None else json.dumps(data)))
        self._audit(f"certificate.{action}", cert.run_id,
                    {"number": cert.number, "reason": reason}, actor)

    def _add_files(self, cert_id: int, files: dict[str, bytes]) -> None:
        with self.conn.cursor() as cur:
            cur.executemany("INSERT INTO lab_certificate_files (certificate_id, name, sha256, "
                            "content) VALUES (%s, %s, %s, %s)",
                            [(cert_id, name, hashlib.sha256(data).hexdigest(), data)
                             for name, data in files.items()])

    def _audit(self, action: str, run_id: int | None, data: Any,
               actor: str | None = None) -> None:
        self.conn.execute("INSERT INTO lab_audit (action, actor, store_uid, run_id, data) "
                          "VALUES (%s, %s, %s, %s, %s)",
                          (action, actor or self.actor, self._uid, run_id, json.dumps(data)))

def _legacy(cert: StoredCertificate) -> StoredCertificate:
    """A certificate of the mirrored journal, its id negated: never taken for a lab row."""
    return dataclasses.replace(cert, id=-cert.id)
