"""Run records: everything a run produces leaves the engine as a typed, versioned record.

The engine and the acquisition emit; subscribers consume: the store (which keeps them),
the CLI's progress lines, the console, the nightly campaign.  A subscriber sees the records
of a run in the order they were emitted (sample batches come from the acquisition's thread,
the rest from the procedure's).  ``to_dict`` gives the JSON form (``schema_version``,
``record`` = the record's kind, then its fields) for tools outside this process.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from bench.outcomes import Measurement
from bench.ports import Sample
from bench.run.plan import Plan

if TYPE_CHECKING:
    from bench.calibration.api import CalibrationResult
    from bench.run.calibrations import AppliedCalibration

SCHEMA_VERSION = 1
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Record:
    """Common to every record: the run (its uid) and the run clock's time."""

    kind: ClassVar[str] = "record"
    run: str
    t_s: float

    def to_dict(self) -> dict[str, Any]:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {"schema_version": SCHEMA_VERSION, "record": self.kind, **fields}


@dataclass(frozen=True)
class RunStarted(Record):
    kind: ClassVar[str] = "run_started"
    procedure: str
    procedure_version: str
    parameters: Mapping[str, Any]
    station: str
    operator: str
    sensor: Mapping[str, Any]  # model, serial, firmware, protocol
    turntable: Mapping[str, Any]  # endpoint, register map and its version
    software_version: str


@dataclass(frozen=True)
class RunPlanned(Record):
    """The procedure's plan (its steps' durations, its methods), once, after
    ``RunStarted``; not stored: it is derived from the parameters, which are."""

    kind: ClassVar[str] = "run_planned"
    plan: Plan


@dataclass(frozen=True)
class StepStarted(Record):
    kind: ClassVar[str] = "step"
    name: str
    attempt: int
    fraction: float | None = None  # of the whole run, when the procedure knows it


@dataclass(frozen=True)
class Progress(Record):
    """A progress line that is not kept (a long step's inner progress)."""

    kind: ClassVar[str] = "progress"
    message: str
    fraction: float | None = None
    method: str | None = None  # a solver's progress: the method ...
    method_fraction: float | None = None  # ... and its iterations done of its iterations


@dataclass(frozen=True)
class LogLine(Record):
    kind: ClassVar[str] = "log"
    level: str  # info, warning, error
    message: str
    fraction: float | None = None
    data: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class Prompted(Record):
    kind: ClassVar[str] = "prompt"
    message: str
    prompt_kind: str  # move_magnet, reclamp, fault, ...
    options: tuple[str, ...] = ()  # a choice; empty: "do this, then say done"
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Answered(Record):
    kind: ClassVar[str] = "answer"
    answer: str
    prompt_kind: str


@dataclass(frozen=True)
class Faulted(Record):
    """A device error inside a step: the table was stopped and the operator is asked."""

    kind: ClassVar[str] = "fault"
    step: str
    message: str
    error_kind: str  # DeviceError.kind
    error_type: str
    attempt: int


@dataclass(frozen=True)
class Recovered(Record):
    kind: ClassVar[str] = "recovery"
    step: str
    action: str  # retry
    attempt: int  # the attempt that starts now


@dataclass(frozen=True)
class DeviceEvent(Record):
    kind: ClassVar[str] = "device"
    device: str  # sensor, turntable
    message: str
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SampleBatch(Record):
    kind: ClassVar[str] = "samples"
    samples: tuple[Sample, ...]


@dataclass(frozen=True)
class MeasurementTaken(Measurement, Record):
    """A measurement (its value, limits and the verdict the engine computed from them),
    taken in a run: the run and the time come first, as in every record."""

    kind: ClassVar[str] = "measurement"


@dataclass(frozen=True)
class CalibrationComputed(Record):
    kind: ClassVar[str] = "calibration"
    result: CalibrationResult


@dataclass(frozen=True)
class CalibrationApplied(Record):
    """What the run applies to the sub's readings (a verification's calibration)."""

    kind: ClassVar[str] = "calibration_applied"
    applied: AppliedCalibration


@dataclass(frozen=True)
class RunEnded(Record):
    kind: ClassVar[str] = "run_ended"
    status: str  # finished, failed, aborted
    outcome: str
    verdict: str  # pass, fail, none
    stop_confirmed: bool = True


Subscriber = Callable[[Record], None]


def after_samples(n: int, action: Callable[[], object], segment: str | None = None
                  ) -> Subscriber:
    """A subscriber that runs ``action`` once, when ``n`` samples (of ``segment``, or of
    any) were handed on: at a point of the run that lock-step makes exact (in the
    acquisition's thread), for injecting a fault there."""
    seen = 0
    done = False

    def on_record(record: Record) -> None:
        nonlocal seen, done
        if done or not isinstance(record, SampleBatch):
            return
        seen += sum(segment is None or s.segment == segment for s in record.samples)
        if seen >= n:
            done = True
            action()
    return on_record


class RecordBus:
    """Hands each record to every subscriber, in order, under one lock.

    A *critical* subscriber (the store) raises through to the emitter: a record that cannot
    be kept must stop the run.  Any other subscriber's error is logged and counted, so a
    broken progress display never stops a run.
    """

    def __init__(self) -> None:
        self._subscribers: list[tuple[Subscriber, bool]] = []
        self._lock = threading.RLock()
        self.errors = 0

    def subscribe(self, subscriber: Subscriber, critical: bool = False) -> None:
        with self._lock:
            self._subscribers.append((subscriber, critical))

    def emit(self, record: Record) -> None:
        with self._lock:
            for subscriber, critical in self._subscribers:
                if critical:
                    subscriber(record)
                    continue
                try:
                    subscriber(record)
                except Exception:
                    self.errors += 1
                    log.exception("record subscriber failed on %s", record.kind)
