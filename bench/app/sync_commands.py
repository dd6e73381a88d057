"""``magbench sync --once | --watch``: push this bench's ended runs into the lab store.

A process of its own beside the bench: it reads the journal read-only through WAL (the
bench's writer never waits on it) and keeps no state of its own (the lab's is the state):
killed at any point, the next sync redoes the run it was on and inserts nothing twice.
Exit 0 when everything arrived, 4 when the lab cannot be reached (nothing lost), 1 when the
lab holds a row that differs from the journal's or a run does not verify there.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Any

from bench.app import arguments as a
from bench.app.key_commands import keys_folder
from bench.config import BenchConfig, load_config
from bench.errors import LabUnreachable

WATCH_INTERVAL_S = 2.0
NICE = 19  # the bench comes first: the sync takes the CPU the bench's writer leaves
RETRY_MAX_S = 60.0  # --watch: the longest wait between attempts while the lab is away


def add_parsers(sub: a.Subparsers) -> None:
    sync = sub.add_parser("sync", help="push this bench's ended runs into the lab store")
    mode = sync.add_mutually_exclusive_group(required=True)
    mode.add_argument("--once", action="store_true", help="sync once and exit")
    mode.add_argument("--watch", action="store_true",
                      help="sync, then again every --interval seconds (a service)")
    sync.add_argument("--interval", type=a.number(0, 3600, open_low=True),
                      default=WATCH_INTERVAL_S, metavar="S",
                      help=f"--watch: seconds between syncs (default {WATCH_INTERVAL_S:g})")
    sync.add_argument("--config", type=Path, metavar="FILE")
    sync.add_argument("--keys", type=Path, metavar="DIR",
                      help="the keys folder whose bench key the heartbeat reports (default: "
                           "keys/ beside the store)")
    sync.set_defaults(func=cmd_sync)


def bench_key(args: argparse.Namespace, config: BenchConfig) -> Any:
    """The bench key's certificate serial and expiry, for the heartbeat (no passphrase)."""
    from cryptography import x509

    from bench.integrity.keys import KeyStore
    from bench.lab.sync import BenchKey

    keys = KeyStore(keys_folder(args, config))
    if not keys.bench_cert.is_file():
        return BenchKey()
    cert = x509.load_pem_x509_certificate(keys.bench_cert.read_bytes())
    return BenchKey(f"{cert.serial_number:x}", cert.not_valid_after_utc.isoformat())


def sync_once(config: BenchConfig, key: Any = None, **options: Any) -> Any:
    """One sync of the configured bench (the CLI's and the benchmark's).  While the bench
    records a run, the sync works at ``RECORDING_DUTY`` of the time (its samples' commits
    must not wait on it), between runs at full speed."""
    from bench.lab.connection import connect, lab_errors, lab_url
    from bench.lab.journal import open_journal
    from bench.lab.sync import RECORDING_DUTY, Sync, registered_station

    url = lab_url(config)
    with open_journal(config.store.path) as journal, lab_errors(url), \
            connect(url, config.lab.timeout_s) as conn:
        assert journal.store_uid is not None
        station = registered_station(conn, journal.store_uid, config.station.code)
        options.setdefault("duty", lambda: RECORDING_DUTY if journal.recording() else 1.0)
        return Sync(journal, conn, station, url, key=key, **options).once()


def _print(report: Any) -> None:
    for uid, state in report.arrived:
        print(f"arrived {uid} ({state})")
    rate = report.rows_sent / report.seconds if report.seconds > 0 else 0.0
    print(f"synced {len(report.arrived)} run(s): {report.rows_sent} rows sent, "
          f"{report.rows_inserted} new, {report.chunks} chunks in {report.seconds:.2f} s "
          f"({rate:.0f} rows/s); {report.pending} pending")
    sys.stdout.flush()


def cmd_sync(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    with contextlib.suppress(OSError, AttributeError):  # not on every platform
        os.nice(NICE)
    key = bench_key(args, config)
    if args.once:
        _print(sync_once(config, key))
        return 0
    wait = args.interval
    while True:  # until SIGTERM / Ctrl-C (exit 143 / 130), or a conflict (exit 1)
        try:
            report = sync_once(config, key)
            if report.arrived:
                _print(report)
            wait = args.interval
        except LabUnreachable as exc:
            print(f"magbench: lab store unreachable: {exc}; retrying in {wait:g} s",
                  file=sys.stderr)
            wait = min(max(wait * 2, args.interval), RETRY_MAX_S)
        time.sleep(wait)
