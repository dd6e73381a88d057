"""The nightly page: every case's trend plots against its floor (``reports.nightly_report``'s
panels) and the last night's regressions, judged by the nightly's own rule and floors; with
``--nightly DIR`` also the last night's failed checks and the files it kept (by name)."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.app.nightly.history import floors_for
from bench.app.nightly.regression import judge
from bench.store import TrendRow

if TYPE_CHECKING:
    from bench.app.web.site import Web

_plots: dict[tuple[str, int, str], str | None] = {}  # (case, rows, last night) → PNG
_lock = threading.Lock()


def nightly_context(web: Web, rows: list[TrendRow]) -> dict[str, Any]:
    series: dict[str, dict[str, list[tuple[str, float | None]]]] = {}
    better: dict[tuple[str, str], str] = {}
    for row in rows:
        series.setdefault(row.case_id, {}).setdefault(row.metric, []).append(
            (row.night, row.value))
        better[row.case_id, row.metric] = row.better
    last = max((r.night for r in rows), default=None)
    cases = [{"case": cid, "plot": _plot(cid, metrics),
              "regressions": _regressions(cid, metrics, last, better)}
             for cid, metrics in sorted(series.items())]
    report = _last_report(web.nightly_dir)
    return {"night": last, "cases": cases, "report": report}


def _plot(case: str, metrics: dict[str, list[tuple[str, float | None]]]) -> str | None:
    from reports.nightly_report import trend_plot

    key = (case, sum(map(len, metrics.values())), max(n for v in metrics.values() for n, _ in v))
    with _lock:
        if key in _plots:
            return _plots[key]
    png = trend_plot(metrics)
    with _lock:
        _plots[key] = png
    return png


def _regressions(case: str, metrics: dict[str, list[tuple[str, float | None]]],
                 night: str | None, better: dict[tuple[str, str], str]) -> list[dict[str, Any]]:
    out = []
    for metric, values in sorted(metrics.items()):
        floors = floors_for(metric)
        tonight = [v for n, v in values if n == night]
        if floors is None or not tonight:
            continue
        j = judge([v for n, v in values if n != night], tonight[-1], better[case, metric],
                  floors[0], relative=floors[1])
        if j.status in ("regression", "improved"):
            out.append({"metric": metric, "status": j.status, "value": j.value,
                        "median": j.median, "threshold": j.threshold})
    return out


def _last_report(folder: Path | None) -> dict[str, Any] | None:
    """The failed and regressed cases of ``folder/nightly.json`` with what each kept."""
    if folder is None:
        return None
    try:
        doc = json.loads((folder / "nightly.json").read_text())
    except (OSError, ValueError) as exc:
        return {"error": f"{folder / 'nightly.json'}: cannot read it ({exc})", "cases": []}
    cases = [{"case": c.get("case_id"), "error": c.get("error"),
              "failed": [f"{x.get('name')}: {x.get('value')} vs {x.get('op')} {x.get('limit')}"
                         for x in c.get("checks", []) if not x.get("passed")],
              "regressions": [r.get("metric") for r in c.get("regressions", [])],
              "kept": [Path(k).name for k in c.get("kept", [])]}
             for c in doc.get("cases", [])
             if c.get("error") or not c.get("passed", True) or c.get("regressions")]
    return {"night": doc.get("night"), "cases": cases, "error": None}
