"""``magbench runs``, ``show`` and ``export``: reading the store.

They open it with ``Store.open_reader``: read-write where the store can be written (runs
left by a dead process are marked interrupted first), read-only where it cannot (a store
on read-only media), with one note on stderr saying so; a run such a store still marks
running is shown as ``running?``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.app import arguments as a
from bench.app.key_commands import lab_trust
from bench.config import BenchConfig, load_config
from bench.errors import UserInputError
from bench.integrity.verification import verify_run


def add_parsers(sub: a.Subparsers) -> None:
    """``magbench runs``, ``show`` and ``export``."""
    runs = sub.add_parser("runs", help="list the stored runs")
    runs.add_argument("--config", type=Path, metavar="FILE")
    runs.add_argument("--limit", type=int, default=20)
    runs.add_argument("--json", action="store_true",
                      help="print the runs as JSON (schema in the README)")
    runs.add_argument("--station", metavar="CODE",
                      help="read the lab store instead: `all` stations' runs or one's (B2)")
    runs.set_defaults(func=cmd_runs)

    show = sub.add_parser("show", help="show one run: record, results, checks, events")
    show.add_argument("run", metavar="RUN",
                      help="run id or uid (R-YYYYMMDD-NNNN, R-YYYYMMDD-B2-NNNN)")
    show.add_argument("--config", type=Path, metavar="FILE")
    show.add_argument("--json", action="store_true",
                      help="print run, results, measurements and events as JSON")
    show.add_argument("--station", metavar="CODE",
                      help="read the lab store instead: the run of station CODE (or `all`: "
                           "the code comes from the uid, R-…-B2-NNNN or B2:R-…)")
    show.add_argument("--keys", type=Path, metavar="DIR",
                      help="the keys folder whose lab CA checks the run's seal (default: "
                           "keys/ beside the store)")
    show.set_defaults(func=cmd_show)

    export = sub.add_parser("export", help="export a run's samples")
    export.add_argument("run", metavar="RUN")
    export.add_argument("--csv", type=Path, required=True, metavar="FILE",
                        help="the magbench calibrate input format")
    export.add_argument("--segment", action="append", default=None, metavar="NAME")
    export.add_argument("--config", type=Path, metavar="FILE")
    export.set_defaults(func=cmd_export)


def _store(config_path: Path | None, config: BenchConfig | None = None):
    from bench.store import Store

    store = Store.open_reader((config or load_config(config_path)).store.path)
    for note in store.notes:
        print(f"magbench: note: {note}", file=sys.stderr)
    try:
        store.mark_interrupted()  # nothing on a read-only store
    except BaseException:
        store.close()
        raise
    return store


def cmd_runs(args: argparse.Namespace) -> int:
    from reports.run_report import runs_document, state_text, to_json_text

    if args.limit < 1:
        raise UserInputError(f"--limit must be ≥ 1 (got {args.limit}): the number of newest "
                             "runs to list")
    if args.station is not None:
        from bench.app.lab_commands import cmd_lab_runs

        return cmd_lab_runs(args)
    with _store(args.config) as store:
        if args.json:
            print(to_json_text(runs_document(store, args.limit)))
            return 0
        runs = store.list_runs(args.limit)
        if not runs:
            print("no runs yet; start one with `magbench run PROCEDURE --sim`")
            return 0
        w = max(16, *(len(r.uid) for r in runs))  # R-…-B2-NNNN is wider
        print(f"{'run':{w}} {'procedure':15} {'status':16} {'started (UTC)':20} samples")
        for r in runs:
            print(f"{r.uid:{w}} {r.procedure:15} {state_text(store, r):16} "
                  f"{r.started_at[:19]:20} {r.sample_count}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from reports.run_report import format_run, show_document, to_json_text

    if args.station is not None:
        from bench.app.lab_commands import cmd_lab_show

        return cmd_lab_show(args)
    config = load_config(args.config)
    with _store(args.config, config) as store:
        integrity = verify_run(store, args.run, lab_trust(args, config))
        if args.json:
            print(to_json_text(show_document(store, args.run, integrity)))
        else:
            print(format_run(store, args.run, integrity))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    if not args.csv.parent.is_dir():
        raise UserInputError(f"--csv {args.csv}: folder {args.csv.parent} does not exist")
    with _store(args.config) as store:
        n = store.export_csv(args.run, args.csv, segments=args.segment)
        audit = " (not in the audit trail: the store is read-only)" if store.read_only else ""
    print(f"wrote {args.csv} ({n} samples){audit}; re-solve with "
          f"`magbench calibrate {args.csv}`")
    return 0
