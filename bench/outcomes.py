"""How a run ended and what it found: run statuses and verdicts, the one home of both.

They are ``StrEnum``s, so the strings in the store, the JSON (``show --json``) and the
reports are the values themselves ("finished", "pass"): the public contracts did not change
when the literals became names.  The verdict of a measurement, of a run and of a
certificate's checks is computed here and nowhere else.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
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
