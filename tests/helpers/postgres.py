"""A throwaway PostgreSQL server for the lab-store tests (no tests here).

Debian's server binaries (the newest ``/usr/lib/postgresql/*/bin``, or ``MAGBENCH_PG_BIN``)
run ``initdb`` and ``pg_ctl`` in a short temporary folder: a unix socket only (its path is
at most 107 bytes), ``fsync=off``, trust authentication for ``magbench_admin``.  As root
they run as ``postgres`` (``initdb`` refuses root).  One server a test process (each xdist
worker starts its own, about 4 s); each test gets a database cloned from a template (about
0.1 s).  The server is stopped by the pid in ``postmaster.pid``, never by name.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ADMIN = "magbench_admin"
PREFIX = "mbpg"  # /tmp/mbpgXXXXXXXX: short, for the socket's path
PORT = 5432  # on the private socket folder only: no TCP listener


def pg_bin() -> Path | None:
    """The server binaries' folder, or None where PostgreSQL is not installed."""
    given = os.environ.get("MAGBENCH_PG_BIN")
    if given:
        return Path(given) if (Path(given) / "pg_ctl").is_file() else None
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"),
                   key=lambda p: int(p.parent.parent.name) if p.parent.parent.name.isdigit()
                   else 0)
    return found[-1].parent if found else None


class PgServer:
    """One server: ``start``, ``url(db)``, ``new_database``, ``stop_immediate``, ``stop``.

    With ``tls`` (a certificate and key file) it also listens on 127.0.0.1 at
    ``tcp_port``, TLS only, asking for a SCRAM password there (the socket stays trust)."""

    def __init__(self, bin_dir: Path, tls: tuple[Path, Path] | None = None) -> None:
        self.bin = bin_dir
        self.tls = tls
        self.tcp_port = _free_port() if tls else None
        self.dir = Path(tempfile.mkdtemp(prefix=PREFIX, dir="/tmp"))
        self.data = self.dir / "data"
        (self.dir / "owner").write_text(str(os.getpid()))  # the test process it serves
        self._as_postgres = os.geteuid() == 0
        if self._as_postgres:
            shutil.chown(self.dir, "postgres", "postgres")
        self._n = 0

    def _run(self, *argv: str) -> None:
        cmd = [str(self.bin / argv[0]), *argv[1:]]
        if self._as_postgres:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       cwd=self.dir)

    def init(self) -> None:
        self._run("initdb", "-D", str(self.data), "-U", ADMIN, "-A", "trust", "-E", "UTF8",
                  "--locale=C.UTF-8", "--no-sync")
        if self.tls:
            (self.data / "pg_hba.conf").write_text(
                "local all all trust\nhostssl all all 127.0.0.1/32 scram-sha-256\n")
            for i, src in enumerate(self.tls):  # the server's own copies, its user's
                dst = self.dir / ("server.crt", "server.key")[i]
                shutil.copyfile(src, dst)
                dst.chmod(0o600)
                if self._as_postgres:
                    shutil.chown(dst, "postgres", "postgres")

    def _options(self) -> str:
        base = f"-k {self.dir} -c fsync=off -c max_connections=60"
        if not self.tls:
            return f"-c listen_addresses='' -p {PORT} {base}"
        return (f"-c listen_addresses=127.0.0.1 -p {self.tcp_port} {base} -c ssl=on "
                f"-c ssl_cert_file={self.dir / 'server.crt'} "
                f"-c ssl_key_file={self.dir / 'server.key'}")

    def start(self) -> None:
        """Start (or restart after ``stop_immediate``) on the same socket."""
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.dir / "log"), "-w", "-o",
                  self._options(), "start")

    @property
    def pid(self) -> int | None:
        try:
            return int((self.data / "postmaster.pid").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://{ADMIN}@/{db}?host={self.dir}&port={self.tcp_port or PORT}"

    def tcp_url(self, login: str, db: str) -> str:
        """``login``'s URL over TCP (TLS) to ``localhost``, the name the certificate holds."""
        return f"postgresql://{login}@localhost:{self.tcp_port}/{db}"

    def new_database(self, template: str | None = None) -> str:
        """A fresh database (cloned from ``template`` if given); returns its URL."""
        import psycopg

        self._n += 1
        name = f"t{os.getpid()}_{self._n}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"'
                         + (f' TEMPLATE "{template}"' if template else ""))
        return self.url(name)

    def stop_immediate(self) -> None:
        """``pg_ctl stop -m immediate``: the postmaster and its backends die at once (as a
        crash would); ``start`` again recovers."""
        self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop by pid (SIGINT: a fast shutdown), wait for it, remove the folder."""
        pid = self.pid
        if pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGINT)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.05)
            else:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.dir, ignore_errors=True)


def stop_orphans() -> None:
    """Stop the servers of test processes that are gone (killed before their teardown):
    by the pid in their folder, never by name."""
    for folder in Path("/tmp").glob(f"{PREFIX}*"):
        try:
            owner = int((folder / "owner").read_text())
        except (OSError, ValueError):
            continue
        try:
            os.kill(owner, 0)
            continue  # its test process still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        orphan = PgServer.__new__(PgServer)
        orphan.dir, orphan.data = folder, folder / "data"
        orphan.stop()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def pg_server(bin_dir: Path, tls: tuple[Path, Path] | None = None) -> Iterator[PgServer]:
    stop_orphans()
    server = PgServer(bin_dir, tls)
    try:
        server.init()
        server.start()
        yield server
    finally:
        server.stop()
