"""The nightly campaign's HTML report: tonight's table and the trends over past nights.

It sees plain data only (the campaign's document and the trend history as lists), so it
needs no store and no app: tonight's cases with their checks and regressions, then per case
the trend plots (azimuth error against the noise floor, field error, solver times, frames
lost and rejected).  One self-contained file: figures are inline PNGs.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping, Sequence
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# panel title → metric suffixes plotted in it (a method's figures are "<method>.<suffix>")
PANELS = (("azimuth error against the floor (deg)", ("azimuth_deg",), "floor.azimuth_deg"),
          ("field error rms (nT)", ("field_rms_nT",), "floor.field_rms_nT"),
          ("solver time (s)", ("solve_s",), None),
          ("frames lost and rejected", ("link.frames_lost", "link.frames_rejected"), None))

STYLE = """body{font-family:sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;font-size:0.85em}td,th{border:1px solid #ccc;padding:2px 6px}
th{background:#eee}.fail{background:#fdd}.pass{background:#dfd}.reg{background:#fec}
.small{font-size:0.8em;color:#555}img{max-width:100%}"""


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return base64.b64encode(buf.getvalue()).decode("ascii")


def trend_plot(series: Mapping[str, Sequence[tuple[str, float | None]]]) -> str | None:
    """One case's trend panels as a base64 PNG, or None without any history to plot."""
    nights = sorted({n for values in series.values() for n, _ in values})
    if len(nights) < 1:
        return None
    index = {n: i for i, n in enumerate(nights)}
    fig = Figure(figsize=(10, 2.4), dpi=80, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(PANELS))
    for ax, (title, suffixes, floor) in zip(axes, PANELS, strict=True):
        ax.set_title(title, fontsize=8, loc="left")
        ax.tick_params(labelsize=7)
        for metric, values in sorted(series.items()):
            if not any(metric == s or metric.endswith("." + s) for s in suffixes):
                continue
            if metric.startswith("floor."):
                continue
            pts = [(index[n], v) for n, v in values if v is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker=".", lw=1, label=metric)
        if floor and floor in series:
            pts = [(index[n], v) for n, v in series[floor] if v is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), "k--", marker="x", lw=1,
                        label="noise floor")
        if floor and all(v > 0 for line in ax.get_lines() for v in line.get_ydata()) \
                and ax.get_lines():
            ax.set_yscale("log")  # a method far off the floor must not flatten the rest
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
        step = max(1, len(nights) // 6)
        ax.set_xticks(range(0, len(nights), step),
                      [n[:10] for n in nights[::step]], fontsize=6, rotation=30)
        ax.grid(True, lw=0.3, alpha=0.5)
    return _png(fig)


def render(doc: Mapping[str, Any],
           history: Mapping[str, Mapping[str, Sequence[tuple[str, float | None]]]]) -> str:
    """The report of ``doc`` (what ``nightly.json`` holds) with ``history``: per case, per
    metric, (night, value) oldest first, tonight included."""
    e = html.escape
    cases = doc["cases"]
    rows = []
    for case in cases:
        failed = [c for c in case.get("checks", []) if not c["passed"]]
        regs = case.get("regressions", [])
        state = "ERROR" if case.get("error") else "FAIL" if failed else \
            "REGRESSION" if regs else "PASS"
        css = {"PASS": "pass", "REGRESSION": "reg"}.get(state, "fail")
        figs = case.get("figures", {})

        def fig(name: str, figs: Mapping[str, Any] = figs) -> str:
            v = figs.get(name, {}).get("value")
            return "" if v is None else f"{v:.4g}"

        notes = "; ".join([case["error"]] if case.get("error") else [] + [
            f"{c['name']}: {c['value']} vs {c['op']} {c['limit']}" for c in failed] + [
            f"regression {r['metric']}: {r['value']:.4g} vs median {r['median']:.4g}"
            for r in regs])
        kept = "<br>".join(e(k) for k in case.get("kept", []))
        rows.append(
            f"<tr class={css}><td>{e(case['case_id'])}</td><td>{state}</td>"
            f"<td>{e(str(case.get('status')))} / {e(str(case.get('verdict')))}</td>"
            f"<td>{fig('auto.azimuth_deg')}</td><td>{fig('floor.azimuth_deg')}</td>"
            f"<td>{fig('auto.field_rms_nT')}</td><td>{fig('link.frames_lost')}</td>"
            f"<td>{fig('link.frames_rejected')}</td><td>{case.get('cpu_s', 0):.1f}</td>"
            f"<td>{e(notes)}</td><td class=small>{kept}</td></tr>")
    plots = []
    for case in cases:
        png = trend_plot(history.get(case["case_id"], {}))
        if png:
            plots.append(f"<h3>{e(case['case_id'])}</h3><img alt='trends of "
                         f"{e(case['case_id'])}' src='data:image/png;base64,{png}'>")
    summary = doc.get("summary", {})
    head = (f"<p>night {e(str(doc.get('night')))} · magbench {e(str(doc.get('software_version')))}"
            f" · git {e(str(doc.get('git_sha') or 'unknown'))} · {len(cases)} cases · "
            f"{summary.get('failed', 0)} failed · {summary.get('regressions', 0)} regressions"
            f" · {summary.get('errors', 0)} errors · wall {doc.get('wall_s', 0):.0f} s</p>")
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>magbench nightly "
            f"{e(str(doc.get('night')))}</title><style>{STYLE}</style></head><body>"
            f"<h1>magbench nightly</h1>{head}<h2>Tonight</h2><table><tr><th>case</th>"
            "<th>result</th><th>status / verdict</th><th>auto azimuth °</th>"
            "<th>floor °</th><th>auto |B| rms nT</th><th>frames lost</th>"
            "<th>frames rejected</th><th>CPU s</th><th>why</th><th>kept</th></tr>"
            + "".join(rows) + "</table><h2>Trends</h2>" + "".join(plots)
            + "</body></html>\n")
