"""The store's file: where it lives, how it is opened (created, migrated, read-only), its
free space, its transactions and the audit trail every job writes into."""

from __future__ import annotations

import contextlib
import getpass
import json
import math
import os
import shutil
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from bench.errors import UserInputError
from bench.store.schema import (
    SCHEMA_VERSION,
    AuditEntry,
    Run,
    RunRef,
    check_identity,
    migrate,
)

if TYPE_CHECKING:
    pass


BUSY_TIMEOUT_S = 10.0
READABLE_SINCE = 2  # a read-only store this old still reads (v3 only added certificates)
MB = 1024 * 1024
FREE_SPACE_MARGIN_BYTES = 200 * MB
"""Free space a run needs on the store's disk before it starts.

A stored sample takes about 145 bytes (row and index, measured on a lock-step sweep), so a
run at the sub's top rate (100 Hz) for two hours stores about 100 MB; while a reader (the
console, ``magbench runs``) holds a snapshot the WAL cannot be checkpointed and grows by as
much again.  200 MB covers that with room for events and results; at the default 20 Hz it
is ten hours.  Below it a run would likely stop half way with the disk full.
"""




def default_store_path() -> Path:
    """Where the store lives unless the configuration says otherwise (relative to cwd)."""
    return Path("magbench-data") / "magbench.sqlite"


class StoreError(RuntimeError):
    """The store could not write (disk full, file locked too long, ...)."""


RunKey = RunRef | Run | int | str


RunKey = RunRef | Run | int | str


class StoreFile:
    """The connection and its lock, shared by the store's jobs (``bench.store.Store``)."""

    def __init__(self, conn: sqlite3.Connection, path: Path, actor: str,
                 read_only: bool = False, notes: Sequence[str] = ()) -> None:
        self.path = path
        self.actor = actor  # who the audit trail names for actions without an operator
        self.read_only = read_only  # opened with mode=ro: nothing is written, not even audit
        self.notes = list(notes)  # what a reader should be told about how it was opened
        self._conn = conn
        self._lock = threading.RLock()
        self._writers: set[Any] = set()  # the open sample writers (bench.store.samples)

    @classmethod
    def open(cls, path: str | Path | None = None, actor: str | None = None, *,
             read_only: bool = False, immutable: bool | None = None) -> Self:
        """Open (creating folders and file as needed) and migrate to the current schema.

        ``read_only``: open with ``mode=ro`` and write nothing (no migration, no audit);
        ``immutable`` (with it) also tells SQLite the file cannot change, which it needs
        where the folder is not writable (no -wal/-shm can be made there); ``None`` decides
        from the folder.  ``open_reader`` chooses between the two for the reading commands.
        """
        path = Path(default_store_path() if path is None else path)
        if path.is_dir():
            raise UserInputError(f"{path}: is a folder; give the store's file name, e.g. "
                                 f"{path / 'magbench.sqlite'}")
        if read_only:
            return cls._open_read_only(path, actor, immutable)
        if not path.exists():
            cls._create(path, actor)
        _refuse_empty(path)
        return cls._open_rw(path, actor)

    @classmethod
    def open_reader(cls, path: str | Path | None = None, actor: str | None = None) -> Self:
        """For ``runs``, ``show``, ``export``: read-write where the store can be written
        (so runs left by a dead process are marked interrupted), read-only where it cannot
        (read-only media, another user's folder), instead of failing to open it."""
        path = Path(default_store_path() if path is None else path)
        folder_ok = not path.parent.is_dir() or _writable(path.parent)
        if path.is_file() and not (folder_ok and _writable(path)):
            return cls.open(path, actor, read_only=True, immutable=not folder_ok)
        if not path.exists() and not folder_ok:
            raise UserInputError(f"{path}: no store there, and its folder is not writable; "
                                 "give the path of an existing store")
        return cls.open(path, actor)

    @classmethod
    def _connect(cls, target: str | Path, label: Path, uri: bool = False
                 ) -> sqlite3.Connection:
        try:
            if not uri:
                label.parent.mkdir(parents=True, exist_ok=True)
            return sqlite3.connect(target, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   check_same_thread=False, uri=uri)
        except (OSError, sqlite3.Error) as exc:
            raise UserInputError(f"{label}: cannot open the store ({exc}); check the path "
                                 "and its permissions") from None

    @classmethod
    def _open_rw(cls, path: Path, actor: str | None, label: Path | None = None) -> Self:
        label = label or path
        conn = cls._connect(path, label)
        try:
            check_identity(conn, str(label))  # before WAL mode changes a foreign file
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode != "wal":
                raise UserInputError(f"{label}: SQLite cannot use WAL mode here (got {mode}); "
                                     "put the store on a local disk")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            before, after = migrate(conn, label=str(label))
        except sqlite3.OperationalError as exc:  # locked, read-only, disk I/O ...
            conn.close()
            raise UserInputError(f"{label}: cannot open the store ({exc})") from None
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise UserInputError(f"{label}: not a magbench store ({exc}); give the path of a "
                                 "store made by magbench, or a new file name") from None
        except BaseException:
            conn.close()
            raise
        conn.row_factory = sqlite3.Row
        store = cls(conn, path, actor or _default_actor())
        if before != after:
            try:
                with store._tx() as c:
                    store._audit(c, "store.create" if before == 0 else "store.migrate", None,
                                 {"from_version": before, "to_version": after})
            except sqlite3.Error as exc:
                store.close()
                raise UserInputError(f"{label}: cannot write the store ({exc}); "
                                     f"{_space_hint(label)}") from None
        return store

    @classmethod
    def _create(cls, path: Path, actor: str | None) -> None:
        """A new store, built under a temporary name and linked into place only once it is
        complete: a crash, a full disk or another process opening the same path at that
        moment never sees a half-made (empty) file."""
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserInputError(f"{path}: cannot create its folder ({exc.strerror or exc}); "
                                 "check the path and its permissions") from None
        tmp = path.with_name(f".{path.name}.new-{os.getpid()}-{threading.get_ident()}")
        try:
            cls._open_rw(tmp, actor, label=path).close()
            try:
                os.link(tmp, path)  # fails if another process made it meanwhile: keep theirs
            except FileExistsError:
                pass
            except OSError:  # no hard links on this file system (FAT, some shares)
                if not path.exists():
                    os.replace(tmp, path)
        finally:
            for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
                with contextlib.suppress(OSError):
                    leftover.unlink(missing_ok=True)

    @classmethod
    def _open_read_only(cls, path: Path, actor: str | None, immutable: bool | None) -> Self:
        if not path.is_file():
            raise UserInputError(f"{path}: no store there (opened read-only, so none is "
                                 "created); give the path of an existing store")
        _refuse_empty(path)
        folder_ok = _writable(path.parent)
        notes = [f"{path}: read-only, opened without changing it; a run it shows as "
                 "`running?` was not checked (it may have ended without being closed)"]
        wal = Path(f"{path}-wal")
        if immutable is None:
            immutable = not folder_ok
        if immutable and wal.is_file() and wal.stat().st_size > 0:
            # commits still in the WAL are invisible to an immutable open; a plain mode=ro
            # open reads them if the -shm file is there to be read
            try:
                return cls._read_only(path, actor, False, notes)
            except UserInputError:
                notes.append(f"{wal} holds commits SQLite cannot read without writing to "
                             "the folder; they are not shown (copy the store with its -wal "
                             "file to a writable folder to see them)")
        return cls._read_only(path, actor, immutable, notes)

    @classmethod
    def _read_only(cls, path: Path, actor: str | None, immutable: bool,
                   notes: list[str]) -> Self:
        uri = path.resolve().as_uri() + "?mode=ro" + ("&immutable=1" if immutable else "")
        conn = cls._connect(uri, path, uri=True)
        try:
            version = check_identity(conn, str(path))
            if version < READABLE_SINCE:
                raise UserInputError(
                    f"{path}: store schema v{version} is older than this magbench's "
                    f"v{SCHEMA_VERSION} and the store is read-only, so it cannot be upgraded; "
                    "copy it to a writable folder and open it there")
            conn.execute("SELECT count(*) FROM runs").fetchone()  # reads the WAL, if any
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise UserInputError(f"{path}: cannot read the store read-only ({exc}); copy it "
                                 "to a writable folder and open it there") from None
        except BaseException:
            conn.close()
            raise
        conn.row_factory = sqlite3.Row
        return cls(conn, path, actor or _default_actor(), read_only=True, notes=notes)

    def free_bytes(self) -> int:
        """Free space on the store's disk, as this user may use it."""
        return shutil.disk_usage(self.path.resolve().parent).free

    def check_free_space(self, margin_bytes: int | None = None) -> int:
        """Refuse (UserInputError) when the store's disk has less than ``margin_bytes``
        (default ``FREE_SPACE_MARGIN_BYTES``) free: a run started there would likely stop
        half way.  Returns the free bytes."""
        margin = FREE_SPACE_MARGIN_BYTES if margin_bytes is None else margin_bytes
        folder = self.path.resolve().parent
        try:
            free = self.free_bytes()
        except OSError as exc:
            raise UserInputError(f"{folder}: cannot tell the free space of the store's "
                                 f"folder ({exc.strerror or exc})") from None
        if free < margin:
            raise UserInputError(f"only {_mb(free)} free in {folder}, below the "
                                 f"{_mb(margin)} a run needs; free some space or set "
                                 "[store] path to another disk")
        return free

    def close(self) -> None:
        """Flush and close every open sample writer, then the connection."""
        error: BaseException | None = None
        for writer in list(self._writers):
            try:
                writer.close()
            except Exception as exc:  # close the rest and the file anyway
                error = error or exc
        with self._lock:
            self._conn.close()
        if error is not None:
            raise error

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.rollback()
                raise

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, args).fetchall()

    def _rows(self, sql: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        """Plain tuples, for bulk reads (samples)."""
        with self._lock:
            cur = self._conn.execute(sql, args)
            cur.row_factory = None
            return cur.fetchall()

    def _audit(self, conn: sqlite3.Connection, action: str, run_id: int | None,
               detail: Any = None, actor: str | None = None) -> int:
        cur = conn.execute("INSERT INTO audit (t, actor, action, run_id, detail) VALUES "
                           "(?,?,?,?,?)", (_now(), actor or self.actor, action, run_id,
                                           _json_or_null(detail)))
        return int(cur.lastrowid)

    def store_uid(self) -> str | None:
        """The store's uuid4 (made once by the v5 migration; a copy of the file keeps it);
        None in a read-only store older than v5."""
        if not self._has_table("store_identity"):
            return None
        return str(self._rows("SELECT store_uid FROM store_identity")[0][0])

    def audit(self, run: RunKey | None = None) -> list[AuditEntry]:
        """The audit trail, oldest first: all of it, or one run's."""
        run_id = None if run is None else self._ref(run).id
        rows = self._query("SELECT * FROM audit WHERE ?1 IS NULL OR run_id = ?1 ORDER BY id",
                           (run_id,))
        return [AuditEntry(r["id"], r["t"], r["actor"], r["action"], r["run_id"],
                           _load(r["detail"])) for r in rows]


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _default_actor() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no login name in some containers
        return "unknown"


def _mb(n: int) -> str:
    return f"{n / MB:.0f} MB" if n >= 10 * MB else f"{n / MB:.1f} MB"


def _writable(path: Path) -> bool:
    """May this process write ``path`` (a file, or a folder to make files in)?  A read-only
    mount says no even to root."""
    return os.access(path, os.W_OK)


def _space_hint(path: Path) -> str:
    """What to do about a store that cannot be written, with the free space if known."""
    folder = path.resolve().parent
    try:
        free = f" ({_mb(shutil.disk_usage(folder).free)} free)"
    except OSError:
        free = ""
    return f"free space in {folder}{free} or check its permissions, then try again"


def _refuse_empty(path: Path) -> None:
    """An empty file is never a store (``Store._create`` links only complete ones): most
    likely a store lost in a copy or a full disk, so it is refused rather than refilled."""
    with contextlib.suppress(OSError):
        if path.is_file() and path.stat().st_size == 0:
            raise UserInputError(
                f"{path}: the file is empty (0 bytes), so it holds no magbench store; if it "
                "should hold runs, restore it from a backup, otherwise delete it or give "
                "another file name and magbench makes a new store")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, set | frozenset):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} cannot be stored as JSON")


def _json(value: Any) -> str:
    return json.dumps(value, default=_json_default, ensure_ascii=False)


def _json_or_null(value: Any) -> str | None:
    return None if value is None else _json(value)


def _load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _float_or_none(value: float | None) -> float | None:
    """None for a missing value (SQLite would store NaN as NULL anyway)."""
    if value is None:
        return None
    value = float(value)
    return None if math.isnan(value) else value


