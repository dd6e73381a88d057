"""The lab store read back: one bench's runs (``LabStore``, the ``RunReader`` protocol, so
``verify_run``, ``show`` and the certificate code read it as they read the journal) and the
whole lab's (``lab_runs``).  Readers see only arrived runs (pushed whole, chain and seal
verified on the lab copy); the sync's own check reads a run before its arrival."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from bench.config import RUN_UID_PATTERN, STATION_CODE_PATTERN
from bench.errors import UserInputError
from bench.integrity.chain import COVERED_COLUMNS, WHOLLY_CHAINED, ChainRecord, Seal, content_digest
from bench.integrity.verification import uncovered
from bench.lab.schema import column_list
from bench.ports import Sample
from bench.reference.samples import SampleSet
from bench.store.run_data import measurement_from_row, result_from_row
from bench.store.runs import run_from_row
from bench.store.samples import SAMPLE_COLUMNS, SAMPLE_SET_COLUMNS, sample_list, sample_set
from bench.store.schema import (
    CertificateAction,
    Event,
    Run,
    RunRef,
    StoredCertificate,
    StoredMeasurement,
    StoredResult,
)

_CODED = re.compile(rf"^R-[0-9]{{8}}-({STATION_CODE_PATTERN})-[0-9]{{4,}}$")
_PREFIXED = re.compile(rf"^({STATION_CODE_PATTERN}):({RUN_UID_PATTERN})$")


@dataclass(frozen=True)
class Station:
    store_uid: str
    code: str
    name: str


def lab_uid(code: str, uid: str) -> str:
    """A run's uid as the lab shows it: ``R-…-B2-NNNN`` as is, an older ``R-…-NNNN`` of
    station B2 as ``B2:R-…-NNNN`` (unique across the lab either way)."""
    return uid if _CODED.match(uid) else f"{code}:{uid}"


def split_run_key(key: str) -> tuple[str | None, str]:
    """(station code or None, the run's key in its store) of ``B2:R-…``, ``R-…-B2-NNNN``, or
    a plain uid or id (whose station must then be given)."""
    key = key.strip().upper()
    m = _PREFIXED.match(key)
    if m:
        return m.group(1), m.group(2)
    m = _CODED.match(key)
    return (m.group(1) if m else None), key


def stations(conn: Any, code: str | None = None) -> list[Station]:
    """The registered stations (``code``: that one, refused when unknown)."""
    rows = conn.execute("SELECT store_uid::text, code, name FROM stations WHERE "
                        "%(code)s::text IS NULL OR code = %(code)s ORDER BY code",
                        {"code": code}).fetchall()
    if code is not None and not rows:
        raise UserInputError(f"no station {code} in the lab store; `magbench runs --station "
                             "all` lists every station's runs")
    return [Station(*r) for r in rows]


_RUN_SQL = ("SELECT r.*, (SELECT count(*) FROM samples s WHERE s.store_uid = r.store_uid "
            "AND s.run_id = r.id) AS sample_count, a.arrived_at FROM runs r "
            "{join} arrivals a ON a.store_uid = r.store_uid AND a.run_id = r.id")


def lab_runs(conn: Any, code: str | None, limit: int) -> list[tuple[Station, Run, Any]]:
    """The newest ``limit`` arrived runs of one station or (None) every station, newest
    first by start time: (station, run, arrival time)."""
    sql = (_RUN_SQL.format(join="JOIN") + " JOIN stations st ON st.store_uid = r.store_uid "
           "WHERE %(code)s::text IS NULL OR st.code = %(code)s "
           "ORDER BY r.started_at DESC, st.code, r.id DESC LIMIT %(limit)s")
    stations_by_uid = {s.store_uid: s for s in stations(conn, code)}
    with conn.cursor(row_factory=_dict_row()) as cur:
        rows = cur.execute(sql, {"code": code, "limit": limit}).fetchall()
    return [(stations_by_uid[str(r["store_uid"])], run_from_row(r), r["arrived_at"])
            for r in rows]


def _dict_row() -> Any:
    from psycopg.rows import dict_row

    return dict_row


class LabStore:
    """One bench's runs in the lab store, read only (the ``RunReader`` protocol)."""

    read_only = True

    def __init__(self, conn: Any, station: Station, *, arrived_only: bool = True) -> None:
        self.conn, self.station = conn, station
        self._uid = station.store_uid
        self.arrived_only = arrived_only
        self.notes: list[str] = []

    def _query(self, sql: str, args: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        with self.conn.cursor(row_factory=_dict_row()) as cur:
            return cur.execute(sql, {"s": self._uid, **(args or {})}).fetchall()

    def _tuples(self, sql: str, args: dict[str, Any] | None = None, *,
                binary: bool = False) -> list[tuple[Any, ...]]:
        with self.conn.cursor(binary=binary) as cur:
            return cur.execute(sql, {"s": self._uid, **(args or {})}).fetchall()

    def store_uid(self) -> str:
        return self._uid

    synced = True  # every run a reader sees here has arrived

    # --- runs ---------------------------------------------------------------------
    def _runs(self, where: str, args: dict[str, Any], tail: str = "") -> list[Run]:
        join = "JOIN" if self.arrived_only else "LEFT JOIN"
        return [run_from_row(r) for r in self._query(
            _RUN_SQL.format(join=join) + f" WHERE r.store_uid = %(s)s AND {where} {tail}",
            args)]

    def get_run(self, key: Any) -> Run:
        """A run by id, uid or ``B2:uid`` (this station's); only arrived runs."""
        if isinstance(key, RunRef | Run):
            key = key.id
        if isinstance(key, str):
            code, key = split_run_key(key)
            if code is not None and code != self.station.code:
                raise UserInputError(f"run {key} is station {code}'s, not "
                                     f"{self.station.code}'s")
            if key.isdigit():
                key = int(key)
        if isinstance(key, int) and -2**63 <= key < 2**63:
            runs = self._runs("r.id = %(k)s", {"k": key})
        else:
            runs = [] if isinstance(key, int) else self._runs("r.uid = %(k)s", {"k": key})
        if not runs:
            raise UserInputError(f"no run {key} of station {self.station.code} in the lab "
                                 "store (not synced yet?); `magbench runs --station "
                                 f"{self.station.code}` lists them")
        return runs[0]

    def list_runs(self, limit: int = 50) -> list[Run]:
        return self._runs("true", {"limit": limit}, "ORDER BY r.id DESC LIMIT %(limit)s")

    def _id(self, run: Any) -> int:
        return run.id if isinstance(run, RunRef | Run) else self.get_run(run).id

    def segments(self, run: Any) -> list[str]:
        return [r[0] for r in self._tuples(
            "SELECT segment FROM samples WHERE store_uid = %(s)s AND run_id = %(r)s AND "
            "segment IS NOT NULL GROUP BY segment ORDER BY min(id)", {"r": self._id(run)})]

    def _sample_query(self, columns: str, run: Any, segments: str | Sequence[str] | None,
                      stride: int = 1) -> list[tuple[Any, ...]]:
        wanted = None if segments is None else \
            [segments] if isinstance(segments, str) else list(segments)
        return self._tuples(f"SELECT {columns} FROM samples WHERE store_uid = %(s)s AND "
                            "run_id = %(r)s AND (%(any)s OR segment = ANY(%(seg)s)) AND "
                            "id %% %(stride)s = 0 ORDER BY id",
                            {"r": self._id(run), "any": wanted is None, "seg": wanted or [],
                             "stride": max(1, stride)}, binary=True)

    def samples(self, run: Any, segments: str | Sequence[str] | None = None, *,
                stride: int = 1) -> SampleSet:
        """The run's samples as the journal gives them (``Store.samples``)."""
        return sample_set(self._sample_query(SAMPLE_SET_COLUMNS, run, segments, stride))

    def sample_rows(self, run: Any, segments: str | Sequence[str] | None = None, *,
                    stride: int = 1) -> list[Sample]:
        return sample_list(self._sample_query(SAMPLE_COLUMNS, run, segments, stride))

    def certificate(self, number: str) -> StoredCertificate:
        rows = self._query("SELECT * FROM certificates WHERE store_uid = %(s)s AND number = "
                           "%(n)s", {"n": number})
        if not rows:
            raise UserInputError(f"no certificate {number} of station {self.station.code} in "
                                 "the lab store")
        return self._certificate(rows[0])

    def _of_run(self, table: str, run: Any, extra: str = "",
                args: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        return self._query(f"SELECT * FROM {table} WHERE store_uid = %(s)s AND run_id = %(r)s "
                           f"{extra} ORDER BY id", {"r": self._id(run), **(args or {})})

    def results(self, run: Any) -> list[StoredResult]:
        return [result_from_row(r) for r in self._of_run("results", run)]

    def measurements(self, run: Any) -> list[StoredMeasurement]:
        return [measurement_from_row(r) for r in self._of_run("measurements", run)]

    def events(self, run: Any, kind: str | None = None) -> list[Event]:
        rows = self._of_run("events", run, "AND (%(k)s::text IS NULL OR kind = %(k)s)",
                            {"k": kind})
        return [Event(r["id"], r["run_id"], r["t"], r["kind"], r["level"], r["message"],
                      None if r["data"] is None else json.loads(r["data"])) for r in rows]

    def certificates(self, run: Any = None) -> list[StoredCertificate]:
        rows = self._of_run("certificates", run) if run is not None else self._query(
            "SELECT * FROM certificates WHERE store_uid = %(s)s ORDER BY id")
        return [self._certificate(r) for r in rows]

    def _certificate(self, r: dict[str, Any]) -> StoredCertificate:
        args = {"c": r["id"]}
        files = dict(self._tuples("SELECT name, sha256 FROM certificate_files WHERE "
                                  "store_uid = %(s)s AND certificate_id = %(c)s ORDER BY id",
                                  args))
        actions = tuple(CertificateAction(a["id"], a["action"], a["t"], a["actor"],
                                          a["reason"], _load(a["data"]))
                        for a in self._query("SELECT * FROM certificate_actions WHERE "
                                             "store_uid = %(s)s AND certificate_id = %(c)s "
                                             "ORDER BY id", args))
        return StoredCertificate(r["id"], r["number"], r["run_id"], r["issued_at"],
                                 r["issued_by"], json.loads(r["document"]), files,
                                 r["replaces"], actions)

    # --- the chain (StoredChain) ----------------------------------------------------
    def chain_records(self, run: Any) -> list[ChainRecord]:
        return [ChainRecord(r[0], json.loads(r[1]), r[2], r[3]) for r in self._tuples(
            "SELECT n, covers, content_sha256, digest FROM chain WHERE store_uid = %(s)s "
            "AND run_id = %(r)s ORDER BY n", {"r": self._id(run)})]

    def _covered_rows(self, run_id: int, covers: dict[str, Any]
                      ) -> Iterator[tuple[str, Sequence[Any]]]:
        for name, (first, last) in covers.items():
            table, columns = COVERED_COLUMNS[name]
            owner = "id" if table == "runs" else "run_id"
            for row in self._tuples(f"SELECT {column_list(columns)} FROM {table} WHERE "
                                    "store_uid = %(s)s AND id BETWEEN %(a)s AND %(b)s AND "
                                    f"{owner} = %(r)s ORDER BY id",
                                    {"a": first, "b": last, "r": run_id}, binary=True):
                yield name, row

    def chained_content(self, run: Any, covers: dict[str, Any]) -> str:
        """The digest of the rows a record covers, recomputed from the lab copy."""
        return content_digest(list(self._covered_rows(self._id(run), covers)))

    def unchained_rows(self, run: Any, records: Sequence[ChainRecord]) -> dict[str, int]:
        run_id, stray = self._id(run), {}
        for table in WHOLLY_CHAINED:
            n = uncovered([i for (i,) in self._tuples(
                f"SELECT id FROM {table} WHERE store_uid = %(s)s AND run_id = %(r)s",
                {"r": run_id})], [r.covers[table] for r in records if table in r.covers])
            if n:
                stray[table] = n
        return stray

    def seal(self, run: Any) -> Seal | None:
        found = self.get_run(run) if not isinstance(run, Run) else run
        rows = self._query("SELECT * FROM seals WHERE store_uid = %(s)s AND run_id = %(r)s",
                           {"r": found.id})
        if not rows:
            return None
        r = rows[0]
        return Seal(found.uid, r["n"], r["head"], r["signer"], r["certificate"],
                    bytes(r["signature"]), r["sealed_at"])

    def predates_chains(self, run: Any) -> bool:
        """A run with no chain before any run of its store had one (journal before v4)."""
        rows = self._tuples("SELECT min(run_id) FROM chain WHERE store_uid = %(s)s")
        first = rows[0][0]
        return first is None or self._id(run) < first


def _load(text: str | None) -> Any:
    return None if text is None else json.loads(text)
