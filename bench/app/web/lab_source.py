"""What the pages read from the lab store: every station's arrived runs, certificates and
heartbeats, through the reader protocol (``bench.lab.reader.LabStore``) for one run's record,
chain and certificate.

The login is whatever the lab URL gives (``[lab] url`` or ``MAGBENCH_LAB_URL``, no password
in it): the auditor role of issue 26 is the login meant for this, and ``LabSource.connect``
is where its URL is chosen (the seam).  Whatever the login, the session is set read-only
(``default_transaction_read_only``) so these pages cannot write even with a writer's login.
Nightly trends are not mirrored into the lab store: the nightly page over the lab is empty.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from bench.app.web.source import BenchState, Filed
from bench.config import BenchConfig
from bench.errors import UserInputError
from bench.integrity.chain import ChainStatus, Trust
from bench.integrity.keys import KeyStore
from bench.integrity.reader import RunReader
from bench.integrity.verification import verify_run
from bench.lab.certificates import LabCertificates
from bench.lab.reader import LabStore, Station, split_run_key, stations
from bench.store import Run, TrendRow
from bench.store.runs import RunFilter, run_from_row

_RUNS = ("FROM runs r JOIN arrivals a ON a.store_uid = r.store_uid AND a.run_id = r.id "
         "JOIN stations st ON st.store_uid = r.store_uid")
_COUNTED = ("SELECT r.*, st.code AS station_code, (SELECT count(*) FROM samples s WHERE "
            "s.store_uid = r.store_uid AND s.run_id = r.id) AS sample_count ")


def lab_filter(where: RunFilter) -> tuple[str, dict[str, Any]]:
    """``RunFilter.sql`` for the lab store (PostgreSQL, named parameters)."""
    parts, args = ["true"], {}
    for name, clause in (("station", "st.code = %(station)s"),
                         ("procedure", "r.procedure = %(procedure)s"),
                         ("status", "r.status = %(status)s"),
                         ("verdict", "r.verdict = %(verdict)s"),
                         ("sub", "(r.devices::jsonb #>> '{sensor,serial}') = %(sub)s"),
                         ("since", "r.started_at >= %(since)s"),
                         ("until", "r.started_at < %(until)s || 'T99'")):
        value = getattr(where, name)
        if value is not None:
            parts.append(clause)
            args[name] = value
    return " AND ".join(parts), args


class LabSource:
    """The whole lab's record, read only."""

    def __init__(self, conn: Any, label: str, keys: KeyStore | None,
                 reconnect: Callable[[], Any] | None = None) -> None:
        self.conn, self.label, self.keys = conn, label, keys
        self._reconnect = reconnect  # a connection of its own for a long chain check
        self._trust: Trust | None = keys.trust_at if keys is not None and keys.has_ca else None
        self._lock = threading.Lock()  # one connection: one query at a time

    @classmethod
    def connect(cls, config: BenchConfig, keys: KeyStore | None,
                url: str | None = None) -> LabSource:
        """The lab store at ``url`` (else ``MAGBENCH_LAB_URL``, else ``[lab] url``): the
        auditor role's login is given there."""
        from bench.lab.connection import connect, lab_url, redacted
        from bench.lab.schema import check_version

        url = lab_url(config, url)

        def reader() -> Any:
            conn = connect(url, config.lab.timeout_s, autocommit=True)
            conn.execute("SET default_transaction_read_only = on")
            return conn
        conn = reader()
        check_version(conn)
        return cls(conn, f"lab store {redacted(url)}", keys, reader)

    def _locked(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._lock:
            return fn(*args)

    def _rows(self, sql: str, args: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        from psycopg.rows import dict_row

        with self._lock, self.conn.cursor(row_factory=dict_row) as cur:
            return cur.execute(sql, args or {}).fetchall()

    def _stations(self, code: str | None = None) -> list[Station]:
        return self._locked(stations, self.conn, code)

    def stations(self) -> list[str]:
        return [s.code for s in self._stations()]

    def procedures(self) -> list[str]:
        return [r["procedure"] for r in self._rows(
            f"SELECT DISTINCT r.procedure {_RUNS} ORDER BY 1")]

    def find_runs(self, where: RunFilter, offset: int, limit: int
                  ) -> tuple[list[Filed], int]:
        sql, args = lab_filter(where)
        [count] = self._rows(f"SELECT count(*) AS n {_RUNS} WHERE {sql}", args)
        rows = self._rows(f"{_COUNTED} {_RUNS} WHERE {sql} ORDER BY r.started_at DESC, "
                          "st.code, r.id DESC LIMIT %(limit)s OFFSET %(offset)s",
                          {**args, "limit": limit, "offset": offset}) \
            if count["n"] > offset else []
        return [Filed(r["station_code"], run_from_row(r)) for r in rows], int(count["n"])

    def _reader(self, code: str) -> LabCertificates:
        """One station's runs with every certificate on them: the lab-numbered ones (issue
        25) and the legacy ones its journal brought."""
        [station] = self._stations(code)
        return LabCertificates(self.conn, station)

    def run(self, station: str | None, key: str) -> tuple[RunReader, Filed]:
        code, key = split_run_key(f"{station}:{key}" if station else key)
        if code is None:
            codes = self.stations()
            if len(codes) != 1:
                raise UserInputError(f"run {key}: say whose it is, B2:{key} (a uid without "
                                     "a station code is only unique on its bench)")
            code = codes[0]
        reader = self._reader(code)
        return reader, Filed(code, self._locked(reader.get_run, key))

    def integrity(self, reader: RunReader, run: Run) -> ChainStatus:
        """The run's chain and seal, checked on a connection of its own where there is one
        (a long run's check takes seconds; the pages' queries go on meanwhile)."""
        if self._reconnect is None or not isinstance(reader, LabStore):
            return self._locked(verify_run, reader, run, self._trust)
        with self._reconnect() as conn:
            return verify_run(LabStore(conn, reader.station), run, self._trust)

    def certificates(self) -> list[Filed]:
        return [Filed(s.code, c) for s in self._stations()
                for c in self._locked(LabCertificates(self.conn, s).certificates)]

    def _certificate_station(self, number: str) -> str:
        rows = self._rows("SELECT st.code FROM lab_certificates c JOIN stations st ON "
                          "st.store_uid = c.store_uid WHERE c.number = %(n)s", {"n": number}) \
            or self._rows("SELECT st.code FROM certificates c JOIN stations st ON "
                          "st.store_uid = c.store_uid WHERE c.number = %(n)s ORDER BY st.code",
                          {"n": number})
        if not rows:
            raise UserInputError(f"no certificate {number} in the lab store")
        return rows[0]["code"]

    def certificate(self, number: str) -> tuple[RunReader, Filed]:
        code = self._certificate_station(number)
        reader = self._reader(code)
        return reader, Filed(code, self._locked(reader.certificate, number))

    def certificate_file(self, number: str, name: str) -> bytes:
        reader = self._reader(self._certificate_station(number))
        return self._locked(reader.certificate_file, number, name)

    def trends(self) -> list[TrendRow]:
        return []  # not mirrored (module docstring)

    def benches(self) -> list[BenchState]:
        beats = {str(r["store_uid"]): r for r in self._rows(
            "SELECT DISTINCT ON (store_uid) * FROM heartbeats ORDER BY store_uid, t DESC")}
        out = []
        for s in self._stations():
            last = self._rows(f"{_COUNTED} {_RUNS} WHERE r.store_uid = %(s)s ORDER BY "
                              "r.started_at DESC, r.id DESC LIMIT 1", {"s": s.store_uid})
            beat = beats.get(s.store_uid)
            key = "no heartbeat yet" if beat is None else \
                "no bench key: runs are not sealed" if not beat["key_serial"] else \
                f"bench key serial {beat['key_serial']}, valid until {beat['key_expiry']}"
            notes = () if beat is None else (
                f"the bench's clock read {beat['bench_time']} at its last sync; magbench "
                f"{beat['software_version']}",)
            out.append(BenchState(s.code, s.name, s.store_uid,
                                  run_from_row(last[0]) if last else None,
                                  None if beat is None else f"{beat['t']:%Y-%m-%d %H:%M:%S} UTC",
                                  None if beat is None else int(beat["pending"]), key, notes))
        return out

    def close(self) -> None:
        self.conn.close()
