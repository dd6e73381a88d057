"""The run report's figures, each a function of plain data returning PNG bytes.

Why this shape: every figure is built on its own ``matplotlib.figure.Figure`` and drawn by
the Agg canvas, never through pyplot, whose global figure manager is neither thread-safe
nor headless-safe; fonts are set per element for the same reason (``rcParams`` is global).
A figure that does not apply to the data (no convergence history, no stations) is not
produced: the function returns ``None``.

Sizes are for print: 7 in wide (A4 with 15 mm margins leaves 7.2 in), 8–9 pt text, drawn
at 150 dpi; the HTML report shows each image at its physical width, so the print matches.

The figures after the seed paper (Yang et al., ISO compensation): the horizontal circle
before and after compensation (its Fig. 3), the field-magnitude error against time
(Fig. 5), the heading error against the turntable's encoder (Fig. 6, where the paper has
the azimuth against a 0° reference); and the optimisers' convergence, the coverage of the
sphere of field directions, and the verification stations against their limits.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator
from numpy.typing import ArrayLike, NDArray

from bench.outcomes import Measurement, Verdict
from bench.reference.coverage import SECTIONS, field_directions, section_centres, visited_sections

Array = NDArray[np.float64]
WIDTH_IN = 7.0
DPI = 150
TEXT_PT = 9.0
SMALL_PT = 8.0
RAW_COLOUR = "0.45"
METHOD_COLOURS = {"lm": "tab:blue", "auto": "tab:green", "pso": "tab:orange",
                  "so": "tab:purple", "iso": "tab:red"}
PASS_COLOUR, FAIL_COLOUR = "tab:green", "tab:red"
MAX_POINTS = 20_000  # per scatter
TIME_AXIS = "time since the first sample (s)"
SAMPLE_AXIS = "sample"


@dataclass(frozen=True)
class Fit:
    """One calibration to draw: its label (the method) and ``B = K(m − b)``."""

    label: str
    K: Array
    b: Array

    def apply(self, m: ArrayLike) -> Array:
        return (np.asarray(m, float) - self.b) @ self.K.T


def colour(label: str) -> str:
    """The same colour for a method in every figure (``lm#2`` and ``iso --search paper``
    share ``lm``'s and ``iso``'s)."""
    return METHOD_COLOURS.get(label.split("#")[0].split(" ")[0], "tab:gray")


# --- Fig. 3: the horizontal circle -----------------------------------------------------
def horizontal_circle(m: ArrayLike, fits: Sequence[Fit], field_uT: float, dip_deg: float,
                      axis: ArrayLike | None = None) -> bytes | None:
    """The field's components in the plane normal to the rotation ``axis`` (sensor z by
    default): raw, then after each method's compensation, with the circle of radius
    F·cos(dip) a perfect calibration puts them on (the paper's Fig. 3).

    Only for single-axis data (a sweep, a spin): on full-attitude data the points fill a
    sphere and the plane means nothing.
    """
    m = np.asarray(m, float)
    if len(m) == 0:
        return None
    u, v, names = _plane_basis(axis)
    radius = field_uT * np.cos(np.radians(dip_deg))
    panels = [("raw (uncompensated)", m, RAW_COLOUR)] + \
        [(f.label, f.apply(m), colour(f.label)) for f in fits]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig = _figure(WIDTH_IN * cols / 3 if cols < 3 else WIDTH_IN, 2.45 * rows + 0.35)
    circle = np.linspace(0, 2 * np.pi, 361)
    every = _thin(len(m))
    for i, (title, B, col) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1)
        x, y = B @ u, B @ v
        ax.plot(x[every], y[every], ".", ms=1.6, color=col, alpha=0.6)
        ax.plot(radius * np.cos(circle), radius * np.sin(circle), "--", color="k", lw=0.8,
                zorder=3)  # over the points, or a good fit would hide it
        ax.plot([0], [0], "+", color="k", ms=5, mew=0.8)
        ax.set_aspect("equal", adjustable="datalim")
        err = np.hypot(x, y) - radius
        around = "" if i == 0 else f"\ncovers {100 * _arc_covered(x, y):.0f} % of the circle"
        ax.set_title(f"{title}\noff the circle: rms {np.sqrt(np.mean(err**2)):.2f} µT"
                     + around, fontsize=SMALL_PT)
        ax.set_xlabel(f"{names[0]} (µT)", fontsize=SMALL_PT)
        ax.set_ylabel(f"{names[1]} (µT)", fontsize=SMALL_PT)
        _ticks(ax, nbins=4)
    fig.suptitle(f"Horizontal circle before and after compensation (dashed: radius "
                 f"F·cos(dip) = {radius:.2f} µT)",
                 fontsize=TEXT_PT)
    return _png(fig)


def _arc_covered(x: Array, y: Array, sectors: int = 36) -> float:
    """Fraction of the circle's 10° sectors the compensated field points into: a solution
    that collapses the circle to an arc (or a point) can still sit on the circle."""
    k = np.floor(np.mod(np.arctan2(y, x), 2 * np.pi) / (2 * np.pi / sectors)).astype(int)
    return len(np.unique(k)) / sectors


def _plane_basis(axis: ArrayLike | None) -> tuple[Array, Array, tuple[str, str]]:
    """Two unit vectors spanning the plane normal to ``axis``; the sensor's x and y when
    the axis is within 10° of its z (so the labels can say Bx, By)."""
    a = np.array([0.0, 0.0, 1.0]) if axis is None else np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    if abs(a[2]) > np.cos(np.radians(10)):
        return np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), ("Bx", "By")
    u = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(a, u), ("B·u", "B·v")


# --- Fig. 5: field magnitude error against time ----------------------------------------
def field_error(t_s: ArrayLike, m: ArrayLike, fits: Sequence[Fit], field_uT: float,
                limit_uT: float | None = None, x_label: str = TIME_AXIS) -> bytes | None:
    """|K(m − b)| − F against time, one panel per method (the paper's Fig. 5), with the
    run's total-field tolerance as dotted lines.  Gaps in the recording (between
    revolutions) are left as gaps, not bridged by a line.  ``t_s`` may be the sample
    number instead (``x_label=SAMPLE_AXIS``), as the paper draws it."""
    t, m = np.asarray(t_s, float), np.asarray(m, float)
    if len(m) == 0 or not fits:
        return None
    cut = _gaps(t)
    t = np.insert(t - t[0], cut, np.nan)
    fig = _figure(WIDTH_IN, 0.4 + 1.15 * len(fits))
    axes = fig.subplots(len(fits), 1, sharex=True, squeeze=False)[:, 0]
    for ax, f in zip(axes, fits, strict=True):
        err = np.linalg.norm(f.apply(m), axis=1) - field_uT
        line = np.insert(err, cut, np.nan)
        keep = _envelope(line)
        ax.plot(t[keep], line[keep], lw=0.7, color=colour(f.label))
        ax.axhline(0.0, color="k", lw=0.5)
        if limit_uT is not None:
            for s in (-1, 1):
                ax.axhline(s * limit_uT, color="k", lw=0.7, ls=":")
            low, high = ax.get_ylim()  # both tolerance lines in view, not clipped at a frame
            ax.set_ylim(min(low, -1.15 * limit_uT), max(high, 1.15 * limit_uT))
        _panel_title(ax, f"{f.label}: rms {np.sqrt(np.mean(err**2)):.3f} µT, "
                     f"max |e| {np.max(np.abs(err)):.3f} µT")
        ax.set_ylabel("µT", fontsize=SMALL_PT)
        _ticks(ax, nbins=4)
    axes[-1].set_xlabel(x_label, fontsize=SMALL_PT)
    lim = "" if limit_uT is None else f"; dotted: ±{limit_uT:g} µT"
    against = "sample" if x_label == SAMPLE_AXIS else "time"
    fig.suptitle(f"Field magnitude error |B| − {field_uT:.3f} µT against {against}{lim}",
                 fontsize=TEXT_PT)
    return _png(fig)


def _gaps(t: Array) -> NDArray[np.intp]:
    """Where to break a line: after every step longer than 5 median sample intervals."""
    dt = np.diff(t)
    step = float(np.median(dt)) if dt.size else 0.0
    return np.flatnonzero(dt > 5 * step) + 1 if step > 0 else np.array([], np.intp)


# --- Fig. 6: heading error against the encoder -----------------------------------------
def heading_error(outer_deg: Sequence[ArrayLike], errors: Mapping[str, Sequence[ArrayLike]],
                  labels: Sequence[str] | None = None) -> bytes | None:
    """Each method's heading error against the turntable's encoder angle, one panel per
    method and one line per revolution (the paper's Fig. 6 measures the azimuth against a
    0° reference; here the reference is the encoder, the one the bench trusts)."""
    if not errors or not outer_deg:
        return None
    labels = list(labels or [f"rev {i + 1}" for i in range(len(outer_deg))])
    fig = _figure(WIDTH_IN, 0.55 + 1.15 * len(errors))
    axes = fig.subplots(len(errors), 1, sharex=True, squeeze=False)[:, 0]
    styles = ("-", "--", ":", "-.")
    for ax, (method, per_rev) in zip(axes, errors.items(), strict=True):
        every = np.concatenate([np.asarray(e, float) for e in per_rev])
        for i, (outer, err) in enumerate(zip(outer_deg, per_rev, strict=True)):
            x, y = _unwrapped_lines(np.asarray(outer, float), np.asarray(err, float))
            ax.plot(x, y, styles[i % len(styles)], lw=0.8, color=colour(method),
                    label=labels[i])
        ax.axhline(0.0, color="k", lw=0.5)
        _panel_title(ax, f"{method}: rms {np.sqrt(np.mean(every**2)):.3f}°, "
                     f"max |e| {np.max(np.abs(every)):.3f}°")
        ax.set_ylabel("deg", fontsize=SMALL_PT)
        _ticks(ax, nbins=4)
    if len(labels) > 1:
        handles = [Line2D([], [], ls=styles[i % len(styles)], color="0.2", lw=1.0)
                   for i in range(len(labels))]
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6),
                   fontsize=SMALL_PT, frameon=False, handlelength=2.5)
    axes[-1].set_xlim(0, 360)
    axes[-1].set_xticks(np.arange(0, 361, 45))
    axes[-1].set_xlabel("turntable outer-axis encoder (deg)", fontsize=SMALL_PT)
    fig.suptitle("Heading error against the turntable encoder (constant offset per "
                 "revolution removed)", fontsize=TEXT_PT)
    return _png(fig)


def azimuth_error(errors: Mapping[str, ArrayLike], reference: str) -> bytes | None:
    """Each method's absolute azimuth error against the sample number, one panel per
    method, its mean dashed (the paper's Fig. 6, "mean absolute error 2.1°"); ``reference``
    says what the error is taken against (the figure's title ends with it)."""
    series = {k: np.abs(np.asarray(v, float)) for k, v in errors.items() if np.size(v)}
    if not series:
        return None
    fig = _figure(WIDTH_IN, 0.4 + 1.15 * len(series))
    axes = fig.subplots(len(series), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (label, err) in zip(axes, series.items(), strict=True):
        keep = _envelope(err)
        ax.plot(np.arange(len(err))[keep], err[keep], lw=0.7, color=colour(label))
        mean = float(np.mean(err))
        ax.axhline(mean, color="k", lw=0.8, ls="--")
        ax.set_ylim(0.0, 1.12 * float(np.max(err)) or 1.0)  # a flat line off the frame
        _panel_title(ax, f"{label}: mean |e| {mean:.3f}°, max {np.max(err):.3f}°")
        ax.set_ylabel("deg", fontsize=SMALL_PT)
        _ticks(ax, nbins=4)
    axes[-1].set_xlabel(SAMPLE_AXIS, fontsize=SMALL_PT)
    fig.suptitle(f"Azimuth absolute error against sample (dashed: the mean), {reference}",
                 fontsize=TEXT_PT)
    return _png(fig)


def _unwrapped_lines(outer: Array, y: Array) -> tuple[Array, Array]:
    """Angles in [0, 360) with a break (NaN) where the angle or the error wraps, so no
    line crosses the plot."""
    x = np.mod(outer, 360.0)
    cut = np.flatnonzero((np.abs(np.diff(x)) > 180.0) | (np.abs(np.diff(y)) > 180.0)) + 1
    return np.insert(x, cut, np.nan), np.insert(y, cut, np.nan)


# --- convergence -----------------------------------------------------------------------
def convergence(histories: Mapping[str, ArrayLike]) -> bytes | None:
    """Best objective after each iteration of the population optimisers (pso, so, iso),
    on a log scale; ``None`` when no method kept a history (lm and auto solve directly)."""
    series = {k: np.asarray(v, float) for k, v in histories.items()
              if v is not None and np.asarray(v).size}
    if not series:
        return None
    fig = _figure(WIDTH_IN, 2.9)
    ax = fig.add_subplot(1, 1, 1)
    for label, h in series.items():
        positive = np.where(np.isfinite(h) & (h > 0), h, np.nan)  # a log axis
        ax.plot(np.arange(1, h.size + 1), positive, lw=1.2, color=colour(label),
                label=f"{label}: final {h[-1]:.4g}")
    ax.set_yscale("log")
    ax.set_xlabel("iteration", fontsize=SMALL_PT)
    ax.set_ylabel("best objective (µT²)", fontsize=SMALL_PT)
    ax.grid(True, which="major", lw=0.4, alpha=0.5)
    ax.legend(fontsize=SMALL_PT, frameon=False)
    ax.tick_params(which="both", labelsize=SMALL_PT)  # a log axis labels minor ticks too
    fig.suptitle("Convergence of the population optimisers (paper eq. 4 with the dip "
                 "penalty)", fontsize=TEXT_PT)
    return _png(fig)


# --- coverage of the sphere ------------------------------------------------------------
def coverage(m: ArrayLike, sections: int = SECTIONS) -> bytes | None:
    """The raw field directions (about their mean) on an equal-area (Mollweide) map of
    the sphere, with the ``sections`` cells' centres: filled where the field went, hollow
    where it did not (the count ``bench.reference.coverage`` checks before a full-attitude
    solve)."""
    m = np.asarray(m, float)
    if len(m) < 2:
        return None
    d = field_directions(m)
    centres = section_centres(sections)
    hit = visited_sections(m, sections)
    fig = _figure(WIDTH_IN, 3.6)
    ax = fig.add_subplot(1, 1, 1, projection="mollweide")
    lon, lat = _lon_lat(d[_thin(len(d))])
    ax.plot(lon, lat, ".", ms=1.2, color="tab:blue", alpha=0.35)
    clon, clat = _lon_lat(centres)
    ax.plot(clon[hit], clat[hit], "o", ms=5, color="tab:green", mec="k", mew=0.5)
    ax.plot(clon[~hit], clat[~hit], "o", ms=5, mfc="none", mec="0.35", mew=0.7)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.set_xticks(np.radians(np.arange(-120, 121, 60)))
    ax.tick_params(labelsize=SMALL_PT - 1)
    ax.tick_params(axis="x", labelcolor="0.4")
    ax.set_xlabel("direction in the sensor's x–y plane (deg from +x)", fontsize=SMALL_PT)
    ax.set_ylabel("elevation towards +z (deg)", fontsize=SMALL_PT)
    handles = [Line2D([], [], ls="", marker="o", ms=3, color="tab:blue"),
               Line2D([], [], ls="", marker="o", ms=5, color="tab:green", mec="k", mew=0.5),
               Line2D([], [], ls="", marker="o", ms=5, mfc="none", mec="0.35", mew=0.7)]
    fig.legend(handles, ["field direction", "section visited", "section not visited"],
               loc="outside lower center", ncol=3, fontsize=SMALL_PT, frameon=False)
    n = int(np.count_nonzero(hit))
    fig.suptitle(f"Coverage of the sphere of field directions: {n} of {sections} "
                 f"sections ({100 * n / sections:.0f} %)", fontsize=TEXT_PT)
    return _png(fig)


def _lon_lat(d: Array) -> tuple[Array, Array]:
    return np.arctan2(d[:, 1], d[:, 0]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))


# --- verification stations -------------------------------------------------------------
def verification(checks: Sequence[Measurement]) -> bytes | None:
    """Each station's error against its limits, one panel per quantity (total field, dip,
    inclination, azimuth); a failed check is a red cross, a passed one a green dot."""
    if not checks:
        return None
    names = list(dict.fromkeys(c.name for c in checks))
    stations = list(dict.fromkeys(c.station or "-" for c in checks))
    row = {s: i for i, s in enumerate(stations)}
    cols = min(len(names), 4)
    rows = -(-len(names) // cols)
    fig = _figure(WIDTH_IN, max(2.4, 0.9 + rows * (0.22 * len(stations) + 0.55)))
    axes = fig.subplots(rows, cols, sharey=True, squeeze=False).ravel()
    for ax, name in zip(axes, names, strict=False):
        mine = [c for c in checks if c.name == name]
        y = np.array([row[c.station or "-"] for c in mine], float)
        x = np.array([c.value for c in mine], float)
        ok = np.array([c.verdict == Verdict.PASS for c in mine])
        ax.plot(x[ok], y[ok], "o", ms=4, color=PASS_COLOUR, label="pass")
        ax.plot(x[~ok], y[~ok], "x", ms=6, mew=1.5, color=FAIL_COLOUR, label="fail")
        limits = [v for c in mine for v in (c.low, c.high) if v is not None]
        for v in sorted(set(limits)):
            ax.axvline(v, color="k", lw=0.8, ls="--")
        ax.axvline(0.0, color="0.6", lw=0.5)
        span = max([abs(v) for v in limits] + list(np.abs(x)) + [1e-12])
        ax.set_xlim(-1.15 * span, 1.15 * span)
        ax.set_title(f"{name} ({mine[0].unit})", fontsize=SMALL_PT)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4, symmetric=True))
        ax.tick_params(labelsize=SMALL_PT - 0.5)
        ax.grid(True, axis="y", lw=0.3, alpha=0.5)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    axes[0].set_yticks(range(len(stations)))
    axes[0].set_yticklabels(stations)
    axes[0].invert_yaxis()
    failed = sum(c.verdict != Verdict.PASS for c in checks)
    fig.suptitle(f"Verification: {len(checks) - failed} of {len(checks)} checks within their "
                 "limits (dashed)", fontsize=TEXT_PT)
    return _png(fig)


# --- helpers ---------------------------------------------------------------------------
def _envelope(y: Array, cap: int = MAX_POINTS) -> NDArray[np.intp]:
    """Indices of ``y`` (in order) that draw the same line with at most about ``cap``
    points: of each run of k samples its lowest and its highest, so a spike (a magnet, an
    outlier) is never thinned away; NaN gaps are kept."""
    n = len(y)
    if n <= cap:
        return np.arange(n)
    k = -(-n // (cap // 2))
    nb = n // k
    block = np.where(np.isnan(y[:nb * k]), 0.0, y[:nb * k]).reshape(nb, k)
    lo, hi = block.argmin(axis=1), block.argmax(axis=1)
    start = np.arange(nb) * k
    idx = np.column_stack([start + np.minimum(lo, hi), start + np.maximum(lo, hi)]).ravel()
    return np.unique(np.concatenate([idx, np.flatnonzero(np.isnan(y)), np.arange(nb * k, n)]))


def _thin(n: int, cap: int = MAX_POINTS) -> slice:
    """Every k-th of ``n`` points, at most ``cap`` of them: a scatter of a long run (an hour
    at 100 Hz) looks the same thinned and draws in a fraction of the time."""
    return slice(None, None, max(1, -(-n // cap)))


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _panel_title(ax: Axes, text: str) -> None:
    """A panel's figures above it, left: inside the axes they would hide data."""
    ax.set_title(text, loc="left", fontsize=SMALL_PT, pad=2)


def _ticks(ax: Axes, nbins: int) -> None:
    ax.tick_params(labelsize=SMALL_PT)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=nbins + 1))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=nbins))
    ax.grid(True, lw=0.3, alpha=0.5)


def _png(fig: Figure) -> bytes:
    """The figure as a 256-colour PNG: a third of the bytes of matplotlib's true-colour
    one (noisy traces compress badly) at no visible cost, and no software version in it,
    so the same data give the same bytes.  Pillow is matplotlib's own dependency."""
    from PIL import Image

    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    image = Image.fromarray(np.ascontiguousarray(rgb)).quantize(
        colors=256, method=Image.Quantize.FASTOCTREE)
    buf = io.BytesIO()
    image.save(buf, format="PNG", dpi=(DPI, DPI))
    return buf.getvalue()


__all__ = ["DPI", "SAMPLE_AXIS", "TIME_AXIS", "WIDTH_IN", "Fit", "azimuth_error",
           "colour", "convergence", "coverage", "field_error", "heading_error",
           "horizontal_circle", "verification"]
