"""A run as one self-contained HTML file (``magbench report``): the record, the methods
side by side as in the seed paper's Table 2, observability, notes and warnings, the
figures (``reports.plots``), the verification checks and the events.

Self-contained because a report is mailed, archived and printed: inline CSS, the figures
as ``data:image/png;base64`` URIs, no script, no external resource.  Every text from the
store is HTML-escaped (a message or an operator name may hold ``<``).  It only reads the
store: what it shows is what the run recorded, recomputed with the core's own functions
(the heading against the encoder is ``bench.reference.survey``'s, as the procedure's).
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench import __version__
from bench.calibration.params import PARAM_NAMES
from bench.outcomes import MEASUREMENT_VERDICTS, Measurement, Verdict
from bench.reference import survey
from bench.reference.samples import SampleSet
from bench.store import Event, Run, Store, StoredResult
from reports import plots
from reports.run_report import result_json, state_text

HEADING_PROCEDURES = ("azimuth-sweep",)
"""Procedures whose segments are turns about the sensor's z axis at an encoder-trusted
rate, so the heading can be checked against the encoder.  Not drilling-sim: at 20 rad/s a
millisecond of pairing is 1.1° (docs/timing.md); not multi-position: its turns are about
the table's axis at a tilt, not about the sensor's."""
SPIN_PROCEDURES = ("drilling-sim",)
"""Procedures that spin the sub about its own axis for many turns: the paper's Fig. 6
(absolute azimuth error against sample) is drawn against the encoder, whose pairing bound
at the spin rate the caption states."""
_ATTEMPT = re.compile(r"^(?P<base>.*) \(attempt (?P<n>\d+)\)$")


@dataclass
class Figure:
    key: str  # a stable id: circle, field, heading, convergence, coverage, verification
    title: str
    caption: str
    png: bytes


@dataclass
class _Data:
    """What the report draws from: the run's calibration samples and revolutions."""

    samples: SampleSet | None = None
    segments: list[str] = field(default_factory=list)
    revolutions: list[SampleSet] = field(default_factory=list)
    revolution_labels: list[str] = field(default_factory=list)
    heading: dict[str, list[np.ndarray]] = field(default_factory=dict)  # label → per rev
    spin: SampleSet | None = None  # a spin's paired samples (SPIN_PROCEDURES)
    spin_bound_s: float | None = None  # the largest time bound of the spin's angles
    azimuth: dict[str, np.ndarray] = field(default_factory=dict)  # label → per sample


def render_run_report(store: Store, run_key: Any) -> str:
    """The report of one run (id, uid or record) as HTML text."""
    run = store.get_run(run_key)
    results = store.results(run.ref)
    labels = method_labels(results)
    measurements = store.measurements(run.ref)
    events = store.events(run.ref)
    data = _data(store, run, results, labels)
    figures = build_figures(run, results, labels, measurements, data)
    body = [
        _header(store, run),
        _record(store, run, results, data),
        _methods(results, labels, data),
        _observability(results, labels),
        _figures(figures),
        _measurements(measurements),
        _events(events),
    ]
    title = f"magbench run {run.uid}: {run.procedure}"
    return (f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{_e(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
            + "\n".join(part for part in body if part) + "\n</body>\n</html>\n")


def method_labels(results: Sequence[StoredResult]) -> list[str]:
    """One label per result: the method, ``lm#2`` for a second lm (as ``show --json``)."""
    labels: list[str] = []
    for r in results:
        name, n = r.method, 2
        while name in labels:
            name, n = f"{r.method}#{n}", n + 1
        labels.append(name)
    return labels


def completed_segments(segments: Sequence[str]) -> list[str]:
    """The segments that count, in recording order: of a retried one (``rev 1``, ``rev 1
    (attempt 2)``) only the last attempt, the one the procedure solved with."""
    last: dict[str, tuple[int, str]] = {}
    for seg in segments:
        m = _ATTEMPT.match(seg)
        base, n = (m["base"], int(m["n"])) if m else (seg, 1)
        if n >= last.get(base, (0, ""))[0]:
            last[base] = (n, seg)
    return [seg for _, seg in last.values()]


def _data(store: Store, run: Run, results: Sequence[StoredResult],
          labels: Sequence[str]) -> _Data:
    data = _Data()
    if not results:
        return data
    data.segments = completed_segments(store.segments(run.ref))
    if not data.segments:
        return data
    data.samples = store.samples(run.ref, data.segments)
    if run.procedure in HEADING_PROCEDURES:
        for seg in data.segments:
            rev = _paired(store, run, seg)
            if len(rev) >= 2:
                data.revolutions.append(rev)
                data.revolution_labels.append(seg)
        if data.revolutions:
            data.heading = {label: survey.heading_vs_encoder_deg(data.revolutions, r.K, r.b)
                            for label, r in zip(labels, results, strict=True)}
    if run.procedure in SPIN_PROCEDURES:
        spin = _paired(store, run, data.segments[-1])
        if len(spin) >= 2:
            data.spin = spin
            bounds = store.samples(run.ref, [data.segments[-1]]).pair_bound_s
            data.spin_bound_s = None if bounds is None else float(np.nanmax(bounds))
            data.azimuth = {label: survey.heading_vs_encoder_deg([spin], r.K, r.b)[0]
                            for label, r in zip(labels, results, strict=True)}
    return data


def _paired(store: Store, run: Run, segment: str) -> SampleSet:
    """A segment's samples that carry both table angles (as the procedure takes them)."""
    rows = [r for r in store.sample_rows(run.ref, [segment])
            if r.outer_deg is not None and r.inner_deg is not None]
    a = np.array([(r.device_time_s, *r.g_ms2, *r.m_uT, r.outer_deg, r.inner_deg)
                  for r in rows], float).reshape(-1, 9)
    return SampleSet(a[:, 0], a[:, 1:4], a[:, 4:7], outer_deg=a[:, 7], inner_deg=a[:, 8])


# --- figures ---------------------------------------------------------------------------
def build_figures(run: Run, results: Sequence[StoredResult], labels: Sequence[str],
                  measurements: Sequence[Measurement], data: _Data) -> list[Figure]:
    """The figures that apply to this run, in report order."""
    figures: list[Figure] = []

    def add(key: str, title: str, caption: str, png: bytes | None) -> None:
        if png is not None:
            figures.append(Figure(key, title, caption, png))

    fits = [plots.Fit(label, r.K, r.b) for label, r in zip(labels, results, strict=True)]
    s = data.samples
    if results and s is not None and len(s):
        ref = results[0]
        axis = ref.observability.get("rotation_axis")
        if axis is not None:
            add("circle", "Horizontal circle before and after compensation",
                "The field in the plane of the rotation, raw and with each method's K and b "
                "applied. A perfect calibration puts every point on the dashed circle of "
                "radius F·cos(dip); a magnet moved during the run shows as points off it "
                "(the seed paper's Fig. 3).",
                plots.horizontal_circle(s.m, fits, ref.field_ref_uT, ref.dip_ref_deg, axis))
        single = ("On data from one rotation axis a small error proves little: the full "
                  "model is not identified there"
                  + ("; the heading figure is the honest measure." if data.heading else ".")
                  if axis is not None else "")
        add("field", "Field magnitude error against time",
            "|K(m − b)| minus the reference field, per method, over the samples the "
            "methods were solved with (the seed paper's Fig. 5); dotted lines are the "
            "run's total-field tolerance. " + single,
            plots.field_error(s.t_s, s.m, fits, ref.field_ref_uT, _field_limit_uT(run)))
    if data.heading:
        add("heading", "Heading error against the turntable encoder",
            "The calibrated heading (paper eq. 1) minus the encoder angle, with the sign "
            "and one constant per revolution fitted (mounting, and the horizontal field's "
            "direction in that revolution); what remains is the calibration's heading error "
            "(the seed paper's Fig. 6, against the encoder instead of a 0° reference).",
            plots.heading_error([r.outer_deg for r in data.revolutions], data.heading,
                                data.revolution_labels))
    if data.azimuth and data.spin is not None:
        add("azimuth", "Azimuth absolute error against sample",
            "The calibrated heading (paper eq. 1; on the vertical spin it is the magnetic "
            "toolface) minus the encoder angle, with the sign and one constant fitted (the "
            "mounting, and the heading reference one-axis data cannot fix), absolute, per "
            "sample (the seed paper's Fig. 6, against the encoder instead of a 0° "
            "reference). " + _pairing_note(run, data.spin_bound_s),
            plots.azimuth_error(data.azimuth, "against the encoder"))
    histories = {label: r.history for label, r in zip(labels, results, strict=True)
                 if r.history is not None}
    direct = [label for label, r in zip(labels, results, strict=True) if r.history is None]
    add("convergence", "Convergence of the population optimisers",
        "The best objective after each iteration (log scale)."
        + (f" Not drawn: {', '.join(direct)}, solved directly, with no iterations to show."
           if direct else ""), plots.convergence(histories))
    if results and s is not None and len(s) >= 2:
        wanted = run.parameters.get("min_coverage")
        add("coverage", "Coverage of the sphere of field directions",
            "The raw field directions (about their mean) on an equal-area map, and the "
            "sphere's sections they visited"
            + (f" (the run asked for at least {100 * float(wanted):.0f} %)"
               if isinstance(wanted, int | float) else "")
            + ". Data from one rotation axis trace one band: they cannot identify the full "
            "12-parameter model.", plots.coverage(s.m))
    add("verification", "Verification stations against their limits",
        "Each station's error per quantity; dashed lines are the limits the verdict was "
        "given against.", plots.verification(measurements))
    return figures


def _pairing_note(run: Run, bound_s: float | None) -> str:
    """What the encoder reference is worth at the spin's rate: its time bound in degrees."""
    rate = run.parameters.get("spin_rad_s")
    if bound_s is None or not isinstance(rate, int | float):
        return ""
    worst = bound_s * np.degrees(float(rate))
    return (f"The angles' time bound is {1e3 * bound_s:.2f} ms "
            f"at most, {worst:.2f}° at {float(rate):g} rad/s: an error below that may be the "
            "pairing's, not the calibration's (docs/timing.md).")


def _field_limit_uT(run: Run) -> float | None:
    """The run's total-field tolerance (its configuration snapshot), in µT."""
    tol = (run.bench_config.get("tolerances") or {}).get("total_field_nT")
    return None if tol is None else float(tol) / 1000.0


# --- sections --------------------------------------------------------------------------
def _header(store: Store, run: Run) -> str:
    verdict = run.verdict if run.verdict in MEASUREMENT_VERDICTS else None
    badge = f' <span class="badge {verdict}">{verdict.upper()}</span>' if verdict else ""
    made = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    ro = " (store read-only)" if store.read_only else ""
    source = getattr(store, "path", None) or "the lab store"  # a LabStore has no file
    return (f"<header><h1>Run {_e(run.uid)}: {_e(run.procedure)}{badge}</h1>"
            f"<p class=\"sub\">{_e(_status(store, run))}</p>"
            f"<p class=\"made\">report made {_e(made)} by magbench {_e(__version__)} from "
            f"{_e(str(source))}{_e(ro)}</p></header>")


def _status(store: Store, run: Run) -> str:
    return state_text(store, run) + (f": {run.outcome}" if run.outcome else "")


def _record(store: Store, run: Run, results: Sequence[StoredResult], data: _Data) -> str:
    sensor = run.devices.get("sensor") or {}
    table = run.devices.get("turntable") or {}
    laboratory = (run.bench_config.get("station") or {}).get("laboratory")
    rows: list[tuple[str, str]] = [
        ("run", f"{run.uid} (id {run.id})"),
        ("procedure", f"{run.procedure} v{run.procedure_version}"),
        ("status", _status(store, run)),
        ("verdict", run.verdict or "none"),
        ("operator", run.operator),
        ("station", run.station or "-"),
    ]
    if laboratory:
        rows.append(("laboratory", str(laboratory)))
    rows += [
        ("sensor serial", str(sensor.get("serial") or "-")),
        ("sensor sub", ", ".join(f"{k} {sensor[k]}" for k in ("model", "firmware", "protocol")
                                 if sensor.get(k) is not None) or "-"),
        ("turntable", ", ".join(str(x) for x in (table.get("endpoint"),
                                                 table.get("register_map")) if x) or "-"),
        ("started", run.started_at),
        ("ended", run.ended_at or "-"),
        ("duration", _duration(run)),
        ("samples", f"{run.sample_count} stored"
         + (f"; {len(data.samples)} in the solved segments" if data.samples is not None
            else "")),
        ("segments", ", ".join(data.segments or [s for s in store.segments(run.ref) if s])
         or "-"),
    ]
    if results:
        ref = results[0]
        doc = result_json(run, ref)
        source = doc.get("reference_source")
        decl = doc.get("declination_deg")
        rows.append(("reference field", f"{ref.field_ref_uT:.3f} µT, dip {ref.dip_ref_deg:.3f}°"
                     + (f", declination {decl:.2f}°" if decl is not None else "")
                     + (f" ({source})" if source else "")))
    rows += [("parameters", ", ".join(f"{k}={_param(v)}" for k, v in run.parameters.items())
              or "-"),
             ("software", f"magbench {run.software_version} on {run.hostname}")]
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<section id=\"record\"><h2>Record</h2><table class=\"kv\">{cells}</table></section>"


def _methods(results: Sequence[StoredResult], labels: Sequence[str], data: _Data) -> str:
    """The paper's Table 2: one column per method, the 12 parameters, time and errors."""
    if not results:
        return ""
    head = "".join(f"<th class=\"num\" style=\"border-top:3px solid {plots.colour(lb)}\">"
                   f"{_e(lb)}</th>" for lb in labels)
    rows = [_row("model", [r.model for r in results])]
    for i, name in enumerate(PARAM_NAMES):
        values = [float(r.K.reshape(-1)[i]) if i < 9 else float(r.b[i - 9]) for r in results]
        unit = "" if i < 9 else " (µT)"
        cells = "".join(
            f"<td class=\"num\" data-method=\"{_e(lb)}\" data-param=\"{name}\" "
            f"data-value=\"{v!r}\" title=\"{v!r}\">{v:.6f}</td>" if i < 9 else
            f"<td class=\"num\" data-method=\"{_e(lb)}\" data-param=\"{name}\" "
            f"data-value=\"{v!r}\" title=\"{v!r}\">{v:.4f}</td>"
            for lb, v in zip(labels, values, strict=True))
        sep = " class=\"sep\"" if i in (0, 9) else ""
        rows.append(f"<tr{sep}><th>k{i + 1} <span class=\"p\">{name}{unit}</span></th>"
                    f"{cells}</tr>")
    rows.append(_row("run time (s)", [f"{r.runtime_s:.4f}" for r in results], "sep"))
    rows.append(_row("evaluations", [str(r.evaluations) for r in results]))
    rows.append(_row("|B| error rms (µT)", [_metric(r, "field_error_rms_uT", 4)
                                             for r in results], "sep"))
    rows.append(_row("|B| error max (µT)", [_metric(r, "field_error_max_uT", 4)
                                             for r in results]))
    rows.append(_row("dip error rms (°)", [_metric(r, "dip_error_rms_deg", 4)
                                           for r in results]))
    if data.heading:
        rows.append(_row("heading vs encoder rms (°)",
                         [f"{_rms(data.heading[lb]):.3f}" for lb in labels]))
    rows.append(_row("identifiable", [_identified(r) for r in results], "sep"))
    ref = results[0]
    caption = (f"K (dimensionless) and b (µT) of B = K(m − b), per method, as stored "
               f"(hover a value for all its digits); reference {ref.field_ref_uT:.3f} µT, "
               f"dip {ref.dip_ref_deg:.3f}°.")
    return (f"<section id=\"methods\"><h2>Methods compared</h2>"
            f"<table class=\"grid methods\"><caption>{_e(caption)}</caption>"
            f"<thead><tr><th>parameter</th>{head}</tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table></section>")


def _observability(results: Sequence[StoredResult], labels: Sequence[str]) -> str:
    """Each method's verdict and reasons, notes and warnings side by side; reasons every
    method shares are said once, above."""
    if not results:
        return ""
    reasons = [list(r.observability.get("unobservable") or []) for r in results]
    common = [x for x in reasons[0] if all(x in rs for rs in reasons[1:])] \
        if len(results) > 1 else []
    parts = ["<section id=\"observability\"><h2>Observability, notes and warnings</h2>"]
    if common:
        parts.append("<p>Every method: " + "; ".join(_e(x) for x in common) + ".</p>")
    parts.append("<div class=\"cards\">")
    for label, r, own in zip(labels, results, reasons, strict=True):
        o = r.observability
        ok = bool(o.get("identifiable"))
        cond = o.get("condition")
        verdict = (f"{'identified' if ok else 'NOT identified'}: rank {o.get('rank')}/12"
                   + (f", condition {cond:.3g}" if cond is not None else ", singular"))
        items = [("reason", x) for x in own if x not in common]
        items += [("warning", x) for x in r.warnings]
        items += [("note", x) for x in r.notes]
        lis = "".join(f"<li class=\"{k}\"><b>{k}</b> {_e(x)}</li>" for k, x in items) \
            or "<li>nothing to report</li>"
        parts.append(f"<div class=\"card\" style=\"border-top:3px solid {plots.colour(label)}\">"
                     f"<h3>{_e(label)} <span class=\"model\">{_e(r.model)} model</span></h3>"
                     f"<p class=\"verdict {'ok' if ok else 'no'}\">{_e(verdict)}</p>"
                     f"<ul>{lis}</ul></div>")
    parts.append("</div></section>")
    return "".join(parts)


def _figures(figures: Sequence[Figure]) -> str:
    if not figures:
        return ""
    parts = ["<section id=\"figures\"><h2>Figures</h2>"]
    for i, f in enumerate(figures, 1):
        uri = "data:image/png;base64," + base64.b64encode(f.png).decode("ascii")
        parts.append(f"<figure id=\"fig-{f.key}\"><img src=\"{uri}\" alt=\"{_e(f.title)}\" "
                     f"style=\"width:{plots.WIDTH_IN:g}in\">"
                     f"<figcaption><b>Figure {i}. {_e(f.title)}.</b> {_e(f.caption)}"
                     f"</figcaption></figure>")
    parts.append("</section>")
    return "".join(parts)


def _measurements(checks: Sequence[Measurement]) -> str:
    """One row per station, one column per check (with its limits), when every station
    has each check once; otherwise one row per check."""
    if not checks:
        return ""
    failed = sum(c.verdict != Verdict.PASS for c in checks)
    summary = (f"<p>{len(checks) - failed} of {len(checks)} checks within their limits"
               + (f"; <b class=\"fail\">{failed} failed</b>" if failed else "") + ".</p>")
    names = list(dict.fromkeys(c.name for c in checks))
    stations = list(dict.fromkeys(c.station or "-" for c in checks))
    cell = {(c.station or "-", c.name): c for c in checks}
    limits = {n: {(c.low, c.high, c.unit) for c in checks if c.name == n} for n in names}
    if len(cell) == len(checks) and all(len(v) == 1 for v in limits.values()):
        head = "".join(
            f"<th class=\"num\">{_e(n)}<br><span class=\"p\">{_e(_limits(*next(iter(limits[n]))))}"
            f"</span></th>" for n in names)
        body = []
        for s in stations:
            tds = []
            for n in names:
                c = cell.get((s, n))
                tds.append("<td></td>" if c is None else
                           f"<td class=\"num {c.verdict}\">{c.value:+.3f} "
                           f"<span class=\"v\">{_e(c.verdict)}</span></td>")
            body.append(f"<tr><th>{_e(s)}</th>{''.join(tds)}</tr>")
        table = (f"<table class=\"grid checks\"><thead><tr><th>station</th>{head}</tr>"
                 f"</thead><tbody>{''.join(body)}</tbody></table>")
    else:
        body = [f"<tr><td>{_e(c.station or '-')}</td><td>{_e(c.name)}</td>"
                f"<td class=\"num {c.verdict}\">{c.value:+.4f}</td><td>{_e(c.unit)}</td>"
                f"<td class=\"num\">{_e(_limit(c.low))}</td>"
                f"<td class=\"num\">{_e(_limit(c.high))}</td>"
                f"<td class=\"{c.verdict}\">{_e(c.verdict)}</td></tr>" for c in checks]
        table = ("<table class=\"grid checks\"><thead><tr><th>station</th><th>check</th>"
                 "<th class=\"num\">value</th><th>unit</th><th class=\"num\">low</th>"
                 "<th class=\"num\">high</th><th>verdict</th></tr></thead>"
                 f"<tbody>{''.join(body)}</tbody></table>")
    return (f"<section id=\"measurements\"><h2>Verification checks</h2>{summary}{table}"
            "</section>")


def _events(events: Sequence[Event]) -> str:
    rows = []
    for ev in events:
        kind = ev.kind + (f" ({ev.level})" if ev.level else "")
        bad = ev.kind in ("fault", "error", "warning") or ev.level in ("warning", "error",
                                                                        "critical")
        attr = ' class="bad"' if bad else ""
        rows.append(f"<tr{attr}><td class=\"t\">{_e(_clock(ev.t))}"
                    f"</td><td>{_e(kind)}</td><td class=\"msg\">{_e(ev.message)}</td></tr>")
    day = f", {events[0].t[:10]} UTC" if events else ""
    return (f"<section id=\"events\"><h2>Events ({len(events)}{_e(day)})</h2>"
            f"<table class=\"grid events\"><thead><tr><th>time</th><th>kind</th>"
            f"<th>message</th></tr></thead><tbody>{''.join(rows)}</tbody></table></section>")


# --- helpers ---------------------------------------------------------------------------
def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _row(label: str, values: Sequence[str], cls: str = "") -> str:
    tds = "".join(f"<td class=\"num\">{_e(v)}</td>" for v in values)
    attr = f' class="{cls}"' if cls else ""
    return f"<tr{attr}><th>{_e(label)}</th>{tds}</tr>"


def _metric(r: StoredResult, key: str, digits: int) -> str:
    v = r.metrics.get(key)
    return "-" if v is None else f"{v:.{digits}f}"


def _identified(r: StoredResult) -> str:
    o = r.observability
    return f"{'yes' if o.get('identifiable') else 'no'} ({o.get('rank')}/12)"


def _rms(parts: Sequence[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.concatenate(parts) ** 2)))


def _param(v: Any) -> str:
    if isinstance(v, list | tuple):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
    return '""' if v == "" else str(v)


def _limit(v: float | None) -> str:
    return "-" if v is None else f"{v:g}"


def _limits(low: float | None, high: float | None, unit: str) -> str:
    if low is not None and high is not None and low == -high:
        return f"±{high:g} {unit}"
    return f"[{_limit(low)}, {_limit(high)}] {unit}"


def _clock(t: str) -> str:
    """``08:57:59.512`` from an ISO time (the date is in the column's head)."""
    return t[11:23] if len(t) >= 23 else t


def _duration(run: Run) -> str:
    if not run.ended_at:
        return "-"
    try:
        s = (dt.datetime.fromisoformat(run.ended_at)
             - dt.datetime.fromisoformat(run.started_at)).total_seconds()
    except ValueError:
        return "-"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


CSS = """
@page { size: A4; margin: 14mm 15mm; }
* { box-sizing: border-box; }
body { font: 10pt/1.35 "DejaVu Sans", Arial, Helvetica, sans-serif; color: #111;
       max-width: 7.3in; margin: 0 auto; padding: 0.2in 0; }
h1 { font-size: 15pt; margin: 0 0 2pt; }
h2 { font-size: 12pt; margin: 14pt 0 5pt; border-bottom: 1px solid #888; padding-bottom: 2pt; }
h3 { font-size: 10.5pt; margin: 0 0 3pt; }
p { margin: 3pt 0; }
.sub { font-size: 10.5pt; }
.made { color: #555; font-size: 8.5pt; }
.badge { font-size: 10pt; padding: 1pt 6pt; border-radius: 3pt; color: #fff;
         vertical-align: middle; }
.badge.pass { background: #1a7f37; } .badge.fail { background: #c62828; }
table { border-collapse: collapse; width: 100%; margin: 2pt 0 6pt; }
caption { caption-side: bottom; text-align: left; font-size: 8.5pt; color: #444;
          padding-top: 3pt; }
th, td { padding: 1.5pt 5pt; vertical-align: top; text-align: left; }
.kv th { width: 1.35in; font-weight: 600; color: #333; }
.kv td, .msg { overflow-wrap: anywhere; }
.grid { font-size: 9pt; }
.grid thead th { border-bottom: 1.5px solid #333; vertical-align: bottom; }
.grid tbody tr { border-bottom: 0.5px solid #ddd; }
.grid tr.sep { border-top: 1px solid #999; }
.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.methods th:first-child { white-space: nowrap; }
.p { color: #555; font-weight: normal; font-size: 8pt; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(3.4in, 1fr));
         gap: 6pt; }
.card { border: 1px solid #ccc; padding: 4pt 6pt; break-inside: avoid; font-size: 8.5pt; }
.card ul { margin: 2pt 0 0; padding-left: 12pt; }
.card li { margin: 1pt 0; overflow-wrap: anywhere; }
.card li.warning { color: #9a3412; }
.card li b { font-weight: 600; text-transform: uppercase; font-size: 7pt; }
.model { font-weight: normal; color: #555; font-size: 8.5pt; }
.verdict { font-weight: 600; } .verdict.ok { color: #1a7f37; } .verdict.no { color: #b45309; }
figure { margin: 8pt 0 10pt; break-inside: avoid; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { font-size: 8.5pt; color: #333; margin-top: 2pt; }
.checks td.pass .v { color: #1a7f37; } .checks td.fail { color: #c62828; font-weight: 600; }
td.fail, b.fail { color: #c62828; } td.pass { color: inherit; }
.v { font-size: 7.5pt; }
.events { font-size: 8.5pt; }
.events td.t { white-space: nowrap; font-variant-numeric: tabular-nums; }
.events tr.bad td { color: #9a3412; font-weight: 600; }
thead { display: table-header-group; }
h2, h3, caption { break-after: avoid; page-break-after: avoid; }
tr, img { break-inside: avoid; }
"""
