"""Reaching the lab store: its URL, a connection with timeouts, and the one error for a lab
that cannot be reached (exit 4).

psycopg is imported here, when a connection is made, and nowhere else: a bench without the
``lab`` extra runs, records and reads its journal as before.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from bench.config import BenchConfig, lab_url_problem
from bench.errors import LabUnreachable, UserInputError

if TYPE_CHECKING:
    import psycopg

ENV_URL = "MAGBENCH_LAB_URL"


def lab_url(config: BenchConfig, given: str | None = None) -> str:
    """The lab store's URL: ``given`` (``--url``), else ``MAGBENCH_LAB_URL``, else
    ``[lab] url``; refused (one line) when none is set or it holds a password."""
    url, where = next(((u, w) for u, w in ((given, "--url"),
                                            (os.environ.get(ENV_URL), ENV_URL),
                                            (config.lab.url, "[lab] url")) if u),
                      ("", ""))
    if not url:
        raise UserInputError("no lab store configured; set [lab] url in the configuration "
                             f"or {ENV_URL} (postgresql://USER@HOST/DB)")
    problem = lab_url_problem(url)
    if problem:
        raise UserInputError(f"{where}: {problem}")
    return url


def _psycopg() -> Any:
    try:
        import psycopg
    except ImportError:
        raise UserInputError("the lab store needs psycopg: pip install 'magbench[lab]'"
                             ) from None
    return psycopg


def connect(url: str, timeout_s: float = 10.0, *, autocommit: bool = False
            ) -> psycopg.Connection[Any]:
    """A connection, or ``LabUnreachable`` (one line) within about ``timeout_s``.

    ``connect_timeout`` bounds the whole handshake (a server that accepts and never answers
    included); off the local socket, TCP keep-alives and ``tcp_user_timeout`` end a
    connection whose server stopped answering mid-transaction instead of waiting forever.
    """
    psycopg = _psycopg()
    seconds = max(1, round(timeout_s))
    try:
        return psycopg.connect(url, connect_timeout=seconds, autocommit=autocommit,
                               keepalives=1, keepalives_idle=max(1, seconds // 2),
                               keepalives_interval=1, keepalives_count=3,
                               tcp_user_timeout=seconds * 1000,
                               application_name="magbench")
    except psycopg.OperationalError as exc:
        raise LabUnreachable(f"cannot reach the lab store at {redacted(url)}: "
                             f"{first_line(exc)}") from None


@contextlib.contextmanager
def lab_errors(url: str) -> Iterator[None]:
    """A connection lost inside the block becomes ``LabUnreachable`` (one line, exit 4)."""
    try:
        yield
    except LabUnreachable:
        raise
    except Exception as exc:
        if is_connection_error(exc):
            raise unreachable(exc, url) from None
        if isinstance(exc, _psycopg().errors.InsufficientPrivilege):
            raise UserInputError(f"the lab store refused this login: {first_line(exc)} (is "
                                 "the URL's login this bench's, or an approver's for an "
                                 "approval?)") from None
        raise


def unreachable(exc: BaseException, url: str) -> LabUnreachable:
    """A connection lost mid-work, as the one-line error (exit 4: nothing lost)."""
    return LabUnreachable(f"lost the lab store at {redacted(url)}: {first_line(exc)}")


def is_connection_error(exc: BaseException) -> bool:
    """A lost or failed connection (as opposed to an SQL error the data caused)."""
    psycopg = _psycopg()
    return isinstance(exc, psycopg.OperationalError | psycopg.InterfaceError) and not \
        isinstance(exc, psycopg.errors.LockNotAvailable | psycopg.errors.QueryCanceled)


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def redacted(url: str) -> str:
    """The URL without its query (socket folders, options): for messages."""
    return url.split("?", 1)[0]
