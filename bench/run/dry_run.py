"""A procedure's plan from the procedure itself: its ``run()`` on a dry-run context.

``DryRun`` implements ``RunContext`` (``bench.run.procedure``) with no device, store or
operator behind it (Bluesky's ``summarize_plan``).  Each ``ctx.step`` becomes a planned
step (``bench.run.plan``) whose duration is the motion and the recording inside it: a move
timed by the motion profile it commands (``move_time``, from where the last one ended), a
recording by its sample count at the sensor's rate.  ``ctx.solving`` (the acquisition is
over, these methods come next) ends the dry run; the run's fraction reported by then is the
plan's ``acquisition_fraction``.

What the procedure reads back is nominal: the table reports itself homed (homing is not
planned: it depends on where the axes powered up) and at rest where it was sent; samples are
the reference field's directions spread over the sphere with gravity spread the same way
(every coverage check passes); a calibration looked up is the identity, and the sub's memory
holds it.  Measurements, logs, prompts and results are dropped.  So the plan is the run as
it goes when its data pass its checks; a check that fails ends the real run before its plan.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from bench.config import BenchConfig
from bench.geomag import ReferenceField
from bench.outcomes import Verdict, within
from bench.ports import Axis, AxisStatus, Sample, ToolBlock, TurntableIdentity, TurntableStatus
from bench.reference.angles import wrap180
from bench.reference.samples import SampleSet
from bench.run.calibrations import Calibration
from bench.run.plan import Plan, PlannedSolve, PlannedStep, move_time

T = TypeVar("T")
DRY_RUN = "dry run"  # the run uid, serial and source a dry run reports
NOMINAL = ReferenceField(50.0, 60.0, 0.0, DRY_RUN)
NOMINAL_SAMPLES = 400  # directions spread over the sphere: more than its coverage sections
GRAVITY_MS2 = 9.80665


class PlanComplete(BaseException):
    """The run reached its solving (``ctx.solving``): the dry run is over.  Not an
    ``Exception``, so no handler in a procedure takes it for a failure."""


def plan_of(run: Callable[[Any, dict[str, Any]], None], params: Mapping[str, Any],
            rate_hz: float) -> Plan:
    """The plan of ``run(ctx, params)``, from running it on a ``DryRun``."""
    ctx = DryRun(dict(params), rate_hz)
    with contextlib.suppress(PlanComplete):
        run(ctx, dict(params))
    return ctx.plan()


def nominal_samples(n: int = NOMINAL_SAMPLES) -> SampleSet:
    """``n`` samples whose field and gravity directions spread evenly over the sphere (a
    Fibonacci lattice; their means are off zero, so a station's mean has a direction)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    d = np.column_stack((np.sqrt(1.0 - z * z) * np.cos(phi), np.sqrt(1.0 - z * z) *
                         np.sin(phi), z))
    g = GRAVITY_MS2 * (d[:, [1, 2, 0]] + (0.0, 0.0, 1.0))
    m = NOMINAL.total_uT * (d + (1.0, 0.0, 0.0))
    return SampleSet(np.arange(n, dtype=float), g, m)


@dataclass
class _Axis:
    position_deg: float = 0.0  # where the last move ended (homed: 0)
    rate_deg_s: float = 0.0  # a rotation's, until it stops
    accel_deg_s2: float = 0.0  # the last commanded (the device keeps it)


class DryTurntable:
    """The ``Turntable`` port, timing each commanded move instead of making it."""

    def __init__(self, spend: Callable[[float], None]) -> None:
        self._spend = spend
        self._axes = {Axis.OUTER: _Axis(), Axis.INNER: _Axis()}

    def move_to(self, axis: Axis, angle_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None) -> None:
        """The outer axis turns the shortest way; the inner (the tilt) has its limits."""
        a = self._axes[axis]
        delta = angle_deg - a.position_deg
        if axis is Axis.OUTER:
            delta = float(wrap180(delta))
        self._move(a, delta, rate_deg_s, accel_deg_s2)
        a.position_deg = angle_deg % 360.0 if axis is Axis.OUTER else angle_deg

    def move_by(self, axis: Axis, delta_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None) -> None:
        a = self._axes[axis]
        self._move(a, delta_deg, rate_deg_s, accel_deg_s2)
        if axis is Axis.INNER:
            a.position_deg += delta_deg
        elif delta_deg % 360.0:  # a whole revolution ends where it began
            a.position_deg = (a.position_deg + delta_deg) % 360.0

    def _move(self, a: _Axis, delta_deg: float, rate: float | None,
              accel: float | None) -> None:
        if rate is None or accel is None:
            raise ValueError("a planned move states its rate and acceleration")
        a.accel_deg_s2 = accel
        self._spend(move_time(delta_deg, rate, accel))

    def rotate(self, axis: Axis, rate_deg_s: float, accel_deg_s2: float | None = None) -> None:
        """Up to ``rate_deg_s`` at ``accel_deg_s2`` (from rest)."""
        a = self._axes[axis]
        if accel_deg_s2 is None:
            raise ValueError("a planned rotation states its acceleration")
        a.rate_deg_s, a.accel_deg_s2 = rate_deg_s, accel_deg_s2
        self._spend(abs(rate_deg_s) / accel_deg_s2)

    def stop(self, axis: Axis) -> None:
        """Down from the axis's rate at its last acceleration."""
        a = self._axes[axis]
        if a.rate_deg_s:
            self._spend(abs(a.rate_deg_s) / a.accel_deg_s2)
        a.rate_deg_s = 0.0

    def stop_all(self) -> None:
        for axis in self._axes:
            self.stop(axis)

    def status(self) -> TurntableStatus:
        """Enabled, homed and at rest (or at rate) where the commands left it."""
        outer, inner = (self._axis_status(axis) for axis in (Axis.OUTER, Axis.INNER))
        return TurntableStatus(True, True, False, False, False, False, True, False, True,
                               False, 0, None, None, None, 0, outer, inner)

    def _axis_status(self, axis: Axis) -> AxisStatus:
        a = self._axes[axis]
        return AxisStatus(axis, a.position_deg, a.rate_deg_s, True, False, not a.rate_deg_s,
                          bool(a.rate_deg_s), True, False, False, False, False, False, 0,
                          False, 0, "rate" if a.rate_deg_s else "absolute", 0, 0, 0.0,
                          a.accel_deg_s2, None, None, None)

    def identity(self) -> TurntableIdentity:
        return TurntableIdentity(DRY_RUN, DRY_RUN, 0)

    # what takes no planned time: enabling, homing (not planned), waits (a move's time is
    # spent when it is commanded), resets
    def connect(self) -> None: ...
    def close(self) -> None: ...
    def enable(self, axis: Axis | None = None) -> None: ...
    def disable(self, axis: Axis | None = None) -> None: ...
    def fault_reset(self) -> None: ...
    def estop_reset(self) -> None: ...

    def read_positions(self) -> tuple[float, float, float | None]:
        return self._axes[Axis.OUTER].position_deg, self._axes[Axis.INNER].position_deg, None

    def home(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        return self.status()

    def wait_in_position(self, axis: Axis, timeout_s: float) -> TurntableStatus:
        return self.status()

    def wait_at_rate(self, axis: Axis, timeout_s: float) -> TurntableStatus:
        return self.status()

    def wait_homed(self, axis: Axis | None = None, timeout_s: float = 120.0
                   ) -> TurntableStatus:
        return self.status()

    def wait_stopped(self, axis: Axis | None = None, timeout_s: float = 30.0
                     ) -> TurntableStatus:
        return self.status()


class DryAcquisition:
    """The acquisition's side a procedure uses: a recording takes its samples' time."""

    def __init__(self, rate_hz: float, spend: Callable[[float], None]) -> None:
        self.rate_hz = rate_hz
        self._spend = spend

    def wait_samples(self, segment: str, n: int, timeout_s: float) -> None:
        self._spend(n / self.rate_hz)

    def set_segment(self, label: str | None) -> None: ...
    def pause(self) -> None: ...
    def flush(self) -> None: ...


class DryTool:
    """A sub's memory holding the dry run's (identity) calibration, valid."""

    corrected_flag = 1

    def active_block(self) -> ToolBlock:
        return ToolBlock("valid", DRY_RUN, "", 0, (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
                         (0.0, 0.0, 0.0))

    def set_corrected(self, corrected: bool) -> None: ...


class DryRun:
    """A ``RunContext`` that plans: see the module's docstring."""

    sensor_serial = DRY_RUN

    def __init__(self, params: dict[str, Any], rate_hz: float) -> None:
        self.params = params
        self.results: dict[str, Any] = {}
        self.stop = threading.Event()  # never set: nobody presses STOP ALL in a plan
        self.config = BenchConfig()
        self.reference = NOMINAL
        self.turntable = DryTurntable(self._spend)
        self.acquisition = DryAcquisition(rate_hz, self._spend)
        self.tool = DryTool()
        self._steps: list[PlannedStep] = []
        self._in_step = False
        self._solves: tuple[PlannedSolve, ...] = ()
        self._fraction = 0.0  # the run's, as its steps and log lines report it
        self._solving = False

    def plan(self) -> Plan:
        return Plan(tuple(self._steps), self._solves,
                    self._fraction if self._solving else 1.0)

    def _spend(self, seconds: float) -> None:
        if not self._in_step:
            raise ValueError("a move or a recording outside a step cannot be planned")
        last = self._steps[-1]
        self._steps[-1] = PlannedStep(last.name, last.duration_s + float(seconds))

    def _reached(self, fraction: float | None) -> None:
        if fraction is not None:
            self._fraction = max(self._fraction, fraction)

    # --- the run's shape ---------------------------------------------------------------
    def step(self, name: str, action: Callable[[], T], fraction: float | None = None) -> T:
        self._reached(fraction)
        self._steps.append(PlannedStep(name, 0.0))
        self._in_step = True
        try:
            return action()
        finally:
            self._in_step = False

    @contextlib.contextmanager
    def recording(self, segment: str) -> Iterator[None]:
        yield

    def solving(self, solves: Sequence[PlannedSolve]) -> None:
        self._solves, self._solving = tuple(solves), True
        raise PlanComplete

    def log(self, message: str, fraction: float | None = None, kind: str = "info",
            data: Mapping[str, Any] | None = None) -> None:
        self._reached(fraction)

    # --- nominal answers ---------------------------------------------------------------
    def samples(self, segments: Sequence[str] | None = None) -> SampleSet:
        return nominal_samples()

    def sample_records(self, segments: Sequence[str] | None = None) -> list[Sample]:
        return []  # nothing of a sample's own (its status bits, its angles) is known

    def find_calibration(self, sensor: str | None, run: str | None = None) -> Calibration:
        return Calibration(DRY_RUN, np.eye(3), np.zeros(3), sensor)

    def find_load_run(self, sensor: str, calibration: str, block_crc: str) -> str | None:
        return None

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               **data: Any) -> str:
        return options[0]

    def measure(self, name: str, value: float, unit: str, low: float | None = None,
                high: float | None = None, station: str | None = None) -> Verdict:
        return within(float(value), low, high)

    def timeout(self, device_seconds: float, margin: float = 1.5) -> float:
        return device_seconds  # nothing waits in a dry run

    # --- dropped: a plan records nothing ------------------------------------------------
    def progress(self, message: str, fraction: float | None, method: str | None = None,
                 method_fraction: float | None = None) -> None: ...
    def device_event(self, device: str, message: str, **data: Any) -> None: ...
    def record_result(self, result: Any) -> None: ...
    def apply_calibration(self, applied: Any) -> None: ...
    def prompt(self, message: str, kind: str = "info", **data: Any) -> None: ...
