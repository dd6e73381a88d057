"""The lab store's roles, row-level security and append-only guard (issue 26).

One lab migration step (``roles_statements``) sets it all up; ``add_login`` gives a bench, an
approver or an auditor its own login.

- ``magbench_owner`` (no login) owns every table: DDL only, through ``lab migrate``.
- ``magbench_bench``: each bench's login (``magbench_bench_b2``, its station code recorded
  in ``bench_logins``) reads everything and inserts only its own station's rows: row-level
  security compares each row's ``store_uid`` with the store registered to its code.
- ``magbench_approver``: personal logins that read everything and insert certificate
  actions and approved files (``APPROVER_TABLES``).
- ``magbench_auditor``: read only.

Append-only for all: no login holds UPDATE, DELETE or TRUNCATE, the owner's own are
revoked too (but UPDATE of ``store_uid`` on the tables foreign keys refer to, which
PostgreSQL's reference checks need: ``guard_table``), and a trigger on every table refuses
them even for the owner and a superuser (only one who disables the triggers gets past:
that is the DBA's audit trail, not the application's).  Every role, and the lab
database itself, ends an idle transaction after ``IDLE_TIMEOUT``.

A later migration that adds a table calls ``guard_table`` (owner, append-only, readers)
and ``insert_grant`` (who may insert which rows) for it; ``migrate`` refuses to commit a
schema with a table left unguarded (``unguarded_tables``).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.errors import UserInputError

OWNER = "magbench_owner"
BENCH = "magbench_bench"
APPROVER = "magbench_approver"
AUDITOR = "magbench_auditor"
GROUPS = (BENCH, APPROVER, AUDITOR)
IDLE_TIMEOUT = "60s"
# the tables a bench inserts into besides the journal's mirrored ones: its own station's
# rows only (by store_uid)
BENCH_TABLES = ("arrivals", "heartbeats")
# the tables an approver inserts into (the journal's, as synced from a bench)
APPROVER_TABLES = ("certificate_actions", "certificate_files")
# the store registered to the connected bench login's station code (one per code); a
# scalar subquery without a reference to the row: PostgreSQL evaluates it once a statement
OWN_STORE = ("(SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code "
             "WHERE b.login = current_user)")
# the tables foreign keys refer to, and the column the owner keeps its UPDATE privilege on
REFERRED = {"stations": "store_uid", "runs": "store_uid", "certificates": "store_uid",
            "arrivals": "store_uid", "lab_certificates": "id"}
OWN_CODE = "(SELECT b.code FROM bench_logins b WHERE b.login = current_user)"
# the lab's own certificates (lab schema v2, issue 25), which the roles step comes after:
# who inserts which rows.  A bench issues (its own station's runs only) and may approve,
# amend or withdraw through the lab; an approver's office amends (a new number for
# another station's run) and acts.
LAB_CERTIFICATE_TABLES: dict[str, tuple[tuple[str, str], ...]] = {
    "lab_settings": ((BENCH, "true"), (APPROVER, "true")),  # the prefix, set once
    "lab_certificates": ((BENCH, f"store_uid = {OWN_STORE}"), (APPROVER, "true")),
    "lab_certificate_files": ((BENCH, "true"), (APPROVER, "true")),
    "lab_certificate_actions": ((BENCH, "true"), (APPROVER, "true")),
    "lab_audit": ((BENCH, f"store_uid IS NULL OR store_uid = {OWN_STORE}"), (APPROVER, "true")),
}
# their serial ids: whoever inserts needs the sequence
LAB_CERTIFICATE_SEQUENCES = ("lab_certificates_id_seq", "lab_certificate_files_id_seq",
                             "lab_certificate_actions_id_seq", "lab_audit_id_seq")

_REFUSE = """CREATE FUNCTION magbench_refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the lab store is append-only: % on % refused', TG_OP, TG_TABLE_NAME
        USING ERRCODE = 'insufficient_privilege';
END $$"""


def _create_role(name: str) -> str:
    """A role without login, created once per server (roles are shared by every database
    on it; what a role may do is granted database by database)."""
    return (f"DO $$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = '{name}') "
            f"THEN CREATE ROLE {name} NOLOGIN; END IF; END $$")


def guard_table(table: str, key_column: str | None = None) -> tuple[str, ...]:
    """``table`` owned by the owner, append-only for everyone, readable by every group.

    A table other tables' foreign keys refer to names a ``key_column``: PostgreSQL checks
    a reference as the referred table's owner with ``SELECT … FOR KEY SHARE``, which needs
    an UPDATE privilege on one column; the owner keeps that one (no login has it, and the
    trigger refuses any UPDATE all the same)."""
    return (f"ALTER TABLE {table} OWNER TO {OWNER}",
            f"REVOKE ALL ON {table} FROM PUBLIC",
            f"REVOKE UPDATE, DELETE, TRUNCATE ON {table} FROM {OWNER}",
            *([f"GRANT UPDATE ({key_column}) ON {table} TO {OWNER}"] if key_column else []),
            # per statement: it fires even when no row matches (a row trigger would not)
            f"CREATE TRIGGER {table}_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON "
            f"{table} FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change()",
            f"ALTER TABLE {table} ENABLE ROW LEVEL SECURITY",
            f"GRANT SELECT ON {table} TO {', '.join(GROUPS)}",
            f"CREATE POLICY {table}_read ON {table} FOR SELECT TO {', '.join(GROUPS)} "
            "USING (true)")


def insert_grant(table: str, group: str, check: str = "true") -> tuple[str, ...]:
    """``group`` may insert into ``table`` the rows for which ``check`` holds."""
    return (f"GRANT INSERT ON {table} TO {group}",
            f"CREATE POLICY {table}_insert_{group.removeprefix('magbench_')} ON {table} "
            f"FOR INSERT TO {group} WITH CHECK ({check})")


ROLES_STEP = ("roles (owner, bench, approver, auditor), row-level security by store_uid, "
              "append-only for all")


def roles_statements(mirrored: tuple[str, ...]) -> tuple[str, ...]:
    """The roles step (``ROLES_STEP``): the roles, the guard on every table of the schema
    so far (``mirrored``: the journal's tables in the lab), and who inserts what."""
    bench_tables = (*mirrored, *BENCH_TABLES)
    tables = ("magbench_schema", "stations", "bench_logins", *bench_tables,
              *LAB_CERTIFICATE_TABLES)
    return (
        *(_create_role(r) for r in (OWNER, *GROUPS)),
        *(f"ALTER ROLE {r} SET idle_in_transaction_session_timeout = '{IDLE_TIMEOUT}'"
          for r in (OWNER, *GROUPS)),
        # the DBA who migrates (a CREATEROLE login owning the database, or a superuser)
        # acts as the owner for DDL: it hands the tables over and runs later steps
        f"DO $$ BEGIN IF NOT pg_has_role(current_user, '{OWNER}', 'MEMBER') THEN "
        f"EXECUTE format('GRANT {OWNER} TO %I', current_user); END IF; END $$",
        "DO $$ BEGIN EXECUTE format('ALTER DATABASE %I SET "
        f"idle_in_transaction_session_timeout = %L', current_database(), '{IDLE_TIMEOUT}'); "
        "EXECUTE format('REVOKE ALL ON DATABASE %I FROM PUBLIC', current_database()); "
        "EXECUTE format('GRANT CONNECT ON DATABASE %I TO "
        f"{', '.join(GROUPS)}', current_database()); "
        "EXECUTE format('GRANT TEMPORARY ON DATABASE %I TO "  # the sync's COPY tables
        f"{BENCH}', current_database()); END $$",
        "REVOKE ALL ON SCHEMA public FROM PUBLIC",
        f"GRANT USAGE ON SCHEMA public TO {OWNER}, {', '.join(GROUPS)}",
        f"GRANT CREATE ON SCHEMA public TO {OWNER}",
        """CREATE TABLE bench_logins (
            login name PRIMARY KEY,
            code text NOT NULL UNIQUE CHECK (code ~ '^[A-Z0-9]{1,6}$'),
            created_at timestamptz NOT NULL DEFAULT now(),
            created_by text NOT NULL DEFAULT session_user
        )""",
        _REFUSE,
        f"ALTER FUNCTION magbench_refuse_change() OWNER TO {OWNER}",
        *(s for t in tables for s in guard_table(t, REFERRED.get(t))),
        f"ALTER SEQUENCE heartbeats_id_seq OWNER TO {OWNER}",
        f"GRANT USAGE ON SEQUENCE heartbeats_id_seq TO {BENCH}",
        *insert_grant("stations", BENCH, f"code = {OWN_CODE}"),
        *(s for t in bench_tables for s in insert_grant(t, BENCH, f"store_uid = {OWN_STORE}")),
        *(s for t in APPROVER_TABLES for s in insert_grant(t, APPROVER)),
        *(s for t, rules in LAB_CERTIFICATE_TABLES.items() for group, check in rules
          for s in insert_grant(t, group, check)),
        *(f"GRANT USAGE ON SEQUENCE {q} TO {BENCH}, {APPROVER}"
          for q in LAB_CERTIFICATE_SEQUENCES),
    )


def unguarded_tables(conn: Any) -> list[str]:
    """The schema's tables without the append-only triggers (a migration forgot
    ``guard_table``); empty before the roles step."""
    if conn.execute("SELECT to_regprocedure('magbench_refuse_change()')").fetchone()[0] \
            is None:
        return []
    rows = conn.execute(
        "SELECT c.relname FROM pg_class c JOIN pg_namespace n ON n.oid = c.relnamespace "
        "WHERE n.nspname = 'public' AND c.relkind = 'r' AND NOT EXISTS (SELECT FROM "
        "pg_trigger t WHERE t.tgrelid = c.oid AND t.tgfoid = "
        "'magbench_refuse_change()'::regprocedure) ORDER BY 1").fetchall()
    return [r[0] for r in rows]


# --- logins ---------------------------------------------------------------------------
KINDS = {"bench": BENCH, "approver": APPROVER, "auditor": AUDITOR}
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,40}$")


@dataclass(frozen=True)
class NewLogin:
    login: str
    password_file: Path


def login_name(kind: str, name: str) -> str:
    """``magbench_bench_b2``, ``magbench_approver_jdoe``: refused (one line) unless a
    station code (bench) or a plain lower-case name."""
    if kind == "bench":
        if not re.fullmatch(r"[A-Z0-9]{1,6}", name):
            raise UserInputError(f"station code {name!r}: 1 to 6 capital letters or digits, "
                                 "e.g. B2")
        return f"{KINDS[kind]}_{name.lower()}"
    if not _NAME.fullmatch(name):
        raise UserInputError(f"{kind} name {name!r}: lower-case letters, digits and _, "
                             "starting with a letter (e.g. jdoe)")
    return f"{KINDS[kind]}_{name}"


def add_login(conn: Any, kind: str, name: str, password_file: Path, database: str) -> NewLogin:
    """Create the login (member of its group, idle transactions ended), with a generated
    password that only the 0600 ``password_file`` (a libpq pgpass line) holds: the server
    receives its SCRAM verifier, never the password.  Refused (one line) when the login or
    the file exists already."""
    login = login_name(kind, name)
    if conn.execute("SELECT to_regclass('bench_logins')").fetchone()[0] is None:
        raise UserInputError("the lab store has no roles yet; run `magbench lab migrate` first")
    if conn.execute("SELECT 1 FROM pg_roles WHERE rolname = %s", (login,)).fetchone():
        raise UserInputError(f"login {login} exists already (a login is made once; drop it "
                             "with DROP ROLE to make it anew)")
    password = secrets.token_urlsafe(24)
    conn.execute(f"CREATE ROLE {login} LOGIN IN ROLE {KINDS[kind]} PASSWORD "
                 f"'{scram_verifier(password)}'")
    conn.execute(f"ALTER ROLE {login} SET idle_in_transaction_session_timeout = "
                 f"'{IDLE_TIMEOUT}'")
    if kind == "bench":
        conn.execute("INSERT INTO bench_logins (login, code) VALUES (%s, %s)", (login, name))
    _write_password_file(password_file, f"*:*:{database}:{login}:{password}\n")
    conn.commit()
    return NewLogin(login, password_file)


def _write_password_file(path: Path, line: str) -> None:
    """Created with mode 0600 (never widened by the umask in between), never overwritten."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise UserInputError(f"{path} exists already; give another --password-file") from None
    except OSError as exc:
        raise UserInputError(f"cannot create {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(line)


def scram_verifier(password: str, iterations: int = 4096) -> str:
    """PostgreSQL's SCRAM-SHA-256 verifier of ``password`` (RFC 5802/7677), made here so
    the password itself never reaches the server (nor its statement log)."""
    salt = os.urandom(16)
    salted = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    client_key = hmac.new(salted, b"Client Key", "sha256").digest()
    server_key = hmac.new(salted, b"Server Key", "sha256").digest()
    b64 = lambda b: base64.b64encode(b).decode()  # noqa: E731
    return (f"SCRAM-SHA-256${iterations}:{b64(salt)}${b64(hashlib.sha256(client_key).digest())}"
            f":{b64(server_key)}")


def roles_sql(mirrored: tuple[str, ...]) -> str:
    """The roles step as an SQL script (``docs/lab-roles.sql`` is this, for a DBA who reads
    or applies it by hand), with what ``lab add-bench`` does for one bench."""
    body = ";\n\n".join(s.strip() for s in roles_statements(mirrored))
    return (f"-- {SQL_HEADER}\n-- {ROLES_STEP}\n\n{body};\n\n"
            "-- magbench lab add-bench B2 (the verifier made from a generated password, "
            "which goes into a 0600 pgpass file):\n"
            f"-- CREATE ROLE magbench_bench_b2 LOGIN IN ROLE {BENCH} PASSWORD "
            "'SCRAM-SHA-256$4096:…';\n"
            "-- ALTER ROLE magbench_bench_b2 SET idle_in_transaction_session_timeout = "
            f"'{IDLE_TIMEOUT}';\n"
            "-- INSERT INTO bench_logins (login, code) VALUES ('magbench_bench_b2', 'B2');\n"
            "-- add-approver / add-auditor: the same CREATE and ALTER ROLE, in "
            f"{APPROVER} / {AUDITOR}.\n")


SQL_HEADER = ("The lab store's roles, row-level security and append-only guard: what "
              "`magbench lab migrate` applies as one step (generated from "
              "bench/lab/roles.py; a test keeps it equal).")
