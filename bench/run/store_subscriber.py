"""The store as a subscriber of run records: each record becomes its row as it arrives.

Samples go through the store's ``SampleWriter`` (committed at least every half second);
everything else is written at once.  ``open_run`` creates the run's row first, because the
store numbers runs (``R-YYYYMMDD-NNNN``) and every record carries that number.

A write that fails (the disk full, an I/O error) raises ``StoreWriteError`` to whoever
emitted the record, which ends the run; from then on the subscriber keeps what it still
can without raising again, so the engine's teardown (stop the table, record the end) runs
to its end, and it records the run failed with the reason.  ``error()`` is then the one
line for the user.
"""

from __future__ import annotations

import contextlib
import errno
import sqlite3
from typing import Any

from bench.errors import StoreWriteError, UserInputError
from bench.integrity.chain import Sealer
from bench.outcomes import RunStatus, Verdict
from bench.run import records as rec
from bench.run.calibrations import APPLIED_EVENT
from bench.store import FREE_SPACE_MARGIN_BYTES, RunRef, SampleWriter, Store, StoreError

WRITE_ERRORS = (OSError, sqlite3.Error, StoreError)
SQLITE_FULL = 13


def is_full(exc: BaseException) -> bool:
    """Did ``exc`` (or what caused it) come from a full disk or store?"""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, sqlite3.Error) and (
                getattr(seen, "sqlite_errorcode", None) == SQLITE_FULL
                or "database or disk is full" in str(seen)):
            return True
        if isinstance(seen, OSError) and seen.errno == errno.ENOSPC:
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _root(exc: BaseException) -> BaseException:
    """The SQLite or OS error behind a ``StoreError`` (its message repeats the run)."""
    while isinstance(exc, StoreError) and exc.__cause__ is not None:
        exc = exc.__cause__
    return exc


class StoreSubscriber:
    """Writes one run's records into ``store`` (a critical subscriber: errors propagate)."""

    def __init__(self, store: Store, sealer: Sealer | None = None) -> None:
        self.store = store
        self.sealer = sealer  # the bench key: seals the run when it ends
        self.run: RunRef | None = None
        self._writer: SampleWriter | None = None
        self.failure: BaseException | None = None  # the first write that failed
        self.end_recorded = False
        self.stop_confirmed = True

    @property
    def outcome(self) -> str:
        """The run's outcome once a write failed: ``store full: …`` or ``store write
        failed: …``."""
        assert self.failure is not None
        root = _root(self.failure)
        return f"{'store full' if is_full(root) else 'store write failed'}: {root}"

    def open_run(self, procedure: str, version: str, parameters: dict[str, Any],
                 bench_config: dict[str, Any], devices: dict[str, Any], operator: str,
                 station: str) -> RunRef:
        try:
            self.run = self.store.create_run(procedure, version, parameters, bench_config,
                                             devices, operator, station=station)
        except WRITE_ERRORS as exc:  # nothing ran, nothing recorded
            raise UserInputError(f"{self.store.path}: cannot record a new run ({exc}); "
                                 "free space on its disk or check its permissions") from None
        return self.run

    def flush(self) -> None:
        """Everything handed over so far committed."""
        if self._writer is not None:
            self._guarded(self._writer.flush)

    def __call__(self, record: rec.Record) -> None:
        if self.run is None:
            raise RuntimeError("open_run() first")
        if isinstance(record, rec.RunEnded):
            self._end(record)
        elif self.failure is None:
            self._guarded(lambda: self._write(record))
        else:  # the run is ending: keep what still fits, raise nothing more
            with contextlib.suppress(*WRITE_ERRORS, ValueError):
                self._write(record)

    def _guarded(self, write: Any) -> None:
        try:
            write()
        except WRITE_ERRORS as exc:
            self.failure = exc
            raise StoreWriteError(f"{self.store.path}: {self.outcome}") from exc

    def _write(self, record: rec.Record) -> None:
        run, store = self.run, self.store
        assert run is not None
        match record:
            case rec.SampleBatch(samples=samples):
                if self._writer is None:
                    self._writer = store.sample_writer(run)
                self._writer.add(samples)
            case rec.RunStarted():
                store.add_event(run, "info", f"magbench {record.software_version}: "
                                f"{record.procedure} v{record.procedure_version} started at "
                                f"{record.station} by {record.operator}")
            case rec.StepStarted():
                store.add_event(run, "step", record.name, {"attempt": record.attempt})
            case rec.LogLine():
                store.add_event(run, record.level, record.message,
                                dict(record.data) if record.data else None)
            case rec.Prompted():
                data: dict[str, Any] = {"kind": record.prompt_kind, **record.data}
                if record.options:
                    data["options"] = list(record.options)
                store.add_event(run, "prompt", record.message, data)
            case rec.Answered():
                store.add_event(run, "answer", record.answer, {"kind": record.prompt_kind})
            case rec.Faulted():
                store.add_event(run, "fault", f"{record.step}: {record.message}",
                                {"type": record.error_type, "kind": record.error_kind,
                                 "attempt": record.attempt})
            case rec.Recovered():
                store.add_event(run, "recovery", f"{record.step}: {record.action}",
                                {"attempt": record.attempt})
            case rec.DeviceEvent():
                store.add_event(run, "device", f"{record.device}: {record.message}",
                                dict(record.data) or None)
            case rec.MeasurementTaken():
                store.add_measurement(run, record)
            case rec.CalibrationComputed():
                store.add_result(run, record.result)
            case rec.CalibrationApplied(applied=applied):
                store.add_event(run, APPLIED_EVENT, f"applied: {applied.describe()}",
                                applied.to_dict())
            case _:
                pass  # progress lines are not kept

    def _end(self, record: rec.RunEnded) -> None:
        """Record how the run ended; never raises for a store failure (``error()`` then
        says what happened): the end is written best effort, and a run whose end cannot be
        written is marked interrupted at the next start."""
        assert self.run is not None
        self.stop_confirmed = record.stop_confirmed
        if self.failure is None and self._writer is not None:
            with contextlib.suppress(StoreWriteError):
                self.flush()  # the last samples: a failure here fails the run too
        status, outcome, verdict = record.status, record.outcome, record.verdict
        if self.failure is not None:
            if self._writer is not None:  # its rows cannot go in: stop retrying them
                with contextlib.suppress(*WRITE_ERRORS):
                    self._writer.close()
            if status == RunStatus.FINISHED:
                status, outcome = RunStatus.FAILED, self.outcome
                verdict = Verdict.FAIL if verdict == Verdict.FAIL else Verdict.NONE
            elif not outcome.startswith("store "):
                outcome += f" ({self.outcome})"
        if not record.stop_confirmed:
            outcome += " (stop not confirmed: the device watchdog stops the table)"
        try:
            self.store.finish_run(self.run, status, outcome, verdict, self.sealer)
            self.end_recorded = True
        except StoreError:  # the end is recorded; the last samples were not
            self.end_recorded = True
            self.failure = self.failure or StoreError("the last samples were not stored")
        except WRITE_ERRORS as exc:
            self.failure = self.failure or exc

    def error(self) -> StoreWriteError | None:
        """The one line for the user after a store failure (None if there was none)."""
        if self.failure is None or self.run is None:
            return None
        store, uid = self.store, self.run.uid
        try:
            n = store.get_run(self.run).sample_count
            kept = f"the {n} samples committed before it are kept" if n else \
                "no samples were stored before it"
        except Exception:  # the store cannot even be read: say what is known
            kept = "the samples committed before it are kept"
        ended = "it is recorded failed" if self.end_recorded else \
            "its end could not be recorded (the next start marks it interrupted)"
        table = "the table is stopped" if self.stop_confirmed else \
            "the table stop was not confirmed (the device watchdog stops it)"
        try:
            free = f"{store.free_bytes() / 2**20:.0f} MB free"
        except OSError:
            free = "free space unknown"
        folder = store.path.resolve().parent
        return StoreWriteError(
            f"run {uid} stopped: {self.outcome} ({store.path}); {table}, {ended}, {kept}; "
            f"free space in {folder} ({free}; a run needs "
            f"{FREE_SPACE_MARGIN_BYTES / 2**20:.0f} MB) and start it again")
