"""What a procedure is: a named, versioned script with declared parameters.

Procedures are plain Python, step by step, over a ``RunContext`` (``bench.run.engine``); they
never open a port or a database themselves.  A procedure's parameters are one pydantic
model (``Parameters``): its fields, defaults, limits and descriptions are what ``--set``
checks before anything moves, what the console's form offers and what
``magbench procedures`` prints.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Protocol, TypeVar, get_args, get_origin

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from bench.errors import UserInputError
from bench.run import dry_run
from bench.run.calibrations import (
    CALIBRATION_PROCEDURE,
    AppliedCalibration,
    Calibration,
    CalibrationSource,
)
from bench.run.plan import Plan, PlannedSolve
from bench.validation import did_you_mean, first_error

if TYPE_CHECKING:
    import threading
    from collections.abc import Callable, Mapping

    from bench.acquisition.loop import Acquisition
    from bench.calibration.api import CalibrationResult
    from bench.config import BenchConfig
    from bench.geomag import ReferenceField
    from bench.ports import Sample, ToolMemory, Turntable
    from bench.reference.samples import SampleSet

T = TypeVar("T")
# the key of a log line's data that the certificate reads back: the segments a calibration
# fitted
FITTED_SEGMENTS = "fitted_segments"


class RunLookup(Protocol):
    """What a procedure may look up before its run starts (``Procedure.preflight``)."""

    sensor_serial: str | None  # the sub on the bench
    tool: ToolMemory | None  # its calibration memory and corrected output, if it has them

    def find_calibration(self, sensor: str | None, run: str | None = None) -> Calibration:
        """The ``auto`` calibration of the sub with serial ``sensor``: from ``run`` if
        given (it must be that sub's), else its latest finished multi-position run."""
        ...

    def find_load_run(self, sensor: str, calibration: str, block_crc: str) -> str | None:
        """The latest recorded tool-load run that loaded this block into this sub."""
        ...


class RunContext(RunLookup, Protocol):
    """What a procedure sees during its run: the devices' ports, the operator, the
    reference, the tolerances and the run's record; never the engine, the console or the
    store (``bench.run.engine.EngineContext`` implements it)."""

    turntable: Turntable
    acquisition: Acquisition
    config: BenchConfig
    reference: ReferenceField
    params: dict[str, Any]
    results: dict[str, Any]  # the methods' results, for the procedure's own summary
    stop: threading.Event  # set by a console's abort button

    def log(self, message: str, fraction: float | None = None, kind: str = "info",
            data: Mapping[str, Any] | None = None) -> None: ...

    def progress(self, message: str, fraction: float | None, method: str | None = None,
                 method_fraction: float | None = None) -> None: ...

    def device_event(self, device: str, message: str, **data: Any) -> None: ...

    def timeout(self, device_seconds: float, margin: float = 1.5) -> float: ...

    def measure(self, name: str, value: float, unit: str, low: float | None = None,
                high: float | None = None, station: str | None = None) -> str:
        """Record a measured value with its limits; returns the verdict (pass/fail)."""
        ...

    def record_result(self, result: CalibrationResult) -> None: ...

    def apply_calibration(self, applied: AppliedCalibration) -> None:
        """Record what the run applies to the sub's readings (a certificate reads it)."""
        ...

    def prompt(self, message: str, kind: str = "info", **data: Any) -> None: ...

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               **data: Any) -> str: ...

    def step(self, name: str, action: Callable[[], T], fraction: float | None = None) -> T:
        """Run one step; a recoverable device error pauses the run and asks the operator."""
        ...

    def recording(self, segment: str) -> contextlib.AbstractContextManager[None]:
        """Samples that arrive inside the block are labelled ``segment``."""
        ...

    def solving(self, solves: Sequence[PlannedSolve]) -> None:
        """The acquisition is over and the run solves next, with these methods: the engine
        pauses the sensor stream (nothing to measure while solving); a dry run's plan
        ends here (``bench.run.dry_run``)."""
        ...

    def samples(self, segments: Sequence[str] | None = None) -> SampleSet: ...

    def sample_records(self, segments: Sequence[str] | None = None) -> list[Sample]: ...


__all__ = ["CALIBRATION_PROCEDURE", "FITTED_SEGMENTS", "AppliedCalibration", "Calibration",
           "CalibrationSource", "Parameters", "Procedure", "RunContext", "RunLookup"]

SEED_MAX = 2**32 - 1  # the largest seed the CLI and the procedures accept


class Parameters(BaseModel):
    """Base of a procedure's parameters: known keys only, finite numbers only; text from
    ``--set`` is parsed (``6`` → 6.0, ``yes`` → True, ``1,2`` → (1.0, 2.0))."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _split_commas(value: Any) -> Any:
    if isinstance(value, str):
        return tuple(part.strip() for part in value.split(",") if part.strip())
    return value


def number_list(low: float, high: float, min_length: int = 1) -> Any:
    """A comma-separated list of finite numbers, each in [low, high]."""
    item = Annotated[float, Field(ge=low, le=high, allow_inf_nan=False)]
    return Annotated[tuple[item, ...], BeforeValidator(_split_commas),
                     Field(min_length=min_length)]


def choice_list(*choices: str) -> Any:
    """A comma-separated, non-empty list of names from ``choices``."""
    from typing import Literal

    return Annotated[tuple[Literal[choices], ...], BeforeValidator(_split_commas),  # type: ignore[valid-type]
                     Field(min_length=1)]


class NoParameters(Parameters):
    pass


@dataclass(frozen=True)
class ParameterInfo:
    """One parameter as the console and the help print it."""

    name: str
    default: Any
    help: str
    limits: str


class Procedure(ABC):
    name: ClassVar[str]
    version: ClassVar[str]
    summary: ClassVar[str]
    Parameters: ClassVar[type[Parameters]] = NoParameters
    # its ``run()`` can be dry-run for its plan (``plan``): it moves, records and solves
    # only through ``ctx`` and goes on with what a dry run reads back (``bench.run.dry_run``)
    planned: ClassVar[bool] = False

    def resolve(self, overrides: Sequence[str]) -> dict[str, Any]:
        """Defaults overridden by ``key=value`` strings, all checked: a UserInputError
        names the first bad one and what it allows."""
        given: dict[str, str] = {}
        fields = self.Parameters.model_fields
        for item in overrides:
            key, sep, text = item.partition("=")
            key = key.strip()
            if not sep or not key:
                raise UserInputError(f"--set {item}: write key=value")
            if key not in fields:
                raise UserInputError(f"--set {key}: {self.name} has no parameter {key!r}; "
                                     f"{did_you_mean(key, sorted(fields))}")
            given[key] = text.strip()
        try:
            model = self.Parameters.model_validate(given)
        except ValidationError as exc:
            raise UserInputError(first_error(
                exc, lambda loc: f"--set {loc[0]}={given[loc[0]]}",
                lambda loc: fields[loc[0]].description, show_input=False)) from None
        return model.model_dump()

    @classmethod
    def parameter_info(cls) -> list[ParameterInfo]:
        """The declared parameters, for help texts and forms."""
        out = []
        for name, f in cls.Parameters.model_fields.items():
            item = get_args(f.annotation)[:1]  # a list's items carry its limits
            metadata = [*f.metadata, *getattr(item[0] if item else None, "__metadata__", ())]
            metadata = [inner for m in metadata for inner in getattr(m, "metadata", [m])]
            limits = [f"{word} {getattr(m, attr)}" for m in metadata
                      for attr, word in (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<"))
                      if getattr(m, attr, None) is not None]
            if get_origin(f.annotation) is tuple:
                limits = [f"each {text}" for text in limits]
            default = f.default
            if isinstance(default, tuple):
                default = ",".join(f"{v:g}" if isinstance(v, float) else str(v)
                                   for v in default)
            out.append(ParameterInfo(name, default, f.description or "", ", ".join(limits)))
        return out

    def preflight(self, lookup: RunLookup, params: dict[str, Any]) -> None:
        """Check what needs the store or the devices before the run is recorded and the
        table moves (e.g. that the calibration to verify exists); raise UserInputError."""
        return None  # most procedures need nothing of the kind

    def plan(self, params: dict[str, Any], rate_hz: float) -> Plan | None:
        """The steps this run will take with their durations, and its methods, from the
        parameters and the sensor's rate (``bench.run.plan``): its own ``run()`` on a dry
        run (``bench.run.dry_run``) if ``planned``; None: no plan (the time left is then
        scaled from the time elapsed)."""
        return dry_run.plan_of(self.run, params, rate_hz) if self.planned else None

    @abstractmethod
    def run(self, ctx: RunContext, params: dict[str, Any]) -> None:
        """The steps.  Raise to fail; the engine stops the table however this ends."""
