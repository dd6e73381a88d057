"""How a run ended and what it found: run statuses, verdicts and measurements, the one home
of each.

They are ``StrEnum``s, so the strings in the store, the JSON (``show --json``) and the
reports are the values themselves ("finished", "pass"): the public contracts did not change
when the literals became names.  The verdict of a measurement, of a run and of a
certificate's checks is computed here and nowhere else.  ``Measurement`` is the one shape of
a measured value: the run's record and the store's row derive from it, the reports draw it and
a certificate's check is made from it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields
from enum import StrEnum


class RunStatus(StrEnum):
    """A run's status: ``running`` until it ends, then how it ended."""

    RUNNING = "running"
    FINISHED = "finished"
    FAILED = "failed"
    ABORTED = "aborted"
    INTERRUPTED = "interrupted"  # marked at a later start: the process died mid-run


RUN_STATUSES = tuple(RunStatus)
END_STATUSES = (RunStatus.FINISHED, RunStatus.FAILED, RunStatus.ABORTED)  # a run ends as


class Verdict(StrEnum):
    """A verdict: a measurement's against its limits (pass, fail), a run's from its
    measurements (none without any), a certificate's check under a decision rule
    (undecided where the uncertainty allows no claim)."""

    PASS = "pass"
    FAIL = "fail"
    UNDECIDED = "undecided"
    NONE = "none"


MEASUREMENT_VERDICTS = (Verdict.PASS, Verdict.FAIL)  # a measurement gets one of these
RUN_VERDICTS = (Verdict.PASS, Verdict.FAIL, Verdict.NONE)  # a run gets one of these


def within(value: float, low: float | None, high: float | None) -> Verdict:
    """A measurement's verdict: pass if finite and inside its limits (either may be open)."""
    ok = math.isfinite(value) and (low is None or value >= low) and \
        (high is None or value <= high)
    return Verdict.PASS if ok else Verdict.FAIL


@dataclass(frozen=True)
class Measurement:
    """A measured value, its limits (either may be open) and the verdict it was given.

    ``bench.run.records.MeasurementTaken`` adds the run and the time it was taken,
    ``bench.store.StoredMeasurement`` the row's keys and when it was stored; neither restates
    these fields."""

    name: str
    value: float
    unit: str
    low: float | None
    high: float | None
    verdict: Verdict  # pass, fail (``MEASUREMENT_VERDICTS``)
    station: str | None  # the verification station, where there is one

    @classmethod
    def taken(cls, name: str, value: float, unit: str, low: float | None = None,
              high: float | None = None, station: str | None = None) -> Measurement:
        """The measurement with the verdict its limits give (``within``)."""
        value = float(value)
        return cls(name, value, unit, low, high, within(value, low, high), station)

    def as_measurement(self) -> dict[str, object]:
        """Its measurement's fields by name, without what a record or a row that derives
        from it adds (to build one from the other)."""
        return {f.name: getattr(self, f.name) for f in fields(Measurement)}


def overall(verdicts: Iterable[str]) -> Verdict:
    """Fail if any failed, else undecided if any is undecided, else pass."""
    found = set(verdicts)
    if Verdict.FAIL in found:
        return Verdict.FAIL
    return Verdict.UNDECIDED if Verdict.UNDECIDED in found else Verdict.PASS


def run_verdict(verdicts: Iterable[str], status: str) -> Verdict:
    """A run's verdict from its measurements': fail if any failed (however it ended); pass
    if it finished and every one passed; none without measurements or a finished end."""
    found = list(verdicts)
    if Verdict.FAIL in found:
        return Verdict.FAIL
    return overall(found) if found and status == RunStatus.FINISHED else Verdict.NONE


def run_state(status: str, verdict: str | None) -> str:
    """How a run ended and, where there is one, its verdict: ``finished FAIL``."""
    return status + (f" {verdict.upper()}" if verdict in MEASUREMENT_VERDICTS else "")
