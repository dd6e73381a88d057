"""Certificates against the lab store (issue 25): which store a certificate command uses.

With ``[lab] url`` (or ``MAGBENCH_LAB_URL``) set, only the lab numbers certificates:
``certificate issue`` syncs this bench first, refuses a run that has not arrived, and
issues under the lab's lock; ``approve | amend | withdraw | verify`` and ``tool load
CERTIFICATE`` find the certificate's station in the lab, so an office PC with only the lab's
URL and a keys folder runs them.  The lab unreachable is exit 4 and nothing is written
anywhere: there is never a fallback to the bench's own numbering.
"""

from __future__ import annotations

import contextlib
import getpass
import os
from collections.abc import Iterator
from typing import Any

from bench.config import BenchConfig
from bench.errors import UserInputError

ENV_URL = "MAGBENCH_LAB_URL"  # bench.lab.connection's (not imported: psycopg loads lazily)


def lab_configured(config: BenchConfig) -> bool:
    """Does this PC work against a lab store (``[lab] url`` or ``MAGBENCH_LAB_URL``)?"""
    return bool(os.environ.get(ENV_URL) or config.lab.url)


def _actor() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no login name in some containers
        return "unknown"


@contextlib.contextmanager
def bench_book(config: BenchConfig, run: str) -> Iterator[Any]:
    """This bench's station in the lab, synced first; ``run`` must have arrived there."""
    from bench.app.lab_commands import lab_connection
    from bench.app.sync_commands import sync_once
    from bench.lab.certificates import LabBook
    from bench.lab.sync import registered_station
    from bench.store import Store

    sync_once(config)
    with Store.open_reader(config.store.path) as journal:
        store_uid, local = journal.store_uid(), journal.get_run(run)
    with lab_connection(config) as (conn, url):
        station = registered_station(conn, store_uid, config.station.code)
        book = LabBook(conn, station, url, _actor())
        try:
            book.get_run(local.id)
        except UserInputError:
            raise UserInputError(f"run {local.uid} is not in the lab store yet; run "
                                 f"`magbench sync` on {station.code}") from None
        yield book


@contextlib.contextmanager
def office_book(config: BenchConfig, number: str) -> Iterator[Any]:
    """The lab station whose run certificate ``number`` rests on, from any PC."""
    from bench.app.lab_commands import lab_connection
    from bench.lab.certificates import LabBook, station_of_certificate

    with lab_connection(config) as (conn, url):
        yield LabBook(conn, station_of_certificate(conn, number), url, _actor())
