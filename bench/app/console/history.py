"""History and results: the stored runs, and one run's methods, checks and actions.

Read through ``Store.open_reader`` from the UI thread (its own read-only connection to the
file; the run's writer is the session's).  Everything shown is ``Text``: a note with
square brackets is shown as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.text import Text
from textual.containers import VerticalScroll
from textual.widgets import DataTable, Static

from bench.outcomes import Verdict
from bench.run.calibrations import CALIBRATION_PROCEDURE
from bench.store import Store

# (label, width): 72 columns with their gaps, so 80 columns hold the table and its
# scrollbar without a horizontal scroll (a longer operator's name is cut)
COLUMNS = (("run", 15), ("procedure", 14), ("state", 13), ("started", 11),
           ("operator", 10), ("samples", 7))


def load_runs(path: Path, limit: int = 100) -> list[Any]:
    if not Path(path).exists():
        return []
    with Store.open_reader(path) as store:
        return store.list_runs(limit)


class HistoryTable(DataTable):
    """The stored runs, newest first; Enter opens a run's results."""

    DEFAULT_CSS = """
    HistoryTable { height: 1fr; }
    """

    def on_mount(self) -> None:
        self.cursor_type = "row"
        self.cell_padding = 0
        for label, width in COLUMNS:
            self.add_column(label, width=width + 1)  # one space between columns

    def show_runs(self, runs: Sequence[Any]) -> None:
        self.clear()
        for run in runs:
            started = (run.started_at or "")[5:16].replace("T", " ")  # MM-DD hh:mm
            self.add_row(*(Text(str(v)) for v in (run.uid, run.procedure, run.state, started,
                                                  run.operator, run.sample_count)),
                         key=run.uid)


def _num(value: Any, fmt: str = ".3f") -> str:
    if value is None:
        return "—"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return format(v, fmt) if np.isfinite(v) else str(v)


def render_results(run: Any, results: Sequence[Any], measurements: Sequence[Any],
                   certificates: Sequence[Any] = ()) -> Text:
    """One run's record, its methods (K, b, figures, observability, notes) and checks."""
    t = Text()
    t.append(f"{run.uid}  {run.procedure} {run.procedure_version}  {run.state}\n",
             style="bold")
    t.append(f"operator {run.operator}  started {run.started_at}  {run.sample_count} "
             f"samples\n")
    if run.outcome:
        t.append(f"outcome: {run.outcome}\n")
    if results:
        t.append("\nmethod   model   |B| rms µT  |B| max µT  dip rms°  identified\n",
                 style="bold underline")
    for r in results:
        m, o = r.metrics, r.observability
        t.append(f"{r.method:8} {r.model:7} {_num(m.get('field_error_rms_uT')):>10} "
                 f"{_num(m.get('field_error_max_uT')):>11} "
                 f"{_num(m.get('dip_error_rms_deg')):>9}  "
                 f"{'yes' if o.get('identifiable') else 'no'} (rank {o.get('rank')})\n")
    for r in results:
        t.append(f"\n{r.method}", style="bold")
        t.append(f"  {r.runtime_s:.2f} s, {r.evaluations} evaluations\n")
        K, b = np.asarray(r.K, float), np.asarray(r.b, float)
        for i in range(3):
            row = " ".join(f"{K[i, j]:+.6f}" for j in range(3))
            label = "K" if i == 0 else " "
            t.append(f"  {label} [{row}]   {'b' if i == 0 else ' '} {b[i]:+9.3f} µT\n")
        unobservable = r.observability.get("unobservable") or []
        if unobservable:
            t.append("  not observable: " + "; ".join(map(str, unobservable)) + "\n")
        for note in r.notes:
            t.append(f"  note: {note}\n", style="dim")
        for warning in r.warnings:
            t.append(f"  warning: {warning}\n", style="bold yellow")
    if measurements:
        t.append("\ncheck                          value        limits           verdict\n",
                 style="bold underline")
    for m in measurements:
        low, high = _num(m.low, ".4g"), _num(m.high, ".4g")
        style = "" if m.verdict == Verdict.PASS else "bold red"
        name = m.name if m.station is None else f"{m.station} {m.name}"
        t.append(f"{name[:30]:30} {_num(m.value, '.4g'):>8} {m.unit:5} "
                 f"[{low}, {high}]".ljust(64) + f"{m.verdict.upper()}\n", style=style)
    for c in certificates:
        t.append(f"\ncertificate {c.number} issued {c.issued_at} by {c.issued_by}\n")
    if not results and not measurements:
        t.append("\nno results or checks stored for this run\n", style="dim")
    t.append("\nw: write the HTML report   c: issue a certificate (a finished "
             "verification)\n", style="dim")
    if run.procedure == CALIBRATION_PROCEDURE:
        t.append("l: load this calibration into the sub   r: read the sub's block\n",
                 style="dim")
    return t


def load_results(path: Path, uid: str) -> tuple[Any, Text]:
    with Store.open_reader(path) as store:
        run = store.get_run(uid)
        certificates = store.certificates(run) if hasattr(store, "certificates") else []
        return run, render_results(run, store.results(run), store.measurements(run),
                                   certificates)


def write_report(path: Path, uid: str, out_dir: Path) -> Path:
    """The run's HTML report as ``magbench report`` writes it (never over a file)."""
    from bench.app.report_commands import write_text_atomic
    from reports.html_report import render_run_report

    with Store.open_reader(path) as store:
        run = store.get_run(uid)
        out = out_dir / f"{run.uid}.html"
        if out.exists():
            from bench.errors import UserInputError
            raise UserInputError(f"{out} exists; `magbench report {run.uid} --force` "
                                 "replaces it")
        text = render_run_report(store, run)
    write_text_atomic(out, text, overwrite=False)
    return out


class ResultsView(VerticalScroll, can_focus=True):
    """The selected run's results; scrolls with the arrow keys."""

    DEFAULT_CSS = """
    ResultsView { height: 1fr; }
    """

    def show(self, text: Text) -> None:
        found = self.query("#results-text")
        if found:
            found.first(Static).update(text)
        else:
            self.mount(Static(text, id="results-text", markup=False))
