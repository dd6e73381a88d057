"""The pages' inputs checked before anything is looked up: a value that is not of its
field's form is a 400 with one line saying what the field takes (never a query with it)."""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Mapping

from bench.config import RUN_UID_PATTERN, STATION_CODE_PATTERN
from bench.outcomes import RUN_STATUSES, RUN_VERDICTS
from bench.store.runs import RunFilter

PAGE_SIZE = 50
MAX_PAGE = 1_000_000  # beyond any lab's history at 50 a page; larger is a mistake (400)
RUN_KEY = re.compile(rf"^(?:({STATION_CODE_PATTERN}):)?({RUN_UID_PATTERN}|[0-9]{{1,18}})$")
CERTIFICATE_NUMBER = re.compile(r"^[A-Z][A-Z0-9]{0,15}-[0-9]{4}-[0-9]{4,}$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")  # a procedure or a sub's serial
_STATION = re.compile(rf"^{STATION_CODE_PATTERN}$")
FILTERS = ("station", "procedure", "status", "verdict", "sub", "since", "until")


class BadInput(ValueError):
    """A request's value that is not of its field's form (HTTP 400)."""


def run_filter(query: Mapping[str, str]) -> tuple[RunFilter, int]:
    """The runs page's filters and page number from its query string."""
    unknown = sorted(set(query) - {*FILTERS, "page"})
    if unknown:
        raise BadInput(f"unknown parameter {unknown[0]!r}; the runs page takes "
                       f"{', '.join(FILTERS)} and page")
    values = {k: (query.get(k) or "").strip() or None for k in FILTERS}
    _check(values["station"], _STATION, "station", "a station code (B2)")
    _check(values["procedure"], _NAME, "procedure", "a procedure name")
    _check(values["sub"], _NAME, "sub", "a sub's serial number")
    for name, allowed in (("status", RUN_STATUSES), ("verdict", RUN_VERDICTS)):
        if values[name] is not None and values[name] not in {str(a) for a in allowed}:
            raise BadInput(f"{name} must be one of {', '.join(map(str, allowed))}")
    for name in ("since", "until"):
        if values[name] is not None:
            try:
                dt.date.fromisoformat(values[name] or "")
            except ValueError:
                raise BadInput(f"{name} must be a date, YYYY-MM-DD") from None
            if len(values[name] or "") != 10:
                raise BadInput(f"{name} must be a date, YYYY-MM-DD")
    return RunFilter(**values), page_number(query.get("page"))


def page_number(text: str | None) -> int:
    if text is None or text == "":
        return 1
    if not text.isdigit() or len(text) > 7 or not 1 <= int(text) <= MAX_PAGE:
        raise BadInput(f"page must be a whole number from 1 to {MAX_PAGE}")
    return int(text)


def run_key(text: str) -> tuple[str | None, str]:
    """(station code or None, the run's uid or id) of a run address."""
    m = RUN_KEY.match(text.upper())
    if m is None:
        raise BadInput("a run is addressed by its uid (R-YYYYMMDD-NNNN, R-YYYYMMDD-B2-NNNN, "
                       "B2:R-…) or id")
    return m[1], m[2]


def certificate_number(text: str) -> str:
    if not CERTIFICATE_NUMBER.match(text):
        raise BadInput("a certificate is addressed by its number (TCL-2026-0001)")
    return text


def _check(value: str | None, pattern: re.Pattern[str], name: str, what: str) -> None:
    if value is not None and not pattern.match(value):
        raise BadInput(f"{name} must be {what}")
