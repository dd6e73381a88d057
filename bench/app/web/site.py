"""The application's state: the source, the templates, the vendored files and the caches."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jinja2 import Environment, FileSystemLoader, select_autoescape
from starlette.responses import HTMLResponse

from bench.app.web.auth import PasswordFile
from bench.app.web.checks import Checked, IntegrityChecks
from bench.app.web.report_cache import ReportCache
from bench.app.web.source import Source
from bench.config import STATION_CODE_PATTERN
from bench.lab.reader import lab_uid
from bench.store import Run

HERE = Path(__file__).parent
_CODE = re.compile(rf"^{STATION_CODE_PATTERN}$")
STATIC_TYPES = {"web.css": "text/css; charset=utf-8",
                "web.js": "text/javascript; charset=utf-8", "favicon.svg": "image/svg+xml"}


class Web:
    """The application's state: the source, the templates, the caches."""

    def __init__(self, source: Source, auth: PasswordFile | None = None) -> None:
        self.source, self.auth = source, auth
        self.templates = Environment(loader=FileSystemLoader(HERE / "templates"),
                                     autoescape=select_autoescape(default=True),
                                     trim_blocks=True, lstrip_blocks=True)
        self.templates.globals["run_href"] = run_href
        self.templates.globals["checked_at"] = checked_at
        self.reports = ReportCache()
        self.checks = IntegrityChecks()
        self._segments: dict[Any, list[str]] = {}  # a run's segment labels by run state
        self.static = {name: (HERE / "static" / name).read_bytes() for name in STATIC_TYPES}
        self.nightly_dir: Path | None = None  # --nightly DIR

    def segments(self, key: Any, read: Callable[[], list[str]]) -> list[str]:
        """A run's segment labels, kept by run state (a GROUP BY over all its samples)."""
        if key not in self._segments:
            if len(self._segments) > 10_000:
                self._segments.clear()
            self._segments[key] = read()
        return self._segments[key]

    def page(self, name: str, status: int = 200, **context: Any) -> HTMLResponse:
        html = self.templates.get_template(name).render(label=self.source.label, **context)
        return HTMLResponse(html, status_code=status)


def run_href(station: str, run: Run) -> str:
    """A run's page: its uid, with its station in front where the uid lacks it (B2:R-…)."""
    return f"/runs/{lab_uid(station, run.uid) if _CODE.match(station) else run.uid}"


def checked_at(checked: Checked) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(checked.at))
