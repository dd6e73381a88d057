"""Tonight's figures into the trend table, and each judged against its past nights.

The rule itself is pure math in ``bench.app.nightly.regression``; here are the per-metric
floors and the store.  Timings depend on the machine, so solver and CPU times get a wide
absolute floor and a 50 % relative one; wall times (the machine's load) are kept but never
judged.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict
from typing import Any

from bench.app.nightly.regression import RELATIVE, Judgement, judge
from bench.store import Store
from bench.store.schema import TrendRow

# metric name (its last part) → (absolute floor, relative floor)
FLOORS: dict[str, tuple[float, float]] = {
    "azimuth_deg": (0.002, RELATIVE), "heading_vs_encoder_deg": (0.002, RELATIVE),
    "azimuth_vs_floor": (0.05, RELATIVE), "field_rms_nT": (2.0, RELATIVE),
    "dip_rms_deg": (0.002, RELATIVE), "samples": (5.0, RELATIVE),
    "frames_lost": (3.0, RELATIVE), "frames_rejected": (3.0, RELATIVE),
    "bad_checksum": (3.0, RELATIVE), "recoveries": (0.5, RELATIVE),
    "table_stopped": (0.5, RELATIVE),
    "solve_s": (0.5, 0.5), "cpu_s": (5.0, 0.5),
}
NOT_JUDGED = ("wall_s",)


def floors_for(metric: str) -> tuple[float, float] | None:
    """The (absolute, relative) floors of a metric, or None when it is not judged."""
    key = metric.rsplit(".", 1)[-1]
    if key in NOT_JUDGED:
        return None
    return FLOORS.get(key, (1e-9, RELATIVE))


def trend_rows(cases: Iterable[dict[str, Any]], night: str, campaign: str,
               software_version: str, git_sha: str | None) -> list[TrendRow]:
    return [TrendRow(night, campaign, case["case_id"], metric, fig["value"], fig["unit"],
                     fig["better"], software_version, git_sha)
            for case in cases for metric, fig in sorted(case.get("figures", {}).items())]


def judge_cases(store: Store, cases: list[dict[str, Any]], night: str) -> list[dict[str, Any]]:
    """Each case's figures against the history (tonight's own rows left out); adds
    ``regressions`` to every case and returns every judgement as a flat list."""
    out = []
    for case in cases:
        past: dict[str, list[float | None]] = {}
        for row in store.trends(case_id=case["case_id"]):
            if row.night != night:
                past.setdefault(row.metric, []).append(row.value)
        case["regressions"] = []
        for metric, fig in sorted(case.get("figures", {}).items()):
            floors = floors_for(metric)
            if floors is None:
                continue
            j: Judgement = judge(past.get(metric, []), fig["value"], fig["better"], floors[0],
                                 relative=floors[1])
            doc = {"case_id": case["case_id"], "metric": metric, **asdict(j)}
            fig["judgement"] = j.status
            out.append(doc)
            if j.flagged:
                case["regressions"].append(doc)
    return out


def history(store: Store, case_ids: Iterable[str]) -> dict[str, dict[str, list[Any]]]:
    """Per case, per metric: [(night, value)] oldest first, for the report's trend plots."""
    out: dict[str, dict[str, list[Any]]] = {}
    for cid in case_ids:
        for row in store.trends(case_id=cid):
            out.setdefault(cid, {}).setdefault(row.metric, []).append((row.night, row.value))
    return out
