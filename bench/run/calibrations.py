"""A sub's calibrations: finding the one to apply, and what a run applied.

One lookup (``find_calibration``, ``auto_result``) serves the engine (a verification's
``ctx.find_calibration``), the certificates, the tool load and the demo.  What a run
applied is a typed record (``AppliedCalibration``): the procedure hands it to
``ctx.apply_calibration``, the engine records it as the run's ``applied`` event, and a
certificate reads it back with ``applied_calibration`` — no key looked for in log lines.
``REFERENCE_USED`` is the key of the run's configuration snapshot under which the engine
records the reference field as resolved for the run (certificates and reports read it).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from bench.errors import UserInputError
from bench.outcomes import RunStatus
from bench.store import Store
from bench.store.files import RunKey
from bench.store.schema import Run, StoredResult

CALIBRATION_PROCEDURE = "multi-position"  # whose auto result is a sub's calibration
REFERENCE_USED = "reference_used"  # the run's bench_config key for the resolved reference
TOOL_LOAD = "tool-load"  # the procedure name of a ``magbench tool load`` run
APPLIED_EVENT = "applied"  # the event kind that holds a run's AppliedCalibration
_LEGACY_KEY = "calibration_applied"  # runs recorded before: a log line's data named it


class CalibrationSource(StrEnum):
    """Where the calibrated field of a verification came from."""

    NONE = "none"  # as found: raw readings, K = I, b = 0
    BENCH = "bench"  # the bench's arithmetic K(m − b) on the raw readings
    TOOL = "tool"  # the sub's own corrected output, from its active calibration block


@dataclass(frozen=True)
class Calibration:
    """A sub's calibration as a verification applies it (``find_calibration``)."""

    run: str  # uid of the run that produced it
    K: np.ndarray
    b: np.ndarray
    sensor_serial: str | None


@dataclass(frozen=True)
class AppliedCalibration:
    """What a run applied to the sub's readings: its source, the calibration run (None as
    found) and K, b as applied; for the tool's output, its block and the run that loaded it."""

    source: CalibrationSource
    run: str | None
    K: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    block_crc: str | None = None  # the active block's CRC-32 (8 hex digits), tool only
    binary32: bool = False  # the sub stores the block as binary32 (tool only)
    load_run: str | None = None  # the tool-load run that loaded that block, if recorded

    @classmethod
    def as_found(cls) -> AppliedCalibration:
        return cls(CalibrationSource.NONE, None, _matrix(np.eye(3)), (0.0, 0.0, 0.0))

    @classmethod
    def of(cls, calibration: Calibration) -> AppliedCalibration:
        """The bench's arithmetic with ``calibration``."""
        return cls(CalibrationSource.BENCH, calibration.run, _matrix(calibration.K),
                   tuple(float(x) for x in calibration.b))

    def describe(self) -> str:
        if self.source == CalibrationSource.NONE:
            return "no calibration applied (as found: K = I, b = 0)"
        if self.source == CalibrationSource.BENCH:
            return f"the auto calibration of run {self.run}, applied by the bench"
        loaded = f", loaded by run {self.load_run}" if self.load_run else ""
        return (f"the sub's own corrected output: calibration {self.run} in its block "
                f"{self.block_crc}{loaded}")

    def to_dict(self) -> dict[str, Any]:
        return {"source": str(self.source), "run": self.run,
                "K": [list(row) for row in self.K], "b": list(self.b),
                "block_crc": self.block_crc, "binary32": self.binary32,
                "load_run": self.load_run}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AppliedCalibration:
        return cls(CalibrationSource(d["source"]), d.get("run"), _matrix(d["K"]),
                   tuple(float(x) for x in d["b"]), d.get("block_crc"),
                   bool(d.get("binary32", False)), d.get("load_run"))


def _matrix(K: Any) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(K, float))


def sensor_serial(run: Run) -> str | None:
    return ((run.devices or {}).get("sensor") or {}).get("serial")


def auto_result(store: Store, run: RunKey) -> StoredResult | None:
    """The ``auto`` result of a run (what a calibration run produced), or None."""
    return next((r for r in store.results(run) if r.method == "auto"), None)


def find_calibration(store: Store, sensor: str | None, run: str | None = None) -> Calibration:
    """The ``auto`` calibration of the sub with serial ``sensor``: from ``run`` if given (it
    must be that sub's), else its latest finished multi-position run."""
    if run:
        found = store.get_run(run)
        if found.procedure != CALIBRATION_PROCEDURE or found.status != RunStatus.FINISHED:
            raise UserInputError(f"run {found.uid} is a {found.status} {found.procedure} "
                                 f"run; give a finished {CALIBRATION_PROCEDURE} run")
        serial = sensor_serial(found)
        if sensor is not None and serial is not None and serial != sensor:
            raise UserInputError(f"run {found.uid} calibrated sub {serial}, but sub "
                                 f"{sensor} is on the bench; give a run of this sub")
    else:
        latest = store.latest_run(CALIBRATION_PROCEDURE, RunStatus.FINISHED,
                                  sensor_serial=sensor)
        if latest is None:
            raise UserInputError(f"no finished {CALIBRATION_PROCEDURE} run of sub "
                                 f"{sensor} to verify; run {CALIBRATION_PROCEDURE} first "
                                 "or give --set calibration=RUN")
        found = latest
    auto = auto_result(store, found)
    if auto is None:
        raise UserInputError(f"run {found.uid} has no auto result to verify")
    return Calibration(found.uid, np.asarray(auto.K), np.asarray(auto.b), sensor_serial(found))


def find_load_run(store: Store, sensor: str, calibration: str, block_crc: str) -> str | None:
    """The latest finished, passed tool-load run that loaded calibration ``calibration``
    into sub ``sensor`` as the block with CRC-32 ``block_crc`` (8 hex digits), or None."""
    for run in store.list_runs(1000):  # newest first
        if run.procedure != TOOL_LOAD or run.status != RunStatus.FINISHED or \
                run.verdict != "pass" or sensor_serial(run) != sensor or \
                run.parameters.get("calibration") != calibration:
            continue
        if any(isinstance(e.data, dict) and e.data.get("block_crc") == block_crc
               for e in store.events(run)):  # the load's log line (README: JSON output)
            return run.uid
    return None


def applied_calibration(store: Store, run: Run) -> AppliedCalibration:
    """What a verification applied, as it recorded it; refused (UserInputError) for a run
    that did not record it."""
    for event in store.events(run, APPLIED_EVENT):
        return AppliedCalibration.from_dict(event.data)
    for event in store.events(run):  # recorded before the typed record: a log line's data
        if isinstance(event.data, dict) and _LEGACY_KEY in event.data:
            uid = event.data[_LEGACY_KEY]
            if uid is None:
                return AppliedCalibration.as_found()
            return AppliedCalibration(CalibrationSource.BENCH, uid,
                                      _matrix(event.data["K"]),
                                      tuple(float(x) for x in event.data["b"]))
    raise UserInputError(f"run {run.uid} does not say which calibration it applied; "
                         "verify again with this version of magbench")
