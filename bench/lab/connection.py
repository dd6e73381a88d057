"""Reaching the lab store: its URL, a connection with timeouts, and the one error for a lab
that cannot be reached (exit 4).

psycopg is imported here, when a connection is made, and nowhere else: a bench without the
``lab`` extra runs, records and reads its journal as before.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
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
    return with_tls(url, config.lab.ca_file)


def with_tls(url: str, ca_file: str | None) -> str:
    """``url`` as it is on the local socket; off it, with ``sslmode=verify-full`` against
    the lab's CA file (``ca_file``, else the URL's ``sslrootcert``).  A weaker ``sslmode``
    and a network URL without a CA file are refused (one line): the benches' rows and the
    logins' passwords cross the lab's network encrypted, to the lab's server only."""
    from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

    params = _conninfo(url)
    if on_local_socket(params):
        return url
    where = f"the lab store at {redacted(url)} is reached over the network"
    mode = params.get("sslmode")
    if mode not in (None, "verify-full"):
        raise UserInputError(f"{where}: sslmode={mode} is refused; it takes TLS with "
                             "sslmode=verify-full against the lab's CA ([lab] ca_file)")
    ca = ca_file or params.get("sslrootcert")
    if not ca:
        raise UserInputError(f"{where}: set [lab] ca_file to the lab's CA certificate (PEM) "
                             "for TLS with sslmode=verify-full")
    if not Path(ca).is_file():
        raise UserInputError(f"[lab] ca_file {ca}: no such file (the lab's CA certificate)")
    parts = urlsplit(url)
    query = [(k, v) for k, v in parse_qsl(parts.query) if k not in ("sslmode", "sslrootcert")]
    query += [("sslmode", "verify-full"), ("sslrootcert", ca)]
    return urlunsplit(parts._replace(query=urlencode(query)))


def on_local_socket(params: dict[str, str]) -> bool:
    """The connection goes to a unix socket (a host that is a folder, or none: libpq's
    default, unless PGHOST or PGHOSTADDR say otherwise)."""
    if params.get("hostaddr") or (not params.get("host") and os.environ.get("PGHOSTADDR")):
        return False
    host = params.get("host") or os.environ.get("PGHOST", "")
    return all(h == "" or h.startswith(("/", "@")) for h in host.split(","))


def _conninfo(url: str) -> dict[str, str]:
    try:
        return {k: str(v) for k, v in _psycopg().conninfo.conninfo_to_dict(url).items()}
    except _psycopg().ProgrammingError as exc:
        raise UserInputError(f"lab URL {redacted(url)}: {first_line(exc)}") from None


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
    url = with_tls(url, None)  # a URL made elsewhere than lab_url meets the same rule
    seconds = max(1, round(timeout_s))
    try:
        return psycopg.connect(url, connect_timeout=seconds, autocommit=autocommit,
                               keepalives=1, keepalives_idle=max(1, seconds // 2),
                               keepalives_interval=1, keepalives_count=3,
                               tcp_user_timeout=seconds * 1000,
                               application_name="magbench")
    except psycopg.OperationalError as exc:
        if any(m in str(exc) for m in _TLS_REFUSALS):
            raise UserInputError(
                f"the lab store at {redacted(url)} failed TLS verification against the CA "
                f"file {_conninfo(url).get('sslrootcert')}: {_tls_reason(exc)} (the wrong "
                "CA file, or not the lab's server)") from None
        raise LabUnreachable(f"cannot reach the lab store at {redacted(url)}: "
                             f"{first_line(exc)}") from None


# libpq's words for a server certificate that does not verify (a configuration or an
# impostor: not a lab that is away, so one line and exit 2, not a retry)
_TLS_REFUSALS = ("certificate verify failed", "does not match host name",
                 "root certificate file")


def _tls_reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return next((m for m in _TLS_REFUSALS if m in text), first_line(exc))


def tls_version(conn: Any) -> str | None:
    """The connection's TLS version as the server sees it (``TLSv1.3``), None without."""
    row = conn.execute("SELECT version FROM pg_stat_ssl WHERE pid = pg_backend_pid() "
                       "AND ssl").fetchone()
    conn.rollback()
    return None if row is None else str(row[0])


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
