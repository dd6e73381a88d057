"""A run's samples: written through a buffered ``SampleWriter`` (the acquisition never waits
for the disk; committed at least every half second), read back as a ``SampleSet`` or CSV."""

from __future__ import annotations

import hashlib
import math
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bench.errors import UserInputError
from bench.outcomes import RunStatus
from bench.ports import Sample
from bench.reference.samples import SampleSet, save_csv
from bench.store.schema import (
    RunRef,
)

if TYPE_CHECKING:
    pass

from bench.store.files import RunKey, StoreError, StoreFile, _float_or_none, _space_hint


class Samples(StoreFile):
    """A run's samples."""

    def sample_writer(self, run: RunKey, max_delay_s: float = 0.5, max_rows: int = 1000
                      ) -> SampleWriter:
        """A buffered writer for a running run's samples (see ``SampleWriter``)."""
        found = self.get_run(run)
        if found.status != RunStatus.RUNNING:
            raise UserInputError(f"run {found.uid} has ended ({found.status}); samples are "
                                 "recorded only while a run is running")
        writer = SampleWriter(self, found.ref, max_delay_s, max_rows)
        self._writers.add(writer)
        return writer

    def _insert_samples(self, run: RunRef, rows: list[tuple[Any, ...]]) -> None:
        """One run's rows in one transaction with their chain record (holding the write
        lock, their ids are consecutive after the file's largest)."""
        with self._tx() as conn:
            [(top,)] = conn.execute("SELECT coalesce(max(id), 0) FROM samples").fetchall()
            conn.executemany(
                "INSERT INTO samples (run_id, seq, t_host_s, t_device_s, gx, gy, gz, mx, my,"
                " mz, temp_c, outer_deg, inner_deg, pair_bound_s, segment, flags) VALUES "
                "(?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
            self._link(conn, run.id, {"samples": (top + 1, top + len(rows))})

    def _sample_query(self, columns: str, run: RunKey, segments: str | Sequence[str] | None,
                      stride: int = 1) -> list[tuple[Any, ...]]:
        sql, args = f"SELECT {columns} FROM samples WHERE run_id = ?", [self._ref(run).id]
        if segments is not None:
            wanted = [segments] if isinstance(segments, str) else list(segments)
            sql += f" AND segment IN ({','.join('?' * len(wanted))})"
            args += wanted
        if stride > 1:  # every stride-th row (a run's rows have consecutive ids)
            sql += " AND id % ? = 0"
            args.append(stride)
        return self._rows(sql + " ORDER BY id", args)

    def samples(self, run: RunKey, segments: str | Sequence[str] | None = None, *,
                stride: int = 1) -> SampleSet:
        """The run's samples in arrival order, t_s = device time; optionally some segments,
        and only every ``stride``-th (a drawing of a long run: the web pages' report).

        An optional column (temperature, axis angles) is given only if every row has it.
        """
        return sample_set(self._sample_query(SAMPLE_SET_COLUMNS, run, segments, stride))

    def sample_rows(self, run: RunKey, segments: str | Sequence[str] | None = None, *,
                    stride: int = 1) -> list[Sample]:
        """Every stored sample of the run (every ``stride``-th), in arrival order."""
        return sample_list(self._sample_query(SAMPLE_COLUMNS, run, segments, stride))

    def segments(self, run: RunKey) -> list[str]:
        """The run's segment labels in the order they were first recorded."""
        rows = self._query("SELECT segment FROM samples WHERE run_id = ? AND segment IS NOT "
                           "NULL GROUP BY segment ORDER BY min(id)", (self._ref(run).id,))
        return [r[0] for r in rows]

    def export_csv(self, run: RunKey, path: str | Path,
                   segments: str | Sequence[str] | None = None) -> int:
        """Write the ``magbench calibrate`` CSV of a run's samples; returns the row count."""
        ref, path = self._ref(run), Path(path)
        data = self.samples(ref, segments)
        if len(data) == 0:
            which = "" if segments is None else f" in segment(s) {segments!r}"
            have = self.segments(ref)
            hint = f" (its segments: {', '.join(have)})" if segments is not None and have \
                else ""
            raise UserInputError(f"run {ref.uid} has no samples{which}{hint}; nothing to "
                                 "export")
        part = path.with_name(path.name + ".part")  # save_csv's temporary name
        try:
            save_csv(data, path)  # renamed into place once complete: never half a file
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as exc:
            part.unlink(missing_ok=True)
            raise UserInputError(f"{path}: cannot write the CSV ({exc.strerror or exc}); "
                                 "check that the folder exists, is writable and has space"
                                 ) from None
        if self.read_only:
            return len(data)  # the audit trail cannot be written; the notes say so
        try:
            with self._tx() as conn:
                self._audit(conn, "export.csv", ref.id, {"path": str(path.resolve()),
                                                         "rows": len(data), "sha256": digest,
                                                         "segments": segments})
        except sqlite3.Error as exc:  # every export is in the audit trail, or not done
            path.unlink(missing_ok=True)
            raise UserInputError(f"{path}: not exported: the store could not record the "
                                 f"export in its audit trail ({exc}); "
                                 f"{_space_hint(self.path)}") from None
        return len(data)


# what ``samples`` and ``sample_rows`` read, in this order (the lab reader reads the same)
SAMPLE_SET_COLUMNS = ("t_device_s, gx, gy, gz, mx, my, mz, temp_c, outer_deg, inner_deg, "
                      "pair_bound_s")
SAMPLE_COLUMNS = ("t_host_s, t_device_s, seq, gx, gy, gz, mx, my, mz, temp_c, flags, "
                  "outer_deg, inner_deg, pair_bound_s, segment")


def sample_set(rows: Sequence[Sequence[Any]]) -> SampleSet:
    """A SampleSet of rows of ``SAMPLE_SET_COLUMNS``; an optional column (temperature, axis
    angles) only if every row has it."""
    a = np.array(rows, dtype=float).reshape(len(rows), 11)

    def optional(i: int) -> np.ndarray | None:
        return None if np.isnan(a[:, i]).any() else a[:, i].copy()

    return SampleSet(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy(), optional(7),
                     optional(8), optional(9), optional(10))


def sample_list(rows: Sequence[Sequence[Any]]) -> list[Sample]:
    """Samples of rows of ``SAMPLE_COLUMNS``."""
    return [Sample(r[0], r[1], r[2], (r[3], r[4], r[5]), (r[6], r[7], r[8]), *r[9:])
            for r in rows]


@dataclass
class WriterStats:
    rows_committed: int = 0
    commits: int = 0
    total_commit_s: float = 0.0
    max_commit_s: float = 0.0


class SampleWriter:
    """Buffers one run's samples and commits them from a background thread.

    ``add()`` never touches the disk, so the acquisition thread is not held up by a commit
    or by a reader.  A commit happens once the oldest buffered row is ``max_delay_s`` old or
    ``max_rows`` rows are waiting, and on ``flush()`` / ``close()``.  If a commit fails the
    rows stay buffered and are retried; ``add()`` and ``flush()`` raise ``StoreError`` until
    a retry succeeds, so the engine learns of it at once.
    """

    def __init__(self, store: Samples, run: RunRef, max_delay_s: float = 0.5,
                 max_rows: int = 1000) -> None:
        self.store, self.run = store, run
        self.max_delay_s, self.max_rows = max_delay_s, max_rows
        self.stats = WriterStats()
        self._cond = threading.Condition()
        self._buffer: list[tuple[Any, ...]] = []
        self._oldest = 0.0  # monotonic arrival time of the oldest buffered row
        self._added = self._committed = self._wanted = 0  # row counts
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._loop, daemon=True,
                                        name=f"sample-writer-{run.uid}")
        self._thread.start()

    def add(self, rows: Sample | Iterable[Sample]) -> None:
        """Take one sample or many; ValueError for a non-finite value (nothing is taken)."""
        batch = [self._clean(rows)] if isinstance(rows, Sample) else \
            [self._clean(r) for r in rows]
        with self._cond:
            self._check()
            if not self._buffer:
                self._oldest = time.monotonic()
                self._cond.notify_all()  # start the clock of the flusher
            self._buffer.extend(batch)
            self._added += len(batch)
            lagging = len(self._buffer) >= self.max_rows
            if lagging:
                self._cond.notify_all()
        if lagging:  # let the flusher in: a tight producer would otherwise starve it
            time.sleep(0)

    def flush(self, timeout_s: float = 30.0) -> None:
        """Return once every row added so far is committed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            target = self._wanted = max(self._wanted, self._added)
            self._cond.notify_all()
            while self._committed < target:
                if self._error is not None:
                    raise StoreError(f"run {self.run.uid}: samples not stored: "
                                     f"{self._error}") from self._error
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StoreError(f"run {self.run.uid}: samples not committed within "
                                     f"{timeout_s:g} s")
                self._cond.wait(min(0.1, remaining))

    def close(self) -> None:
        """Commit what is buffered and stop the thread; later ``add()`` calls raise."""
        try:
            if not self._closed:
                self.flush()
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()
            self._thread.join()
            self.store._writers.discard(self)

    def __enter__(self) -> SampleWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check(self) -> None:
        if self._closed:
            raise StoreError(f"run {self.run.uid}: the sample writer is closed")
        if self._error is not None:
            raise StoreError(f"run {self.run.uid}: samples not stored: {self._error}") \
                from self._error

    def _clean(self, r: Sample) -> tuple[Any, ...]:
        """Plain Python types, checked here: a bad row must not poison a whole batch."""
        required = (float(r.host_time_s), float(r.device_time_s), *map(float, r.g_ms2),
                    *map(float, r.m_uT))
        if len(required) != 8 or not all(map(math.isfinite, required)):
            raise ValueError(f"sample seq={r.seq}: non-finite value in {required}")
        return (self.run.id, None if r.seq is None else int(r.seq), *required,
                _float_or_none(r.temp_c), _float_or_none(r.outer_deg),
                _float_or_none(r.inner_deg), _float_or_none(r.pair_bound_s), r.segment,
                int(r.status))

    def _due(self) -> bool:
        return bool(self._buffer) and (
            len(self._buffer) >= self.max_rows or self._wanted > self._committed
            or time.monotonic() >= self._oldest + self.max_delay_s)

    def _loop(self) -> None:
        with self._cond:
            while not (self._closed and not self._due()):
                if not self._due():
                    wait = self._oldest + self.max_delay_s - time.monotonic() \
                        if self._buffer else None
                    self._cond.wait(wait)
                    continue
                rows, self._buffer = self._buffer, []
                self._cond.release()  # add() goes on while the rows are written
                try:
                    start = time.perf_counter()
                    self.store._insert_samples(self.run, rows)
                    elapsed, error = time.perf_counter() - start, None
                except Exception as exc:  # keep the rows, retry after max_delay_s
                    elapsed, error = 0.0, exc
                finally:
                    self._cond.acquire()
                if error is None:
                    self._committed += len(rows)
                    self._error = None
                    s = self.stats
                    s.rows_committed, s.commits = s.rows_committed + len(rows), s.commits + 1
                    s.total_commit_s += elapsed
                    s.max_commit_s = max(s.max_commit_s, elapsed)
                else:
                    self._buffer = rows + self._buffer
                    self._error = error
                    self._oldest = time.monotonic()
                    self._cond.notify_all()
                    if self._closed:
                        return
                    self._cond.wait(self.max_delay_s)
                self._cond.notify_all()
