"""The run engine: one run of one procedure, from the first step to a safe stop.

The engine hands the procedure a ``RunContext`` (drivers, store, operator channel, progress,
log) and guarantees the end: however the run ends (finished, failed, operator abort,
e-stop, lost link, Ctrl-C) the table is stopped first, then the outcome is recorded.  A
device fault inside a step pauses the run: the table is stopped and the operator chooses
to retry the step or abort, so a fault never corrupts the data already taken.
"""

from __future__ import annotations

import contextlib
import threading
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from bench import __version__
from bench.config import BenchConfig
from bench.geomag import ReferenceField
from bench.operator import Operator, OperatorAbort
from bench.procedure import Procedure
from bench.samples import SampleSet
from bench.store import RunRef, Store

T = TypeVar("T")
Progress = Callable[[str, float | None], None]  # (message, fraction done or None)


class StepFailed(Exception):
    """A step could not be completed and the operator did not retry it."""


@dataclass
class RunSummary:
    run: RunRef
    status: str  # finished, failed, aborted
    outcome: str
    results: dict[str, Any] = field(default_factory=dict)
    verdict: str | None = None  # pass / fail for verification runs


def _classify(exc: BaseException, stop_requested: bool = False) -> tuple[str, str]:
    """(status, outcome) for an exception that ended a run."""
    name = type(exc).__name__
    if isinstance(exc, OperatorAbort):
        return "aborted", f"operator abort: {exc}"
    if stop_requested:  # the table stop behind an abort ends a wait with some error
        return "aborted", f"operator abort: stopped by the operator ({name}: {exc})"
    if isinstance(exc, KeyboardInterrupt):
        return "aborted", "interrupted by Ctrl-C"
    if name == "EStopActive":
        return "aborted", f"e-stop: {exc}"
    if name in ("LinkLost", "SensorLinkLost"):
        return "failed", f"lost link: {exc}"
    return "failed", f"{name}: {exc}"


RECOVERABLE = ("DeviceFault", "WatchdogTripped", "WaitTimeout", "CommandRejected")
MAX_ATTEMPTS = 3


class RunContext:
    """What a procedure sees: drivers, operator, reference, tolerances, and the run's
    record.  It never sees the console or the database directly."""

    def __init__(self, run: RunRef, store: Store, turntable: Any, acquisition: Any,
                 operator: Operator, config: BenchConfig, reference: ReferenceField,
                 params: Mapping[str, Any], progress: Progress | None = None,
                 sim: Any = None, stop: threading.Event | None = None) -> None:
        self.run = run
        self.store = store
        self.turntable = turntable
        self.acquisition = acquisition
        self.operator = operator
        self.config = config
        self.reference = reference
        self.params = dict(params)
        self._progress = progress or (lambda message, fraction: None)
        self.sim = sim  # the simulated bench, when there is one (truth for reports only)
        # Simulated time runs faster than the wall clock; waits are given in wall seconds.
        self.speed = float(sim.clock.speed) if sim is not None else 1.0
        self.results: dict[str, Any] = {}
        self.verdict: str | None = None
        self.stop = stop or threading.Event()  # set by a console's abort button

    # --- record ------------------------------------------------------------------------
    def log(self, message: str, fraction: float | None = None, kind: str = "info") -> None:
        self.store.add_event(self.run, kind, message)
        self._progress(message, fraction)

    def wall_timeout(self, device_seconds: float, margin: float = 1.5) -> float:
        """A wall-clock timeout for something that takes ``device_seconds`` on the bench."""
        return device_seconds * margin / self.speed + 10.0

    def progress(self, message: str, fraction: float | None) -> None:
        """Progress only (not stored): for long steps."""
        self._progress(message, fraction)

    # --- operator ----------------------------------------------------------------------
    def prompt(self, message: str, kind: str = "info", **data: Any) -> None:
        self.store.add_event(self.run, "prompt", message, {"kind": kind, **data})
        self.operator.prompt(message, kind, data)
        self.store.add_event(self.run, "answer", "done", {"kind": kind})

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               **data: Any) -> str:
        self.store.add_event(self.run, "prompt", message, {"kind": kind, "options": list(options),
                                                          **data})
        answer = self.operator.choose(message, options, kind, data)
        self.store.add_event(self.run, "answer", answer, {"kind": kind})
        return answer

    # --- steps -------------------------------------------------------------------------
    def step(self, name: str, action: Callable[[], T], fraction: float | None = None) -> T:
        """Run one step; a device fault pauses the run and asks the operator."""
        attempt = 1
        while True:
            if self.stop.is_set():
                raise OperatorAbort("stopped by the operator")
            self.store.add_event(self.run, "step", name, {"attempt": attempt})
            self._progress(name, fraction)
            try:
                return action()
            except Exception as exc:
                if type(exc).__name__ not in RECOVERABLE or self.stop.is_set():
                    raise
                safe_stop(self.turntable, self)
                self.store.add_event(self.run, "fault", f"{name}: {exc}",
                                     {"type": type(exc).__name__, "attempt": attempt})
                answer = self.choose(f"{name} failed: {exc}. The table is stopped. Clear the "
                                     "cause, then retry the step or abort the run.",
                                     ["retry", "abort"], kind="fault", step=name)
                if answer != "retry" or attempt >= MAX_ATTEMPTS:
                    raise StepFailed(f"{name}: {exc}" + (f" ({attempt} attempts)"
                                                         if attempt > 1 else "")) from exc
                with contextlib.suppress(Exception):  # a fault leaves the axes disabled
                    self.turntable.fault_reset()
                    self.turntable.enable(None)
                attempt += 1

    @contextlib.contextmanager
    def recording(self, segment: str) -> Iterator[None]:
        """Samples that arrive inside the block are labelled ``segment``."""
        self.acquisition.set_segment(segment)
        try:
            yield
        finally:
            self.acquisition.set_segment(None)

    def samples(self, segments: Sequence[str] | None = None) -> SampleSet:
        """The run's stored samples (all, or of the given segments), flushed first."""
        self.acquisition.flush()
        return self.store.samples(self.run, segments=segments)


def safe_stop(turntable: Any, ctx: RunContext | None = None) -> bool:
    """Stop all motion, best effort; True if the stop was confirmed."""
    if turntable is None:
        return True
    try:
        turntable.stop_all()
        return True
    except Exception as exc:  # the link may be gone: the device watchdog stops it then
        if ctx is not None:
            with contextlib.suppress(Exception):
                ctx.store.add_event(ctx.run, "warning", f"stop failed: {exc}")
        return False


def run_procedure(procedure: Procedure, params: Mapping[str, Any], *, store: Store,
                  turntable: Any, acquisition: Any, operator: Operator, config: BenchConfig,
                  reference: ReferenceField, devices: Mapping[str, Any], operator_name: str,
                  progress: Progress | None = None, sim: Any = None,
                  stop: threading.Event | None = None) -> RunSummary:
    """Run ``procedure`` and record it; never returns with the table moving.

    ``stop``, when set from another thread (a console's abort), ends the run as aborted at
    the next step; the caller also stops the table so that a running wait ends at once.
    """
    run = store.create_run(procedure.name, procedure.version, dict(params), config.snapshot(),
                           dict(devices), operator_name)
    ctx = RunContext(run, store, turntable, acquisition, operator, config, reference, params,
                     progress, sim, stop)
    store.add_event(run, "info", f"magbench {__version__}: {procedure.name} "
                                 f"v{procedure.version} started")
    status, outcome = "finished", "completed"
    interrupted: BaseException | None = None
    try:
        acquisition.start(run)
        procedure.run(ctx, dict(params))
    except BaseException as exc:  # every way out ends here: stop first, then record
        status, outcome = _classify(exc, ctx.stop.is_set())
        if status == "failed":
            store.add_event(run, "error", outcome, {"traceback": traceback.format_exc()})
        if isinstance(exc, KeyboardInterrupt):
            interrupted = exc
    finally:
        stopped = safe_stop(turntable, ctx)
        with contextlib.suppress(Exception):
            acquisition.stop()
        if not stopped:
            outcome += " (stop not confirmed: the device watchdog stops the table)"
        store.finish_run(run, status, outcome)
    if interrupted is not None:
        raise interrupted
    return RunSummary(run, status, outcome, ctx.results, ctx.verdict)
