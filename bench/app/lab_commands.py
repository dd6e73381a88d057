"""``magbench lab migrate | register`` and the lab's view of the runs (``runs --station``,
``show RUN --station``).  The lab package (and psycopg) load only when one of them runs."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bench.app import arguments as a
from bench.config import BenchConfig, load_config
from bench.errors import UserInputError


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench lab migrate`` and ``magbench lab register``."""
    lab = sub.add_parser("lab", help="the lab store (PostgreSQL): create it, register a bench")
    lab_sub = lab.add_subparsers(dest="lab_command", required=True, metavar="ACTION")
    migrate = lab_sub.add_parser("migrate", help="create or upgrade the lab store's schema "
                                                 "(one transaction, under an advisory lock)")
    migrate.add_argument("--url", metavar="URL",
                         help="postgresql://USER@HOST/DB (default: MAGBENCH_LAB_URL, then "
                              "[lab] url); no password in it")
    migrate.add_argument("--config", type=Path, metavar="FILE")
    migrate.set_defaults(func=cmd_migrate)
    register = lab_sub.add_parser("register", help="register this bench's store with the lab "
                                                   "under its [station] code (once)")
    register.add_argument("--config", type=Path, metavar="FILE")
    register.set_defaults(func=cmd_register)
    for kind, what, meta in (("bench", "a bench's login (inserts only its own station's rows, "
                                       "reads all)", "CODE"),
                             ("approver", "a person's login that approves certificates "
                                          "(inserts certificate actions and approved files)",
                              "NAME"),
                             ("auditor", "a read-only login", "NAME")):
        add = lab_sub.add_parser(f"add-{kind}", help=what + "; its generated password goes "
                                 "into a new 0600 password file, nowhere else")
        add.add_argument("name", metavar=meta)
        add.add_argument("--password-file", type=Path, metavar="FILE",
                         help="the pgpass file to create (default: ./LOGIN.pgpass)")
        add.add_argument("--url", metavar="URL", help="the DBA's URL (default: "
                         "MAGBENCH_LAB_URL, then [lab] url)")
        add.add_argument("--config", type=Path, metavar="FILE")
        add.set_defaults(func=cmd_add_login, kind=kind)


@contextlib.contextmanager
def lab_connection(config: BenchConfig, url: str | None = None) -> Iterator[tuple[Any, str]]:
    """A connection to the configured lab store whose schema this client can use."""
    from bench.lab.connection import connect, lab_errors, lab_url
    from bench.lab.schema import check_version

    url = lab_url(config, url)
    with lab_errors(url), connect(url, config.lab.timeout_s) as conn:
        check_version(conn)
        yield conn, url


def cmd_migrate(args: argparse.Namespace) -> int:
    from bench.lab.connection import lab_url
    from bench.lab.schema import migrate

    config = load_config(args.config)
    before, after = migrate(lab_url(config, args.url), config.lab.timeout_s)
    if before == after:
        print(f"lab store schema v{after}: up to date, nothing changed")
    else:
        print(f"lab store schema v{after}: " + ("created" if before == 0 else
                                                f"upgraded from v{before}"))
    return 0


def cmd_register(args: argparse.Namespace) -> int:
    from bench.lab.sync import register
    from bench.store import Store

    config = load_config(args.config)
    code = config.station.code
    if not code:
        raise UserInputError("[station] code is not set; give this bench its lab code first, e.g. "
                      'code = "B2"')
    with Store.open(config.store.path) as store:
        store_uid = store.store_uid()
    assert store_uid is not None  # a store opened read-write is migrated to v5
    with lab_connection(config) as (conn, _):
        new = register(conn, store_uid, code, config.station.name)
    print(f"{'registered' if new else 'already registered:'} store {store_uid} as station "
          f"{code} ({config.station.name})")
    return 0


def cmd_add_login(args: argparse.Namespace) -> int:
    from bench.lab.roles import add_login, login_name

    config = load_config(args.config)
    login = login_name(args.kind, args.name)
    path = args.password_file or Path(f"{login}.pgpass")
    with lab_connection(config, args.url) as (conn, _):
        made = add_login(conn, args.kind, args.name, path, conn.info.dbname)
    print(f"login {made.login} created; its password is in {made.password_file} (mode "
          "0600, pgpass format): install it as the login's ~/.pgpass or point PGPASSFILE "
          "(or ?passfile= in the URL) at it; it is not shown anywhere else")
    return 0


# --- the lab's view: runs --station, show --station ------------------------------------
def cmd_lab_runs(args: argparse.Namespace) -> int:
    from bench.lab.reader import lab_runs, lab_uid
    from reports.run_report import JSON_SCHEMA_VERSION, run_json, to_json_text

    config = load_config(args.config)
    code = None if args.station.lower() == "all" else args.station.upper()
    with lab_connection(config) as (conn, _):
        found = lab_runs(conn, code, args.limit)
        if args.json:
            docs = []
            for station, run, _arrived in found:
                doc = run_json(_LabRun(station.store_uid), run)
                doc.update(station_code=station.code, store_uid=station.store_uid,
                           synced=True, lab_uid=lab_uid(station.code, run.uid))
                docs.append(doc)
            print(to_json_text({"schema_version": JSON_SCHEMA_VERSION, "read_only": True,
                                "runs": docs}))
            return 0
    if not found:
        print("no runs in the lab store yet" + (f" from station {code}" if code else "")
              + "; `magbench sync --once` on a bench pushes its runs")
        return 0
    print(f"{'run':22} {'station':8} {'procedure':15} {'status':16} {'started (UTC)':20} "
          "samples")
    for station, r, _arrived in found:
        print(f"{lab_uid(station.code, r.uid):22} {station.code:8} {r.procedure:15} "
              f"{r.state:16} {r.started_at[:19]:20} {r.sample_count}")
    return 0


class _LabRun:
    """What ``run_json`` asks of a store, for a run listed from the lab."""

    read_only = True
    synced = True  # the lab's view shows arrived runs only

    def __init__(self, store_uid: str) -> None:
        self._uid = store_uid

    def store_uid(self) -> str:
        return self._uid


def cmd_lab_show(args: argparse.Namespace) -> int:
    from bench.app.key_commands import lab_trust
    from bench.integrity.verification import verify_run
    from bench.lab.certificates import LabBook
    from bench.lab.reader import lab_uid, split_run_key, stations
    from reports.run_report import format_run, show_document, to_json_text

    config = load_config(args.config)
    code, key = split_run_key(args.run)
    given = None if args.station.lower() == "all" else args.station.upper()
    if given and code and given != code:
        raise UserInputError(f"run {args.run} is station {code}'s, not {given}'s")
    code = code or given
    if code is None:
        raise UserInputError(f"run {args.run}: say whose it is, B2:{key} or --station B2 "
                             "(an uid without a station code is only unique on its bench)")
    with lab_connection(config) as (conn, url):
        [station] = stations(conn, code)
        store = LabBook(conn, station, url, "show")  # its lab-numbered certificates too
        integrity = verify_run(store, key, lab_trust(args, config))
        if args.json:
            doc = show_document(store, key, integrity)
            doc["run"].update(station_code=station.code, store_uid=station.store_uid,
                              synced=True, lab_uid=lab_uid(station.code, doc["run"]["uid"]))
            for entry, cert in zip(doc["certificates"], store.certificates(key), strict=True):
                # a legacy number (the bench's own, before the lab) is unique only with
                # its station
                entry.update(station_code=station.code, numbered_by=store.numbered_by(cert))
                record = store.lab_record(cert)
                for action, user in zip(entry["actions"], record.pop("action_db_users", ()),
                                        strict=True):
                    action["db_user"] = user
                entry.update(record)
            print(to_json_text(doc))
        else:
            text = format_run(store, key, integrity)
            run = store.get_run(key)
            print(text.replace(f"run {run.uid} ", f"run {lab_uid(station.code, run.uid)} ", 1)
                  .replace("\n", f"\n  lab store: station {station.code}, store "
                                 f"{station.store_uid}, synced\n", 1), file=sys.stdout)
    return 0
