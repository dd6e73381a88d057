"""The run store's schema and its migrations (used by ``bench.store``).

The schema version is SQLite's ``PRAGMA user_version``; ``MIGRATIONS[i]`` takes a database
from version i to i + 1.  ``migrate`` applies the missing steps in one ``BEGIN IMMEDIATE``
transaction, so an interrupted upgrade leaves the old version intact, and two processes
opening a fresh store at once do not both create it.  A database newer than this code is
refused rather than guessed at.  A step is a tuple of single SQL statements (not a script:
``executescript`` would commit the transaction half way).

Records are append-only (architecture: runs are written as they happen): triggers refuse
UPDATE and DELETE on samples, events, results, measurements and audit, and any change to a
run that has ended.  JSON columns hold UTF-8 text; timestamps are UTC ISO 8601 text.

The record types at the end are the rows as ``bench.store`` hands them back.
"""

from __future__ import annotations

import math
import sqlite3
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.errors import UserInputError
from bench.outcomes import (
    MEASUREMENT_VERDICTS,
    RUN_STATUSES,
    RUN_VERDICTS,
    Measurement,
    run_state,
)

if TYPE_CHECKING:
    from bench.calibration.api import CalibrationResult

APPLICATION_ID = 0x4D47424E  # "MGBN": marks the file as a magbench store (PRAGMA application_id)


@dataclass(frozen=True)
class Migration:
    version: int  # the version the database has after this step
    description: str
    statements: tuple[str, ...]


def _append_only(table: str) -> tuple[str, ...]:
    return tuple(
        f"CREATE TRIGGER {table}_no_{op.lower()} BEFORE {op} ON {table} "
        f"BEGIN SELECT RAISE(ABORT, '{table} are append-only'); END"
        for op in ("UPDATE", "DELETE"))


def _sql_list(values: tuple[str, ...]) -> str:
    return ", ".join(f"'{v}'" for v in values)


_STATUS_LIST = _sql_list(RUN_STATUSES)

V1 = Migration(1, "runs, samples, events (and log lines), results, measurements, audit", (
    f"""CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        uid TEXT NOT NULL UNIQUE,              -- R-YYYYMMDD-NNNN (UTC date, count that day)
        procedure TEXT NOT NULL,
        procedure_version TEXT NOT NULL,
        parameters TEXT NOT NULL,              -- JSON
        bench_config TEXT NOT NULL,            -- JSON snapshot of the bench configuration
        devices TEXT NOT NULL,                 -- JSON identities (serials, firmware, maps)
        operator TEXT NOT NULL,
        software_version TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ({_STATUS_LIST})),
        outcome TEXT,                          -- why it ended
        started_at TEXT NOT NULL,
        ended_at TEXT,
        pid INTEGER NOT NULL,
        hostname TEXT NOT NULL,
        process_start TEXT                     -- boot id + start tick: tells a reused pid
    )""",
    """CREATE TABLE samples (
        id INTEGER PRIMARY KEY,                -- arrival order
        run_id INTEGER NOT NULL REFERENCES runs(id),
        seq INTEGER,                           -- device sequence number (wraps at 2**32)
        t_host_s REAL NOT NULL,
        t_device_s REAL NOT NULL,
        gx REAL NOT NULL, gy REAL NOT NULL, gz REAL NOT NULL,   -- m/s², sensor axes
        mx REAL NOT NULL, my REAL NOT NULL, mz REAL NOT NULL,   -- µT, raw
        temp_c REAL, outer_deg REAL, inner_deg REAL,
        segment TEXT,                          -- e.g. 'rev 2', 'tilt 30 roll 90'
        flags INTEGER NOT NULL DEFAULT 0       -- bit mask owned by the acquisition
    )""",
    "CREATE INDEX samples_run_time ON samples(run_id, t_device_s)",
    """CREATE TABLE events (
        id INTEGER PRIMARY KEY,
        run_id INTEGER NOT NULL REFERENCES runs(id),
        t TEXT NOT NULL,
        kind TEXT NOT NULL,                    -- step, prompt, answer, fault, ... , log
        level TEXT,                            -- log lines only: debug, info, warning, ...
        message TEXT NOT NULL,
        data TEXT                              -- JSON or NULL
    )""",
    "CREATE INDEX events_run ON events(run_id)",
    """CREATE TABLE results (
        id INTEGER PRIMARY KEY,
        run_id INTEGER NOT NULL REFERENCES runs(id),
        method TEXT NOT NULL,
        model TEXT NOT NULL,
        K TEXT NOT NULL,                       -- JSON 3×3
        b TEXT NOT NULL,                       -- JSON 3, µT
        field_ref_uT REAL NOT NULL,
        dip_ref_deg REAL NOT NULL,
        metrics TEXT NOT NULL,                 -- JSON
        observability TEXT NOT NULL,           -- JSON: Observability.to_dict() + rotation_axis
        history TEXT,                          -- JSON list of floats or NULL
        notes TEXT NOT NULL,                   -- JSON list of strings
        runtime_s REAL NOT NULL,
        evaluations INTEGER NOT NULL,
        seed INTEGER,
        created_at TEXT NOT NULL
    )""",
    "CREATE INDEX results_run ON results(run_id)",
    f"""CREATE TABLE measurements (
        id INTEGER PRIMARY KEY,
        run_id INTEGER NOT NULL REFERENCES runs(id),
        name TEXT NOT NULL,
        value REAL NOT NULL,
        unit TEXT NOT NULL,
        low REAL,                              -- NULL: no lower limit
        high REAL,                             -- NULL: no upper limit
        verdict TEXT NOT NULL CHECK (verdict IN ({_sql_list(MEASUREMENT_VERDICTS)})),
        station TEXT,
        t TEXT NOT NULL
    )""",
    "CREATE INDEX measurements_run ON measurements(run_id)",
    """CREATE TABLE audit (
        id INTEGER PRIMARY KEY,
        t TEXT NOT NULL,
        actor TEXT NOT NULL,
        action TEXT NOT NULL,                  -- run.start, run.end, result.add, export.csv ...
        run_id INTEGER REFERENCES runs(id),
        detail TEXT                            -- JSON or NULL
    )""",
    "CREATE INDEX audit_run ON audit(run_id)",
    *(s for t in ("samples", "events", "results", "measurements", "audit")
      for s in _append_only(t)),
    "CREATE TRIGGER runs_ended_no_update BEFORE UPDATE ON runs WHEN OLD.status <> 'running' "
    "BEGIN SELECT RAISE(ABORT, 'an ended run cannot be changed'); END",
    "CREATE TRIGGER runs_no_delete BEFORE DELETE ON runs "
    "BEGIN SELECT RAISE(ABORT, 'runs are append-only'); END",
))

V2 = Migration(2, "run verdict and station; each sample's pairing time bound; result "
               "details (warnings, outliers, bound hits, thermal model)", (
    f"ALTER TABLE runs ADD COLUMN verdict TEXT CHECK (verdict IN ({_sql_list(RUN_VERDICTS)}))",
    "ALTER TABLE runs ADD COLUMN station TEXT",
    "ALTER TABLE samples ADD COLUMN pair_bound_s REAL",  # NULL: not paired
    # warnings, outliers, bound hits and the thermal model of a result (JSON; NULL before)
    "ALTER TABLE results ADD COLUMN details TEXT",
))

V3 = Migration(3, "calibration certificates: the number, the as-left run, the content as "
               "issued, and each file's bytes", (
    """CREATE TABLE certificates (
        id INTEGER PRIMARY KEY,
        number TEXT NOT NULL UNIQUE,           -- PREFIX-YYYY-NNNN
        prefix TEXT NOT NULL,
        year INTEGER NOT NULL,
        seq INTEGER NOT NULL,                  -- NNNN: per prefix and year, from 1
        run_id INTEGER NOT NULL REFERENCES runs(id),   -- the as-left verification
        issued_at TEXT NOT NULL,
        issued_by TEXT NOT NULL,
        document TEXT NOT NULL,                -- JSON: Certificate.to_dict(), as issued
        UNIQUE (prefix, year, seq)
    )""",
    "CREATE INDEX certificates_run ON certificates(run_id)",
    """CREATE TABLE certificate_files (
        id INTEGER PRIMARY KEY,
        certificate_id INTEGER NOT NULL REFERENCES certificates(id),
        name TEXT NOT NULL,                    -- e.g. MBL-2026-0001.pdf
        sha256 TEXT NOT NULL,
        content BLOB NOT NULL,
        UNIQUE (certificate_id, name)
    )""",
    *(s for t in ("certificates", "certificate_files") for s in _append_only(t)),
))

V4 = Migration(4, "tamper evidence: the runs' digest chains and seals; approvals, amendments "
               "and withdrawals of certificates; the nightly campaign's trend table", (
    """CREATE TABLE chain (
        id INTEGER PRIMARY KEY,                -- commit order
        run_id INTEGER NOT NULL REFERENCES runs(id),
        n INTEGER NOT NULL,                    -- the run's record number, from 1
        covers TEXT NOT NULL,                  -- JSON {table: [first id, last id]}
        content_sha256 TEXT NOT NULL,          -- of the covered rows (bench.chain)
        digest TEXT NOT NULL,                  -- sha256(previous digest, n, content)
        UNIQUE (run_id, n)
    )""",
    """CREATE TABLE seals (
        id INTEGER PRIMARY KEY,
        run_id INTEGER NOT NULL UNIQUE REFERENCES runs(id),
        n INTEGER NOT NULL,                    -- the record the seal covers up to (the last)
        head TEXT NOT NULL,                    -- that record's digest
        signer TEXT NOT NULL,                  -- the bench certificate's CN
        certificate TEXT NOT NULL,             -- its PEM, to verify without the keys folder
        signature BLOB NOT NULL,               -- ECDSA P-256 SHA-256 over bench.chain.seal_message
        sealed_at TEXT NOT NULL
    )""",
    "ALTER TABLE certificates ADD COLUMN replaces TEXT",  # the number an amendment replaces
    """CREATE TABLE certificate_actions (
        id INTEGER PRIMARY KEY,
        certificate_id INTEGER NOT NULL REFERENCES certificates(id),
        action TEXT NOT NULL CHECK (action IN ('approve', 'amend', 'withdraw')),
        t TEXT NOT NULL,
        actor TEXT NOT NULL,
        reason TEXT,
        data TEXT,                             -- JSON or NULL
        UNIQUE (certificate_id, action)        -- each happens to a certificate once
    )""",
    """CREATE TABLE trends (
        id INTEGER PRIMARY KEY,
        night TEXT NOT NULL,                   -- the campaign's start, UTC ISO 8601
        campaign TEXT NOT NULL,                -- the campaign's id
        case_id TEXT NOT NULL,                 -- scenario/procedure/method/seed
        metric TEXT NOT NULL,
        value REAL,                            -- NULL: not a number (nan)
        unit TEXT,
        better TEXT NOT NULL CHECK (better IN ('lower', 'higher')),
        software_version TEXT NOT NULL,
        git_sha TEXT,
        t TEXT NOT NULL
    )""",
    "CREATE INDEX trends_case_metric ON trends(case_id, metric, night)",
    *(s for t in ("chain", "seals", "certificate_actions", "trends") for s in _append_only(t)),
))

# a uuid4 in SQL (the migration is plain statements): 122 random bits, version 4, variant 1
_UUID4 = ("lower(hex(randomblob(4)) || '-' || hex(randomblob(2)) || '-4' || "
          "substr(hex(randomblob(2)), 2) || '-' || substr('89ab', 1 + abs(random()) % 4, 1) ||"
          " substr(hex(randomblob(2)), 2) || '-' || hex(randomblob(6)))")

V5 = Migration(5, "the store's identity: a uuid4 made once, which keys its rows in the lab "
               "store (a copy of the file keeps it, and the lab refuses the copy)", (
    """CREATE TABLE store_identity (
        id INTEGER PRIMARY KEY CHECK (id = 1), -- one row
        store_uid TEXT NOT NULL,
        created_at TEXT NOT NULL
    )""",
    f"INSERT INTO store_identity (id, store_uid, created_at) VALUES (1, {_UUID4}, "
    "strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))",
    *_append_only("store_identity"),
))

V6 = Migration(6, "indexes for reading a long history (the web pages): a run's segments, "
               "and the runs by start, procedure, status, verdict, station and sub", (
    "CREATE INDEX samples_run_segment ON samples(run_id, segment)",
    "CREATE INDEX runs_started ON runs(started_at)",
    "CREATE INDEX runs_procedure ON runs(procedure)",
    # the expressions of bench.store.runs.STATION_CODE_SQL and SENSOR_SERIAL_SQL
    "CREATE INDEX runs_station_code ON runs(json_extract(bench_config, '$.station.code'))",
    "CREATE INDEX runs_sensor_serial ON runs(json_extract(devices, '$.sensor.serial'))",
))

MIGRATIONS: tuple[Migration, ...] = (V1, V2, V3, V4, V5, V6)
SCHEMA_VERSION = MIGRATIONS[-1].version


def user_version(conn: sqlite3.Connection) -> int:
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def migrate(conn: sqlite3.Connection, steps: tuple[Migration, ...] = MIGRATIONS,
            label: str = "store") -> tuple[int, int]:
    """Bring the database up to the last step; returns (version before, version after).

    ``conn`` must be in autocommit mode (``isolation_level=None``): the transaction here is
    explicit.  ``label`` names the file in errors.
    """
    known = steps[-1].version
    conn.execute("BEGIN IMMEDIATE")
    try:
        before = check_identity(conn, label, known)
        for step in steps:
            if step.version > before:
                for statement in step.statements:
                    conn.execute(statement)
        if before < known:
            conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            conn.execute(f"PRAGMA user_version = {known}")
        conn.execute("COMMIT")
    except BaseException:
        conn.rollback()
        raise
    return before, max(before, known)


def check_identity(conn: sqlite3.Connection, label: str, known: int = SCHEMA_VERSION) -> int:
    """Refuse another program's SQLite file or a newer store; returns the schema version.

    Reads only the header and the table list, so a foreign file is left untouched.
    """
    version = user_version(conn)
    app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
    tables = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
    if app_id not in (0, APPLICATION_ID) or (app_id == 0 and tables):
        raise UserInputError(f"{label}: this SQLite file is not a magbench store; give the "
                             "path of a store made by magbench, or a new file name")
    if version > known:
        raise UserInputError(f"store schema v{version} is newer than this magbench "
                             f"(v{known}); upgrade magbench")
    return version


# --- the records read back (re-exported by bench.store) ------------------------------
@dataclass(frozen=True)
class RunRef:
    id: int
    uid: str  # R-YYYYMMDD-NNNN: what a technician types


@dataclass(frozen=True)
class Run:
    id: int
    uid: str
    procedure: str
    procedure_version: str
    parameters: dict[str, Any]
    bench_config: dict[str, Any]
    devices: dict[str, Any]
    operator: str
    software_version: str
    status: str
    outcome: str | None
    started_at: str
    ended_at: str | None
    pid: int
    hostname: str
    sample_count: int
    verdict: str | None = None  # pass, fail, none; None for runs stored before verdicts
    station: str | None = None

    @property
    def state(self) -> str:
        """How it ended and, where there is one, its verdict: ``finished FAIL``."""
        return run_state(self.status, self.verdict)

    @property
    def ref(self) -> RunRef:
        return RunRef(self.id, self.uid)


@dataclass(frozen=True)
class Event:
    id: int
    run_id: int
    t: str
    kind: str
    level: str | None
    message: str
    data: Any


@dataclass(frozen=True)
class RunRowKey:
    """The key of a row in one of a run's tables (first in its JSON, as in the table)."""

    id: int
    run_id: int


@dataclass(frozen=True)
class StoredMeasurement(Measurement, RunRowKey):
    """A measurement as stored: the row's keys, the measurement, when it was stored."""

    t: str


@dataclass(frozen=True)
class CertificateAction:
    """An approval, amendment or withdrawal of a certificate (append-only, like the rest)."""

    id: int
    action: str  # approve, amend (this one was replaced), withdraw
    t: str
    actor: str
    reason: str | None
    data: Any


@dataclass(frozen=True)
class StoredCertificate:
    id: int
    number: str
    run_id: int
    issued_at: str
    issued_by: str
    document: dict[str, Any]
    files: dict[str, str]  # name → sha256 of its bytes
    replaces: str | None = None  # an amendment: the number it replaces
    actions: tuple[CertificateAction, ...] = ()

    def action(self, name: str) -> CertificateAction | None:
        """The first ``approve``, ``amend`` or ``withdraw`` of it, or None."""
        return next((a for a in self.actions if a.action == name), None)

    @property
    def state(self) -> str:
        """withdrawn, replaced (amended), approved or draft: the first that applies."""
        for action, state in (("withdraw", "withdrawn"), ("amend", "replaced"),
                              ("approve", "approved")):
            if self.action(action):
                return state
        return "draft"


@dataclass(frozen=True)
class TrendRow:
    """One figure of one nightly case (``Store.add_trends`` / ``Store.trends``)."""

    night: str
    campaign: str
    case_id: str
    metric: str
    value: float | None
    unit: str | None
    better: str  # lower or higher: the direction that is an improvement
    software_version: str
    git_sha: str | None = None
    id: int | None = None  # set when read back


@dataclass(frozen=True)
class AuditEntry:
    id: int
    t: str
    actor: str
    action: str
    run_id: int | None
    detail: Any


@dataclass(frozen=True)
class StoredResult:
    """A stored ``CalibrationResult`` (same field names), without importing the solvers."""

    id: int
    run_id: int
    created_at: str
    method: str
    model: str
    K: np.ndarray
    b: np.ndarray
    field_ref_uT: float
    dip_ref_deg: float
    metrics: dict[str, float]
    observability: dict[str, Any]  # Observability.to_dict() plus rotation_axis
    runtime_s: float
    evaluations: int
    seed: int | None
    history: np.ndarray | None
    notes: list[str]
    warnings: list[str] = field(default_factory=list)
    outliers: dict[str, Any] = field(default_factory=dict)  # Outliers' fields
    bound_hits: list[str] = field(default_factory=list)
    thermal: dict[str, Any] = field(default_factory=dict)  # Thermal.to_dict()

    def to_result(self) -> CalibrationResult:
        from bench.calibration.api import CalibrationResult
        from bench.calibration.observability import Observability
        from bench.calibration.screening import Outliers
        from bench.calibration.thermal import Thermal

        o = self.observability
        axis = o.get("rotation_axis")
        obs = Observability(o["identifiable"], o["rank"],
                            math.inf if o["condition"] is None else o["condition"],
                            list(o["unobservable"]), None if axis is None else np.array(axis),
                            o.get("identified", ""))
        return CalibrationResult(self.method, self.model, self.K.copy(), self.b.copy(),
                                 self.field_ref_uT, self.dip_ref_deg, dict(self.metrics), obs,
                                 self.runtime_s, self.evaluations, self.seed,
                                 None if self.history is None else self.history.copy(),
                                 list(self.notes), list(self.warnings),
                                 Outliers(**_outlier_fields(self.outliers)),
                                 list(self.bound_hits), _thermal(Thermal, self.thermal))


def _outlier_fields(d: dict[str, Any]) -> dict[str, Any]:
    return {"t_s": list(d.get("t_s", [])), "reason": list(d.get("reason", [])),
            "threshold_uT": d.get("threshold_uT"),
            "runs": [tuple(r) for r in d.get("runs", [])]}


def _thermal(cls: Any, d: dict[str, Any]) -> Any:
    if not d:
        return cls("off")

    def arr(v: Any) -> np.ndarray | None:
        return None if v is None else np.array(v, dtype=float)
    rng = d.get("range_c")
    return cls(d["model"], d.get("t_ref_c"), arr(d.get("db_dT_uT_per_c")),
               arr(d.get("dk_dT_per_c")), d.get("detected"), d.get("span_c"),
               None if rng is None else (float(rng[0]), float(rng[1])))
