"""The lab store's schema, its migrations, and the version check every client makes.

One lab row per journal row: each journal table (``MIRRORED``) is mirrored under its own
name with the bench's ``store_uid`` in front and the journal's columns after it, keyed
``(store_uid, id)``, so a run's chain can be recomputed on the lab copy byte for byte.
Types keep the digests identical: INTEGER → bigint, REAL → double precision, TEXT → text,
BLOB → bytea; JSON and times stay text (a jsonb round trip reorders keys and reprints
numbers).  The mirror is generated from the journal's schema as of its version 4 (the
journal's migrations are frozen, so this is too); a later journal column needs a lab
migration, and ``check_mirror`` refuses to sync a journal with a column the lab lacks.

Beside the mirror: ``stations`` (a store uid registered to its station code, once),
``arrivals`` (a run whose push completed and whose chain and seal verified on the lab
copy: readers see only these) and ``heartbeats`` (each sync's report of the bench).

``migrate`` runs in one transaction under an advisory lock, so two at once do not both
create the schema; each version applied is a row of ``magbench_schema``.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from functools import cache
from typing import Any

from bench import __version__
from bench.errors import UserInputError
from bench.lab.connection import connect, lab_errors
from bench.lab.roles import ROLES_STEP, roles_statements, unguarded_tables
from bench.store.schema import MIGRATIONS as JOURNAL_MIGRATIONS

# the journal's tables a run's push carries, in the order a run is pushed
MIRRORED = ("runs", "chain", "seals", "samples", "events", "results", "measurements",
            "audit", "certificates", "certificate_files", "certificate_actions")
JOURNAL_VERSION = 4  # the journal schema the mirror is of
ADVISORY_LOCK = 0x4D47424E  # "MGBN": the key of the migration's advisory lock

PG_TYPES = {"INTEGER": "bigint", "REAL": "double precision", "TEXT": "text", "BLOB": "bytea"}
COPY_TYPES = {"INTEGER": "int8", "REAL": "float8", "TEXT": "text", "BLOB": "bytea"}  # binary
# a journal column that refers to another table's row (both keyed by store_uid)
REFERENCES = {"run_id": "runs", "certificate_id": "certificates"}
# the journal's UNIQUE constraints, per store
UNIQUE = {"runs": ("uid",), "chain": ("run_id", "n"), "seals": ("run_id",),
          "certificates": ("number",), "certificate_files": ("certificate_id", "name"),
          "certificate_actions": ("certificate_id", "action")}
INDEXED = ("samples", "events", "results", "measurements", "audit")  # by run


@dataclass(frozen=True)
class Column:
    name: str
    journal_type: str  # INTEGER, REAL, TEXT, BLOB
    not_null: bool

    @property
    def pg_type(self) -> str:
        return PG_TYPES[self.journal_type]

    @property
    def copy_type(self) -> str:
        """Its type's name for a binary COPY (``Copy.set_types``)."""
        return COPY_TYPES[self.journal_type]


@cache
def mirror_columns() -> dict[str, tuple[Column, ...]]:
    """Each mirrored table's journal columns (as of journal v4), in the journal's order."""
    conn = sqlite3.connect(":memory:")
    try:
        for step in JOURNAL_MIGRATIONS[:JOURNAL_VERSION]:
            for statement in step.statements:
                conn.execute(statement)
        return {t: tuple(Column(r[1], r[2].upper(), bool(r[3] or r[5]))
                         for r in conn.execute(f"PRAGMA table_info({t})"))
                for t in MIRRORED}
    finally:
        conn.close()


def _mirror_table(table: str) -> list[str]:
    cols = mirror_columns()[table]
    # a run's store must be registered; its rows refer to their run (a foreign key a row
    # costs the insert: one to the run, none straight to the station)
    lines = ["store_uid uuid NOT NULL" + (" REFERENCES stations(store_uid)"
                                          if table == "runs" else "")]
    lines += [f"{quoted(c.name)} {c.pg_type}{' NOT NULL' if c.not_null else ''}"
              for c in cols]
    lines.append("PRIMARY KEY (store_uid, id)")
    lines += [f"UNIQUE (store_uid, {', '.join(u)})" for u in [UNIQUE.get(table)] if u]
    lines += [f"FOREIGN KEY (store_uid, {c.name}) REFERENCES {REFERENCES[c.name]} "
              "(store_uid, id)" for c in cols if c.name in REFERENCES]
    statements = [f"CREATE TABLE {table} (\n    " + ",\n    ".join(lines) + "\n)"]
    if table in INDEXED:
        statements.append(f"CREATE INDEX {table}_run ON {table} (store_uid, run_id)")
    return statements


def quoted(column: str) -> str:
    """A journal column's name in the lab: quoted, as PostgreSQL folds ``K`` to ``k``."""
    return f'"{column}"'


def column_list(columns: str | tuple[Column, ...]) -> str:
    """``a, K`` (a covered-columns text) or columns, as a quoted SQL list."""
    names = [c.strip() for c in columns.split(",")] if isinstance(columns, str) else \
        [c.name for c in columns]
    return ", ".join(map(quoted, names))


@dataclass(frozen=True)
class LabMigration:
    version: int
    description: str
    statements: tuple[str, ...]
    # True: a client of the version before reads and writes this one as before (nothing it
    # writes changed shape); the schema records from which version on clients may write
    compatible: bool = False


def _v1() -> LabMigration:
    return LabMigration(1, "stations, the journal's tables mirrored, arrivals, heartbeats", (
        """CREATE TABLE stations (
            store_uid uuid PRIMARY KEY,
            code text NOT NULL UNIQUE CHECK (code ~ '^[A-Z0-9]{1,6}$'),
            name text NOT NULL,
            hostname text NOT NULL,
            registered_at timestamptz NOT NULL DEFAULT now(),
            registered_by text NOT NULL DEFAULT current_user
        )""",
        *(s for t in MIRRORED for s in _mirror_table(t)),
        """CREATE TABLE arrivals (
            store_uid uuid NOT NULL,
            run_id bigint NOT NULL,
            arrived_at timestamptz NOT NULL DEFAULT now(),
            state text NOT NULL,                -- the chain check on the lab copy
            records bigint NOT NULL,
            head text,
            synced_by text NOT NULL DEFAULT current_user,
            PRIMARY KEY (store_uid, run_id),
            FOREIGN KEY (store_uid, run_id) REFERENCES runs (store_uid, id)
        )""",
        """CREATE TABLE heartbeats (
            id bigserial PRIMARY KEY,
            store_uid uuid NOT NULL REFERENCES stations(store_uid),
            t timestamptz NOT NULL DEFAULT now(),
            bench_time text NOT NULL,           -- the bench's clock at the sync, UTC
            journal_head bigint,                -- the journal's last audit id
            last_run text,                      -- the newest run's uid
            pending bigint NOT NULL,            -- ended runs not yet arrived after the sync
            key_serial text,                    -- the bench key's certificate
            key_expiry text,
            software_version text NOT NULL
        )""",
        "CREATE INDEX heartbeats_store ON heartbeats (store_uid, t)",
    ))


def _lab_certificates() -> LabMigration:
    """The lab's own certificates (issue 25): numbered by the lab store, lab-wide, under an
    advisory lock per (prefix, year); the prefix the lab issues under; each action with the
    database user beside the approver.  Self-contained (it refers only to v1's tables), so
    that it can be ordered among the other steps of its time."""
    return LabMigration(2, "lab-numbered certificates, their files, actions and audit", (
        """CREATE TABLE lab_settings (
            name text PRIMARY KEY,
            value text NOT NULL,
            set_at timestamptz NOT NULL DEFAULT now(),
            set_by text NOT NULL DEFAULT current_user
        )""",
        """CREATE TABLE lab_certificates (
            id bigserial PRIMARY KEY,
            number text NOT NULL UNIQUE,
            prefix text NOT NULL,
            year integer NOT NULL,
            seq integer NOT NULL CHECK (seq > 0),
            store_uid uuid NOT NULL REFERENCES stations(store_uid),
            run_id bigint NOT NULL,
            issued_at text NOT NULL,            -- the server's clock, UTC (ISO 8601)
            issued_by text NOT NULL,            -- the bench's operator or the office user
            db_user text NOT NULL DEFAULT current_user,
            bench_time text,                    -- the issuing PC's clock, UTC
            clock_offset_s double precision,    -- that clock minus the server's
            document text NOT NULL,
            replaces text,                      -- the number an amendment replaces
            UNIQUE (prefix, year, seq),
            FOREIGN KEY (store_uid, run_id) REFERENCES arrivals (store_uid, run_id)
        )""",
        """CREATE TABLE lab_certificate_files (
            id bigserial PRIMARY KEY,
            certificate_id bigint NOT NULL REFERENCES lab_certificates(id),
            name text NOT NULL,
            sha256 text NOT NULL,
            content bytea NOT NULL,
            UNIQUE (certificate_id, name)
        )""",
        """CREATE TABLE lab_certificate_actions (
            id bigserial PRIMARY KEY,
            certificate_id bigint NOT NULL REFERENCES lab_certificates(id),
            action text NOT NULL CHECK (action IN ('approve', 'amend', 'withdraw')),
            t text NOT NULL,                    -- the server's clock, UTC (ISO 8601)
            actor text NOT NULL,                -- the approver (or the user) named
            db_user text NOT NULL DEFAULT current_user,
            reason text,
            data text,
            UNIQUE (certificate_id, action)
        )""",
        """CREATE TABLE lab_audit (
            id bigserial PRIMARY KEY,
            t timestamptz NOT NULL DEFAULT now(),
            action text NOT NULL,
            actor text NOT NULL,
            db_user text NOT NULL DEFAULT current_user,
            store_uid uuid,
            run_id bigint,
            data text
        )""",
        "CREATE INDEX certificates_series ON certificates (prefix, year)",
    ))


@cache
def migrations() -> tuple[LabMigration, ...]:
    # the roles change who may do what, not what a client writes: compatible; they come
    # after the certificates' step, whose tables they guard and grant too
    return (_v1(), _lab_certificates(),
            LabMigration(3, ROLES_STEP, roles_statements(MIRRORED), compatible=True))


def lab_schema_version() -> int:
    return migrations()[-1].version


def migrate(url: str, timeout_s: float = 10.0) -> tuple[int, int]:
    """Create or upgrade the lab schema in one transaction under an advisory lock; returns
    (version before, version after).

    Each version applied is a row of ``magbench_schema`` with the magbench that applied it
    and ``writers_from``, the oldest schema version whose clients may still write it."""
    known = lab_schema_version()
    with lab_errors(url), connect(url, timeout_s) as conn:
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (ADVISORY_LOCK,))
        conn.execute("""CREATE TABLE IF NOT EXISTS magbench_schema (
            version integer PRIMARY KEY, description text NOT NULL,
            applied_at timestamptz NOT NULL DEFAULT now(),
            applied_by text NOT NULL DEFAULT current_user)""")
        for column in ("magbench_version text", "writers_from integer"):  # since v2
            conn.execute(f"ALTER TABLE magbench_schema ADD COLUMN IF NOT EXISTS {column}")
        before = _version(conn)
        if before > known:
            raise UserInputError(_too_new(conn, before, known))
        writers = _applied(conn, before)[1] or before
        for step in migrations():
            if step.version > before:
                for statement in step.statements:
                    conn.execute(statement)
                writers = writers if step.compatible else step.version
                conn.execute("INSERT INTO magbench_schema (version, description, "
                             "magbench_version, writers_from) VALUES (%s, %s, %s, %s)",
                             (step.version, step.description, __version__, writers))
        _refuse_unguarded(conn)
        conn.commit()
    return before, max(before, known)


def _refuse_unguarded(conn: Any) -> None:
    """A migration that added a table without the roles' append-only guard is not
    committed (``bench.lab.roles.guard_table``)."""
    left = unguarded_tables(conn)
    if left:
        raise UserInputError(f"lab migration left table(s) {', '.join(left)} without the "
                             "append-only guard; nothing was changed (a magbench bug)")


def _version(conn: Any) -> int:
    row = conn.execute("SELECT coalesce(max(version), 0) FROM magbench_schema").fetchone()
    return int(row[0])


def _applied(conn: Any, version: int) -> tuple[str | None, int | None]:
    """The magbench that applied ``version`` and its ``writers_from`` (None: unrecorded,
    as before v2)."""
    if version == 0 or conn.execute(
            "SELECT 1 FROM information_schema.columns WHERE table_name = 'magbench_schema' "
            "AND column_name = 'writers_from'").fetchone() is None:
        return None, None
    row = conn.execute("SELECT magbench_version, writers_from FROM magbench_schema WHERE "
                       "version = %s", (version,)).fetchone()
    return (None, None) if row is None else (row[0], row[1])


def _install(magbench: str | None, default: str) -> str:
    return f"install magbench {magbench}" if magbench else default


def _too_new(conn: Any, found: int, known: int) -> str:
    magbench, _ = _applied(conn, found)
    return (f"the lab store's schema is v{found}, newer than this magbench {__version__} "
            f"writes (v{known}); " + _install(magbench, "install the magbench the lab runs")
            + " (or newer) on this bench")


def check_version(conn: Any) -> int:
    """The lab store's schema version, when this client may read and write it; refused in
    one line that says what to do: none (run ``magbench lab migrate``), older (migrate the
    lab, or install the magbench that made it) or newer in a way this client cannot write
    (install the magbench that migrated it).  A newer schema whose steps since this client's
    version are all compatible (``writers_from``) is used as it is."""
    known = lab_schema_version()
    try:
        row = conn.execute("SELECT to_regclass('magbench_schema')").fetchone()
        found = _version(conn) if row[0] is not None else 0
        magbench, writers_from = _applied(conn, found)
        if found > known and (writers_from is None or writers_from > known):
            raise UserInputError(_too_new(conn, found, known))
    finally:
        conn.rollback()  # leave no transaction open for the caller's own
    if found == 0:
        raise UserInputError("the lab store has no magbench schema yet; create it with "
                             "`magbench lab migrate --url URL`")
    if found < known:
        raise UserInputError(f"the lab store's schema is v{found}, older than this "
                             f"magbench's v{known}; upgrade it with `magbench lab migrate`, "
                             "or " + _install(magbench, "install the magbench the lab runs")
                             + " on this bench")
    return found


def check_mirror(journal: sqlite3.Connection | Any) -> None:
    """Refuse a journal with a column the lab does not mirror: it would not arrive."""
    for table, cols in mirror_columns().items():
        have = [r[1] for r in journal.execute(f"PRAGMA table_info({table})")]
        extra = [c for c in have if c not in {c.name for c in cols}]
        if extra:
            raise UserInputError(f"the journal's {table} has column(s) {', '.join(extra)} "
                                 "that this lab schema does not hold; upgrade magbench and "
                                 "run `magbench lab migrate`")
