"""The reproduction page (issue 21): the seed paper's Table 2 and Figs. 3, 5 and 6 beside
ours from the simulated bench, a summary with the noise floor, and what reproduced.

One self-contained HTML file, as the run report (``html_report``): its CSS, the figures
of ``reports.plots`` (the run report draws the same ones) as data: URIs, nothing external.
The numbers come from ``reports.paper_scores``; the paper's own from ``reports.paper``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bench import __version__
from bench.calibration.evaluation import without_constant_deg
from bench.calibration.params import PARAM_NAMES
from reports import paper, plots
from reports.html_report import CSS, Figure, _e, _figures
from reports.paper_scores import Experiment, Summary, ranking, summarise

AZIMUTH_CONVENTION = (
    "Azimuth convention. Both experiments turn the sub about its own, vertical axis, where "
    "the borehole azimuth is undefined (the inclination is 0°). We use the paper's eq. 1, "
    "ψ = atan2(Bx, By) of the compensated field, which on a vertical tool is the magnetic "
    "toolface (+90°) and turns with the spin, and we take its error against the true ψ of "
    "the Earth's field at each sample (the simulator's truth): the paper's \"0° reference\" "
    "read as zero error, nothing fitted away. Why: it is the only reading of the paper's "
    "Fig. 6 under which a perfect compensation scores 0°, and it keeps the constant part of "
    "the error, which the paper's figures would include. One-axis data cannot determine "
    "that constant (a rotation of K about the spin axis changes neither |B| nor g·B), so we "
    "also give the error less its constant: what the data do determine.")


@dataclass(frozen=True)
class TargetLine:
    name: str
    value: float
    op: str
    limit: float
    passed: bool


def render_page(experiments: dict[str, Experiment], targets: Sequence[TargetLine] = (),
                wall_s: float | None = None, command: str = "") -> str:
    """The page as HTML text."""
    drilling, turntable = experiments["drilling"], experiments["turntable"]
    body = [
        _header(drilling, turntable, wall_s, command),
        _summary_section(drilling, turntable),
        _statements(drilling, turntable),
        _table2(drilling),
        _figures(figures(drilling, turntable)),
        _targets(targets),
    ]
    title = "magbench: the seed paper's experiments reproduced"
    return (f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{_e(title)}</title>\n<style>{CSS}{PAGE_CSS}</style>\n</head>\n<body>\n"
            + "\n".join(p for p in body if p) + "\n</body>\n</html>\n")


# --- header ------------------------------------------------------------------------------
def _header(drilling: Experiment, turntable: Experiment, wall_s: float | None,
            command: str) -> str:
    ref = drilling.reference
    sensor = ", ".join(f"k{i + 1} {v:g}" for i, v in enumerate(paper.TABLE2["iso"].k))
    rows = [
        ("paper", "Yang et al., Error compensation of magnetometer while drilling based on "
                  "ISO, J. Electronic Measurement and Instrumentation, "
                  "DOI 10.13382/j.jemi.B2306817"),
        ("sensor simulated", f"the paper's Table 2 ISO column as the true K and b ({sensor}); "
                             "noise 0.05 µT, no temperature drift (the paper models none)"),
        ("site", f"{ref.total_uT:g} µT (the paper's), dip {ref.dip_deg:g}°, declination "
                 f"{ref.declination_deg:g}° (IGRF-14 at {paper.SITE_LAT_DEG:g}°N "
                 f"{paper.SITE_LON_DEG:g}°E; the paper gives neither)"),
        ("turntable", f"azimuth-sweep (run {turntable.run_uid}): {len(turntable.samples)} "
                      "samples, a magnet moved by the operator before each revolution"),
        ("drilling", f"drilling-sim (run {drilling.run_uid}): {len(drilling.samples)} samples, "
                     "a magnet fixed to the collar"),
        ("solvers", f"PSO, SO, ISO at {drilling.population} × {drilling.iterations} with "
                    f"--search paper and --search data, lm and auto; {drilling.seeds} seeds "
                    "(means over them; a figure shows the seed with the median azimuth error)"),
    ]
    if wall_s is not None:
        rows.append(("wall time", f"{wall_s:.0f} s for everything on this page"
                     + (f" ({command})" if command else "")))
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return (f"<header><h1>The seed paper's two experiments on the simulated bench</h1>"
            f"<p class=\"made\">magbench {_e(__version__)}; every acquisition through the real "
            f"drivers and procedures in lock-step</p></header>"
            f"<section id=\"setup\"><h2>Set-up</h2><table class=\"kv\">{cells}</table>"
            f"</section>")


# --- summary -----------------------------------------------------------------------------
def _summary_section(drilling: Experiment, turntable: Experiment) -> str:
    parts = ["<section id=\"summary\"><h2>Summary: the paper's figures and ours</h2>",
             "<h3>Simulated drilling</h3>",
             _summary_table(drilling, True,
                            "Simulated drilling (the paper's Table 2, Figs. 5 and 6). Field "
                            "error range: the largest |‖B‖ − F| (the paper's ±); azimuth: mean "
                            "absolute error; our figures are means over the seeds, the "
                            "azimuth's spread over them in brackets."),
             "<h3>Turntable</h3>",
             _summary_table(turntable, False,
                            "Turntable, 6°/s (the paper's Fig. 3 only: it gives no figures "
                            "for this run). The magnet moved between revolutions is not a "
                            "constant: it stays in every method's error and in the floor.")]
    parts.append("</section>")
    return "".join(parts)


def _summary_table(exp: Experiment, with_paper: bool, caption: str) -> str:
    summaries = [summarise(exp, label) for label in exp.labels()]
    floor = exp.floor
    head = ("<tr><th>method</th><th class=\"num\">field error range (±µT)</th>"
            "<th class=\"num\">field rms (µT)</th><th class=\"num\">azimuth MAE (°)</th>"
            "<th class=\"num\">azimuth MAE less its constant (°)</th>"
            "<th class=\"num\">run time</th><th class=\"num\">warned</th></tr>")
    rows = []
    for method in paper.METHODS:
        if with_paper:
            p = paper.TABLE2[method]
            rows.append(f"<tr class=\"paper sep\"><th>{method.upper()}, paper</th>"
                        f"<td class=\"num\">{p.field_error_uT:g}</td><td class=\"num\">—</td>"
                        f"<td class=\"num\">{p.azimuth_mae_deg:g}</td><td class=\"num\">—</td>"
                        f"<td class=\"num\">{p.runtime_s:g} s</td><td class=\"num\">—</td></tr>")
        rows += [_summary_row(s, exp.seeds) for s in summaries
                 if s.label.split(" ")[0] == method]
    rows += [_summary_row(s, exp.seeds, "sep" if i == 0 else "")
             for i, s in enumerate(x for x in summaries if x.label.split(" ")[0] not in
                                   paper.METHODS)]
    rows.append(f"<tr class=\"floor sep\"><th>noise floor (the true K, b)</th>"
                f"<td class=\"num\">{floor.field_range_uT:.3f}</td>"
                f"<td class=\"num\">{floor.field_rms_uT:.3f}</td>"
                f"<td class=\"num\">{floor.azimuth_mae_deg:.3f}</td>"
                f"<td class=\"num\">{floor.azimuth_mae_less_constant_deg:.3f}</td>"
                f"<td class=\"num\">—</td><td class=\"num\">—</td></tr>")
    rank = _ranking_text(summaries, with_paper)
    return (f"<table class=\"grid summary\" data-experiment=\"{_e(exp.name)}\">"
            f"<caption>{_e(caption)}</caption><thead>{head}</thead>"
            f"<tbody>{''.join(rows)}</tbody></table><p class=\"rank\">{_e(rank)}</p>")


def _summary_row(s: Summary, seeds: int, cls: str = "") -> str:
    attr = f" class=\"{cls}\"" if cls else ""
    return (f"<tr{attr} data-label=\"{_e(s.label)}\"><th>{_e(s.label)} <span class=\"p\">"
            f"{_e(s.model)}</span></th>"
            f"<td class=\"num\">{s.field_range_uT:.3f}</td>"
            f"<td class=\"num\">{s.field_rms_uT:.3f}</td>"
            f"<td class=\"num\">{s.azimuth_mae_deg:.2f} <span class=\"p\">"
            f"[{s.azimuth_mae_min_deg:.2f}–{s.azimuth_mae_max_deg:.2f}]</span></td>"
            f"<td class=\"num\">{s.azimuth_less_constant_deg:.3f}</td>"
            f"<td class=\"num\">{1e3 * s.runtime_s:.1f} ms</td>"
            f"<td class=\"num\">{s.warned}/{seeds}</td></tr>")


TIE = 0.02  # relative: figures closer than 2 % rank equal


def _order(summaries: Sequence[Summary], key: str, unit: str) -> str:
    """``iso < so < pso``, or a tie when the figures are all within ``TIE`` of each other
    (an order among equals would be noise)."""
    values = [getattr(s, key) for s in summaries]
    if max(values) - min(values) <= TIE * min(values):
        return (f"a tie ({', '.join(s.label.split(' ')[0] for s in summaries)} all "
                f"{min(values):.3f}–{max(values):.3f}{unit})")
    return " < ".join(label.split(" ")[0] for label in ranking(summaries, key))


def _ranking_text(summaries: Sequence[Summary], with_paper: bool) -> str:
    ours = {s.label: s for s in summaries}
    parts = []
    for search in ("paper", "data"):
        mine = [ours[f"{m} --search {search}"] for m in paper.METHODS
                if f"{m} --search {search}" in ours]
        if not mine:
            continue
        by = _order(mine, "azimuth_less_constant_deg", "°")
        by_field = _order(mine, "field_range_uT", " µT")
        parts.append(f"--search {search}: by azimuth (less its constant) {by}, by field "
                     f"range {by_field}")
    text = "Ranking as measured, best first: " + "; ".join(parts) + "."
    if with_paper:
        text += " The paper: " + " < ".join(paper.RANKING) + " by every figure."
    return text


# --- what reproduced ------------------------------------------------------------------------
def _statements(drilling: Experiment, turntable: Experiment) -> str:
    d = {s.label: s for s in (summarise(drilling, lb) for lb in drilling.labels())}
    floor = drilling.floor
    iso_paper, iso_data = d.get("iso --search paper"), d.get("iso --search data")
    constant = float(np.median([s.azimuth_mae_deg for s in d.values()]))
    items = [
        "<b>Reproduced.</b> Every method compensates the drilling data: the field error "
        "range of PSO, SO and ISO with --search data is "
        + ", ".join(f"±{d[f'{m} --search data'].field_range_uT:.2f} µT" for m in paper.METHODS
                    if f"{m} --search data" in d)
        + f" (the noise floor ±{floor.field_range_uT:.2f} µT; the paper's ISO ±0.2 µT), and "
        "the horizontal circle of the turntable run is restored by each (Fig. 3).",
        "<b>Not reproduced: the ranking.</b> On the same data the three optimisers reach the "
        "same optimum (the noise floor) when they search the data's coordinates; the "
        "paper's PSO > SO > ISO spread (±2, ±1.2, ±0.2 µT; 5.4°, 4.6°, 2.1°) does not "
        "appear. "
        + (f"With the paper's own box (--search paper) ISO ends at ±"
           f"{iso_paper.field_range_uT:.2f} µT and warns on {iso_paper.warned} of "
           f"{drilling.seeds} seeds that it has not converged (its literal eq. 17)"
           if iso_paper else "")
        + (f", against ±{iso_data.field_range_uT:.2f} µT with --search data." if iso_data
           else "."),
        "<b>Not reproduced: the azimuth error.</b> Against the true heading every method's "
        f"mean absolute error is about {constant:.1f}°, almost all of it one constant: the "
        "paper's K (its ISO column, our true sensor) turns the field by about 24° about the "
        "tool's axis (its upper-left 2 × 2 is far from symmetric), and data from one rotation "
        "axis cannot see that turn, so any method fits the heading reference at its prior. "
        "Less that constant, every method is at the floor ("
        f"{floor.azimuth_mae_less_constant_deg:.3f}°). The paper's 2.1° is not what a "
        "heading reference-free error would give either: its figure cannot be matched "
        "without its reference convention, which it does not state.",
        "<b>The floor.</b> It is what the true K and b give on the same samples. The "
        "fits come below it in the field error (±"
        + (f"{iso_data.field_range_uT:.2f}" if iso_data else "?")
        + f" against ±{floor.field_range_uT:.2f} µT): the paper's K amplifies the raw noise "
        "along the axis (k9 = 1.6), while the one-axis sub-model holds its axial row at unit "
        "scale, so less noise reaches |B|. On the turntable the moved magnet sets the floor.",
        "<b>Identifiability.</b> Both experiments are one-axis data: the calibrator says "
        "the full 12-parameter model is not identifiable and fits the in-plane sub-model "
        "(model planar). Table 2's k7–k9 (the axial row) are held at prior values and "
        "print as —; k1–k6 are determined only up to the rotation about the axis, and "
        "b's component along the raw plane's normal comes from the dip. A small field "
        "error on such data proves little; the heading less its constant does.",
        "<b>Run time.</b> The paper's 6.8–13 s per method are on its machine and its code; "
        "ours are tens to hundreds of milliseconds at the same 20 × 600 budget. The ratio "
        "says nothing about the methods; the order is what the paper claims, and ours is "
        "in the summary.",
    ]
    lis = "".join(f"<li>{x}</li>" for x in items)
    return (f"<section id=\"statements\"><h2>What reproduced and what did not</h2>"
            f"<ul class=\"statements\">{lis}</ul>"
            f"<p class=\"convention\">{_e(AZIMUTH_CONVENTION)}</p></section>")


# --- Table 2 -------------------------------------------------------------------------------
HELD = {6, 7, 8}  # k7–k9: the planar sub-model's axial row, held at prior values


def _table2(exp: Experiment) -> str:
    columns: list[tuple[str, str, list[str], str]] = []  # (group, head, cells, css)
    for method in paper.METHODS:
        p = paper.TABLE2[method]
        columns.append((method.upper(), "paper's", [_k(v, i) for i, v in enumerate(p.k)]
                        + [f"{p.runtime_s:.2f} s"], "paper"))
        for search in ("paper", "data"):
            label = f"{method} --search {search}"
            if exp.of(label):
                columns.append((method.upper(), f"ours, {search}",
                                _ours(exp, label), ""))
    others: list[tuple[str, str, list[str], str]] = []
    for label in ("lm", "auto"):
        if exp.of(label):
            others.append((label, "ours", _ours(exp, label), ""))
    truth = [*exp.truth_K.reshape(-1), *exp.truth_b]
    others.append(("truth", "simulated", [_k(v, i) for i, v in enumerate(truth)] + ["—"],
                   "truth"))
    caption = ("The paper's Table 2 (simulated drilling) beside ours from the bench's "
               "drilling-sim run: K (k1–k9, row by row) and b (k10–k12, µT) of B = K(m − b), "
               "each of ours from the seed with the median azimuth error; the mean run time "
               "over the seeds (ours in ms). — : a parameter the one-axis sub-model holds "
               "at its prior value (the axial row), not estimated.")
    rest = ("lm and auto on the same data, and the truth: the simulated sensor (the paper's "
            "ISO column) with the collar magnet's field added to b.")
    return ("<section id=\"table2\"><h2>Table 2: parameters and mean run time</h2>"
            + _param_table(columns, caption) + _param_table(others, rest) + "</section>")


def _param_table(columns: list[tuple[str, str, list[str], str]], caption: str) -> str:
    groups: list[tuple[str, int]] = []
    for group, *_ in columns:
        if groups and groups[-1][0] == group:
            groups[-1] = (group, groups[-1][1] + 1)
        else:
            groups.append((group, 1))
    top = "".join(f"<th class=\"num group\" colspan=\"{n}\">{_e(g)}</th>" for g, n in groups)
    sub = "".join(f"<th class=\"num {css}\">{_e(h)}</th>" for _, h, _, css in columns)
    rows = []
    for i in range(13):
        name = f"k{i + 1} <span class=\"p\">{PARAM_NAMES[i]}</span>" if i < 12 else \
            "mean run time"
        sep = " class=\"sep\"" if i in (9, 12) else ""
        cells = "".join(f"<td class=\"num {css}\" data-k=\"{i + 1}\">{_e(c[i])}</td>"
                        for _, _, c, css in columns)
        rows.append(f"<tr{sep}><th>{name}</th>{cells}</tr>")
    return (f"<div class=\"wide\"><table class=\"grid table2\"><caption>{_e(caption)}"
            f"</caption><thead><tr><th></th>{top}</tr><tr><th>parameter</th>{sub}</tr>"
            f"</thead><tbody>{''.join(rows)}</tbody></table></div>")


def _ours(exp: Experiment, label: str) -> list[str]:
    solve = exp.typical(label)
    values = [*solve.result.K.reshape(-1), *solve.result.b]
    planar = solve.result.model == "planar"
    cells = ["—" if planar and i in HELD else _k(v, i) for i, v in enumerate(values)]
    runtime = float(np.mean([s.result.runtime_s for s in exp.of(label)]))
    return [*cells, f"{1e3 * runtime:.1f} ms"]


def _k(v: float, i: int) -> str:
    return f"{v:.4f}"


# --- figures -------------------------------------------------------------------------------
def figures(drilling: Experiment, turntable: Experiment) -> list[Figure]:
    """Figs. 3, 5 and 6 in the paper's form, one panel per method, the truth beside."""
    out: list[Figure] = []
    fits = _fits(turntable)
    ref = turntable.reference
    png = plots.horizontal_circle(turntable.samples.m, fits, ref.total_uT, ref.dip_deg)
    if png:
        out.append(Figure("fig3", "Fig. 3: the horizontal circle, turntable run",
                          "Bx, By of the turntable run raw and after each method (the seed "
                          "with the median azimuth error), and after the true K and b (the "
                          "floor: the moved magnet keeps even the truth off the circle).",
                          png))
    fits = _fits(drilling)
    ref = drilling.reference
    n = len(drilling.samples)
    floor = drilling.floor
    png = plots.field_error(np.arange(n, dtype=float), drilling.samples.m, fits,
                            ref.total_uT, limit_uT=paper.TABLE2["iso"].field_error_uT,
                            x_label=plots.SAMPLE_AXIS)
    if png:
        out.append(Figure("fig5", "Fig. 5: field magnitude error, drilling run",
                          "‖K(m − b)‖ − 52.65 µT against sample, per method; dotted: the "
                          "paper's ISO ±0.2 µT. Last panel: the true K and b on the same "
                          f"samples, the noise floor (±{floor.field_range_uT:.3f} µT).", png))
    errors = {f.label: drilling.score(f.K, f.b).azimuth_error_deg for f in fits}
    png = plots.azimuth_error(errors, "against the true heading (nothing fitted)")
    if png:
        out.append(Figure("fig6", "Fig. 6: azimuth absolute error, drilling run",
                          "|ψ − ψ_true| per sample with ψ = atan2(Bx, By) (paper eq. 1), "
                          "the error the paper's 0° reference reads, constant included: "
                          "the constant is the heading reference one-axis data cannot fix. "
                          f"Truth panel: the floor ({floor.azimuth_mae_deg:.3f}°).", png))
    png = plots.azimuth_error({k: without_constant_deg(v) for k, v in errors.items()},
                              "less its constant (what one-axis data determine)")
    if png:
        out.append(Figure("fig6b", "Fig. 6 less the constant heading reference",
                          "The same errors with each method's mean (circular) removed: what "
                          "the data identify. Truth panel: the floor "
                          f"({floor.azimuth_mae_less_constant_deg:.3f}°).", png))
    return out


def _fits(exp: Experiment) -> list[plots.Fit]:
    fits = []
    for label in exp.labels():
        r = exp.typical(label).result
        fits.append(plots.Fit(label, r.K, r.b))
    fits.append(plots.Fit("truth (noise floor)", exp.truth_K, exp.truth_b))
    return fits


# --- targets -------------------------------------------------------------------------------
def _targets(targets: Sequence[TargetLine]) -> str:
    if not targets:
        return ""
    rows = "".join(f"<tr><td>{_e(t.name)}</td><td class=\"num\">{t.value:.4g}</td>"
                   f"<td>{_e(t.op)}</td><td class=\"num\">{t.limit:.4g}</td>"
                   f"<td class=\"{'pass' if t.passed else 'fail'}\">"
                   f"{'PASS' if t.passed else 'MISS'}</td></tr>" for t in targets)
    return ("<section id=\"targets\"><h2>Targets (the claims the bench can check)</h2>"
            "<table class=\"grid\"><thead><tr><th>target</th><th class=\"num\">value</th>"
            "<th>op</th><th class=\"num\">limit</th><th>verdict</th></tr></thead>"
            f"<tbody>{rows}</tbody></table></section>")


PAGE_CSS = """
body { max-width: 10.5in; }
.wide { overflow-x: auto; }
.table2 { font-size: 8pt; }
.table2 th.group { text-align: center; border-bottom: 0.5px solid #999; }
.table2 td.paper, .summary tr.paper td, .summary tr.paper th { background: #f3f0e6; }
.table2 td.truth, .summary tr.floor td, .summary tr.floor th { background: #eef3f7; }
.statements li { margin: 3pt 0; }
.convention { font-size: 9pt; color: #333; border-left: 3px solid #999; padding-left: 6pt; }
.rank { font-size: 9pt; }
"""
