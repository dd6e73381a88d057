"""The run engine: one run of one procedure, from the first step to a safe stop.

The engine hands the procedure a ``RunContext`` (the devices behind the core's ports, the
operator channel, the reference field, the tolerances) and guarantees the end: however the
run ends (finished, failed, operator abort, e-stop, lost link, Ctrl-C) the table is
stopped first, then the outcome is recorded.  A recoverable device error inside a step
pauses the run: the table is stopped and the operator chooses to retry the step or abort,
so a fault never corrupts the data already taken.

Everything the run produces leaves as run records (``bench.run.records``) to the subscribers:
the store first (critical: a record it cannot keep ends the run), then the caller's (the
CLI's progress, the console).  Procedures never see the store: they measure
(``ctx.measure``; the engine computes each verdict from the limits and the run's verdict
from those), record results (``ctx.record_result``) and look up a sub's calibration
(``ctx.find_calibration``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import getpass
import threading
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

from bench import __version__
from bench.acquisition.loop import Acquisition
from bench.acquisition.pairing import AngleRecorder
from bench.clock import Clock
from bench.config import BenchConfig
from bench.errors import StoreWriteError, Terminated, UserInputError
from bench.geomag import ReferenceField
from bench.integrity.chain import Sealer
from bench.outcomes import Measurement, RunStatus, Verdict, run_verdict
from bench.ports import (
    FAULT,
    LINK,
    REJECTED,
    SAFETY,
    TIMEOUT,
    DeviceError,
    Sample,
    SensorStream,
    ToolMemory,
    Turntable,
    TurntableStatus,
)
from bench.reference.samples import SampleSet
from bench.run import records as rec
from bench.run.calibrations import (
    REFERENCE_USED,
    AppliedCalibration,
    Calibration,
    find_calibration,
    find_load_run,
)
from bench.run.operator import Operator, OperatorAbort
from bench.run.plan import PlannedSolve
from bench.run.procedure import Procedure
from bench.run.store_subscriber import StoreSubscriber
from bench.store import RunRef, Store

if TYPE_CHECKING:
    from bench.calibration.api import CalibrationResult

T = TypeVar("T")
MAX_ATTEMPTS = 3


class StepFailed(Exception):
    """A step could not be completed and the operator did not retry it."""


class StopRequest(threading.Event):
    """A run's stop signal (``RunContext.stop``): set from another thread (a console's
    abort, a signal's stopper), the run ends as aborted at its next step.  A stop for a
    signal carries the interrupt (``KeyboardInterrupt``, ``Terminated``): the run is then
    recorded as interrupted and the engine raises it once the run is recorded, as a Ctrl-C
    always ended the process (exit 130, 143).  Giving the interrupt alone (an attribute
    write, all a signal handler may do where it lands) already counts as set."""

    def __init__(self) -> None:
        super().__init__()
        self.interrupt: KeyboardInterrupt | None = None

    def request(self, interrupt: KeyboardInterrupt | None = None) -> None:
        if interrupt is not None and self.interrupt is None:
            self.interrupt = interrupt
        self.set()

    def is_set(self) -> bool:
        return self.interrupt is not None or super().is_set()


@dataclass
class Devices:
    """The bench as the engine sees it: the ports and the clock that times them."""

    turntable: Turntable
    sensor: SensorStream
    recorder: AngleRecorder  # polls the turntable's encoders for the pairing
    clock: Clock
    rate_hz: int
    tool: ToolMemory | None = None  # the sub's calibration memory (protocol 2), if it has one


@dataclass
class RunSummary:
    run: RunRef
    status: RunStatus  # finished, failed, aborted
    outcome: str
    verdict: Verdict  # pass, fail, none
    results: dict[str, Any] = field(default_factory=dict)


def classify(exc: BaseException, stop_requested: bool = False) -> tuple[RunStatus, str]:
    """(status, outcome) for an exception that ended a run."""
    name = type(exc).__name__
    if isinstance(exc, Terminated):
        return RunStatus.ABORTED, "terminated (SIGTERM)"
    if isinstance(exc, KeyboardInterrupt):
        return RunStatus.ABORTED, "interrupted by Ctrl-C"
    if isinstance(exc, OperatorAbort):
        return RunStatus.ABORTED, f"operator abort: {exc}"
    if stop_requested:  # the table stop behind an abort ends a wait with some error
        return RunStatus.ABORTED, f"operator abort: stopped by the operator ({name}: {exc})"
    if isinstance(exc, DeviceError) and exc.kind == SAFETY:
        return RunStatus.ABORTED, f"safety stop: {exc}"
    if isinstance(exc, DeviceError):
        label, text = _KIND_LABELS.get(exc.kind, "device error"), str(exc)
        return RunStatus.FAILED, text if text.startswith(label) else f"{label}: {text}"
    if isinstance(exc, StepFailed):
        return RunStatus.FAILED, f"step failed: {exc}"
    if isinstance(exc, UserInputError):
        return RunStatus.FAILED, str(exc)
    return RunStatus.FAILED, f"internal error ({name}): {exc}"  # a bug: the name helps the report


_KIND_LABELS = {LINK: "lost link", FAULT: "device fault", TIMEOUT: "timed out",
                REJECTED: "command rejected"}


class StoreLookup:
    """``RunLookup`` over the store: what a procedure may look up, before and during its run."""

    def __init__(self, store: Store, sensor_serial: str | None,
                 tool: ToolMemory | None = None) -> None:
        self.store, self.sensor_serial, self.tool = store, sensor_serial, tool

    def find_calibration(self, sensor: str | None, run: str | None = None) -> Calibration:
        """See ``bench.run.procedure.RunLookup.find_calibration``."""
        return find_calibration(self.store, sensor, run)

    def find_load_run(self, sensor: str, calibration: str, block_crc: str) -> str | None:
        """See ``bench.run.procedure.RunLookup.find_load_run``."""
        return find_load_run(self.store, sensor, calibration, block_crc)


class EngineContext:
    """What a procedure sees: the devices' ports, the operator, the reference, the
    tolerances, and the run's record.  It never sees the console or the database."""

    def __init__(self, run: RunRef, bus: rec.RecordBus, store_sub: StoreSubscriber,
                 devices: Devices, acquisition: Acquisition, operator: Operator,
                 config: BenchConfig, reference: ReferenceField, params: Mapping[str, Any],
                 sensor_serial: str | None, stop: threading.Event) -> None:
        self.run = run
        self.turntable = devices.turntable
        self.clock = devices.clock
        self.acquisition = acquisition
        self.operator = operator
        self.config = config
        self.reference = reference
        self.params = dict(params)
        self.sensor_serial = sensor_serial
        self.tool = devices.tool
        self.results: dict[str, Any] = {}
        self.stop = stop  # set by a console's abort button
        self._bus, self._store_sub, self._store = bus, store_sub, store_sub.store
        self._lookup = StoreLookup(store_sub.store, sensor_serial, devices.tool)
        self.verdicts: list[str] = []

    def _emit(self, cls: type[rec.Record], **fields: Any) -> None:
        self._bus.emit(cls(run=self.run.uid, t_s=self.clock.now(), **fields))

    # --- record ------------------------------------------------------------------------
    def log(self, message: str, fraction: float | None = None, kind: str = "info",
            data: Mapping[str, Any] | None = None) -> None:
        self._emit(rec.LogLine, level=kind, message=message, fraction=fraction, data=data)

    def progress(self, message: str, fraction: float | None, method: str | None = None,
                 method_fraction: float | None = None) -> None:
        """Progress only (not stored): for long steps; a solver's with its method and the
        fraction of its iterations done (a display's time left for solving)."""
        self._emit(rec.Progress, message=message, fraction=fraction, method=method,
                   method_fraction=method_fraction)

    def device_event(self, device: str, message: str, **data: Any) -> None:
        self._emit(rec.DeviceEvent, device=device, message=message, data=data)

    def timeout(self, device_seconds: float, margin: float = 1.5) -> float:
        """A timeout for something that takes ``device_seconds`` on the bench."""
        return device_seconds * margin + 10.0

    def measure(self, name: str, value: float, unit: str, low: float | None = None,
                high: float | None = None, station: str | None = None) -> Verdict:
        """Record a measured value with its limits; returns the verdict (pass/fail)."""
        measurement = Measurement.taken(name, value, unit, low, high, station)
        self.verdicts.append(measurement.verdict)
        self._emit(rec.MeasurementTaken, **measurement.as_measurement())
        return measurement.verdict

    def record_result(self, result: CalibrationResult) -> None:
        self._emit(rec.CalibrationComputed, result=result)

    def apply_calibration(self, applied: AppliedCalibration) -> None:
        """See ``bench.run.procedure.RunContext.apply_calibration``."""
        self._emit(rec.CalibrationApplied, applied=applied)

    # --- looking things up -------------------------------------------------------------
    def find_calibration(self, sensor: str | None, run: str | None = None) -> Calibration:
        """See ``bench.run.procedure.RunLookup.find_calibration``."""
        return self._lookup.find_calibration(sensor, run)

    def find_load_run(self, sensor: str, calibration: str, block_crc: str) -> str | None:
        return self._lookup.find_load_run(sensor, calibration, block_crc)

    # --- operator ----------------------------------------------------------------------
    def prompt(self, message: str, kind: str = "info", **data: Any) -> None:
        self._emit(rec.Prompted, message=message, prompt_kind=kind, data=data)
        self.operator.prompt(message, kind, data)
        self._emit(rec.Answered, answer="done", prompt_kind=kind)

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               **data: Any) -> str:
        self._emit(rec.Prompted, message=message, prompt_kind=kind, options=tuple(options),
                   data=data)
        answer = self.operator.choose(message, options, kind, data)
        self._emit(rec.Answered, answer=answer, prompt_kind=kind)
        return answer

    # --- steps -------------------------------------------------------------------------
    def step(self, name: str, action: Callable[[], T], fraction: float | None = None) -> T:
        """Run one step; a recoverable device error pauses the run and asks the operator."""
        attempt = 1
        while True:
            if self.stop.is_set():
                raise OperatorAbort("stopped by the operator")
            self._emit(rec.StepStarted, name=name, attempt=attempt, fraction=fraction)
            try:
                return action()
            except DeviceError as exc:
                if not exc.recoverable or self.stop.is_set():
                    raise
                safe_stop(self.turntable, self)
                self._emit(rec.Faulted, step=name, message=str(exc), error_kind=exc.kind,
                           error_type=type(exc).__name__, attempt=attempt)
                answer = self.choose(f"{name} failed: {exc}. The table is stopped. Clear the "
                                     "cause, then retry the step or abort the run.",
                                     ["retry", "abort"], kind="fault", step=name)
                if answer != "retry" or attempt >= MAX_ATTEMPTS:
                    raise StepFailed(f"{name}: {exc}" + (f" ({attempt} attempts)"
                                                         if attempt > 1 else "")) from exc
                with contextlib.suppress(DeviceError):  # a fault leaves the axes disabled
                    self.turntable.fault_reset()
                    self.turntable.enable(None)
                attempt += 1
                self._emit(rec.Recovered, step=name, action="retry", attempt=attempt)

    @contextlib.contextmanager
    def recording(self, segment: str) -> Iterator[None]:
        """Samples that arrive inside the block are labelled ``segment``."""
        self.acquisition.set_segment(segment)
        try:
            yield
        finally:
            self.acquisition.set_segment(None)

    def solving(self, solves: Sequence[PlannedSolve]) -> None:
        """See ``bench.run.procedure.RunContext.solving``."""
        self.acquisition.pause()

    def samples(self, segments: Sequence[str] | None = None) -> SampleSet:
        """The run's samples (all, or of the given segments), every one handed on first."""
        self._flush()
        return self._store.samples(self.run, segments=segments)

    def sample_records(self, segments: Sequence[str] | None = None) -> list[Sample]:
        """The run's samples as records (paired angles, time bounds, segments)."""
        self._flush()
        return self._store.sample_rows(self.run, segments)

    def _flush(self) -> None:
        self.acquisition.flush()
        self._store_sub.flush()


def safe_stop(turntable: Turntable | None, ctx: EngineContext | None = None) -> bool:
    """Stop all motion and wait until the device reports both axes at rest (on the run's
    clock, bounded by the deceleration the device reports); True if it did.  Best effort:
    a lost link can be neither stopped nor waited on (the device watchdog stops the table
    then), and that is logged and returned as False."""
    if turntable is None:
        return True
    try:
        turntable.stop_all()
        turntable.wait_stopped(None, stop_timeout(turntable.status()))
        return True
    except Exception as exc:
        if ctx is not None:
            with contextlib.suppress(Exception):
                ctx.log(f"the table is not confirmed at rest: {exc}", kind="warning")
        return False


def stop_timeout(status: TurntableStatus) -> float:
    """Seconds to allow for the table to come to rest after a stop: each axis decelerates
    at its ACCEL_LIMIT, with a margin for the polls and the link."""
    decel = max(abs(a.rate_deg_s) / a.accel_limit_deg_s2 if a.accel_limit_deg_s2 > 0 else 0.0
                for a in (status.outer, status.inner))
    return 1.5 * decel + 10.0


def _publish_plan(ctx: EngineContext, procedure: Procedure, params: Mapping[str, Any],
                  rate_hz: float) -> None:
    """The procedure's plan as a record; a plan that cannot be made is a warning, not a
    failed run (it only feeds the time left)."""
    try:
        plan = procedure.plan(dict(params), rate_hz)
    except Exception as exc:
        ctx.log(f"no plan for the time left: {type(exc).__name__}: {exc}", kind="warning")
        return
    if plan is not None:
        ctx._emit(rec.RunPlanned, plan=plan)


def describe(devices: Devices) -> dict[str, Any]:
    """Device identities for the run record (the sensor is asked; a failure raises)."""
    ident = devices.sensor.identify()
    table = devices.turntable.identity()
    return {"sensor": {"model": ident.model, "serial": ident.serial,
                       "firmware": ident.firmware, "protocol": ident.protocol},
            "turntable": {"endpoint": table.endpoint, "register_map": table.register_map,
                          "map_version": table.map_version}}


def run_procedure(procedure: Procedure, params: Mapping[str, Any], *, store: Store,
                  devices: Devices, operator: Operator, config: BenchConfig,
                  reference: ReferenceField, operator_name: str | None = None,
                  subscribers: Sequence[rec.Subscriber] = (),
                  stop: threading.Event | None = None,
                  sealer: Sealer | None = None) -> RunSummary:
    """Run ``procedure`` and record it; never returns with the table moving.

    ``stop``, when set from another thread (a console's abort), ends the run as aborted at
    the next step; the caller also stops the table so that a running wait ends at once.  A
    ``StopRequest`` that carries an interrupt (a signal, ``bench.app.runner``) ends it as
    interrupted, and the interrupt is raised once the run is recorded.
    A sensor that does not answer its identity request raises before any run is recorded,
    and so does a store whose disk has less than its margin free.  A store that stops
    taking the records (disk full) ends the run: the table is stopped, the run recorded
    failed as far as the store still can, and ``StoreWriteError`` raised (one line).
    ``sealer`` (the bench key) seals the run's records when it ends (``bench.integrity.chain``).
    """
    store.check_free_space()
    identities = describe(devices)
    procedure.preflight(StoreLookup(store, identities["sensor"]["serial"], devices.tool),
                        dict(params))
    operator_name = operator_name or getpass.getuser()
    station = config.station.name
    store_sub = StoreSubscriber(store, sealer)
    # the reference as resolved for this run (the model's value on its date), not only
    # how it is configured: a certificate states the field the run was compared with
    snapshot = {**config.snapshot(), REFERENCE_USED: dataclasses.asdict(reference)}
    run = store_sub.open_run(procedure.name, procedure.version, dict(params), snapshot,
                             identities, operator_name, station)
    bus = rec.RecordBus()
    bus.subscribe(store_sub, critical=True)
    for subscriber in subscribers:
        bus.subscribe(subscriber)
    clock = devices.clock
    acquisition = Acquisition(devices.sensor, devices.recorder, devices.rate_hz, clock)
    ctx = EngineContext(run, bus, store_sub, devices, acquisition, operator, config, reference,
                     params, identities["sensor"]["serial"],
                     stop if stop is not None else StopRequest())
    status, outcome = RunStatus.FINISHED, "completed"
    interrupted: BaseException | None = None
    with clock.actor():
        try:
            ctx._emit(rec.RunStarted, procedure=procedure.name,
                      procedure_version=procedure.version, parameters=dict(params),
                      station=station, operator=operator_name, sensor=identities["sensor"],
                      turntable=identities["turntable"], software_version=__version__)
            _publish_plan(ctx, procedure, params, devices.rate_hz)
            acquisition.start(lambda samples: ctx._emit(rec.SampleBatch,
                                                        samples=tuple(samples)),
                              on_event=ctx.device_event)  # a sub's reset, as it happens
            procedure.run(ctx, dict(params))
        except BaseException as exc:  # every way out ends here: stop first, then record
            # a signal's stop ends the run with whatever error the stop causes (the wait
            # that the table stop ends, the step that sees it): the signal is the cause
            signalled = getattr(ctx.stop, "interrupt", None)
            if store_sub.failure is not None:  # the store stopped taking the records
                status, outcome = RunStatus.FAILED, store_sub.outcome
            else:
                status, outcome = classify(signalled or exc, ctx.stop.is_set())
            if status == RunStatus.FAILED:
                with contextlib.suppress(StoreWriteError):  # error() below reports it
                    ctx._emit(rec.LogLine, level="error", message=outcome,
                              data={"traceback": traceback.format_exc()})
            if isinstance(exc, KeyboardInterrupt):
                interrupted = exc
        finally:
            try:
                stopped = safe_stop(devices.turntable, ctx)
            except KeyboardInterrupt as exc:  # a second Ctrl-C in the wait: record, raise
                stopped, interrupted = False, interrupted or exc
            with contextlib.suppress(Exception):
                acquisition.stop()
            with contextlib.suppress(Exception):
                ctx.device_event("sensor", "link counters at the end of the run",
                                 **devices.sensor.link_stats())
            verdict = run_verdict(ctx.verdicts, status)
            ctx._emit(rec.RunEnded, status=status, outcome=outcome, verdict=verdict,
                      stop_confirmed=stopped)
    interrupted = getattr(ctx.stop, "interrupt", None) or interrupted
    if interrupted is not None:
        raise interrupted
    store_error = store_sub.error()
    if store_error is not None:
        raise store_error
    return RunSummary(run, status, outcome, verdict, ctx.results)
