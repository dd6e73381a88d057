"""Gross outliers, removed before any method runs (issue 9, item 3).

One sample of 10⁶ µT among 400 took every method's field error from 0.05 to ~15 µT with
exit 0.  Three gates, in order; each sample removed is reported with its time and reason:

1. ``range``: a magnetometer axis at or beyond the sensor's ±1000 µT, or an accelerometer
   axis at or beyond ±8 g (the sensor sub clips there: docs/sensor-sub-protocol.md).
2. ``distance``: a reading more than ``DISTANCE_FACTOR`` × the median distance from the
   readings' coordinate-wise median.  No calibratable reading is that far (the raw
   ellipsoid of a sensor with cond K ≤ 10 stays well inside), and taking these out first
   keeps the algebraic first fit below from being dragged by a 10× spike.
3. ``residual``: the residual after a robust first fit (the closed-form ellipsoid start,
   chosen by least median residual among fits on random subsets, or the single-axis
   reduced fit; refitted without the flagged samples until the flags settle) lies more
   than ``RESIDUAL_FACTOR`` × the residuals' robust spread (1.4826 × MAD) from their
   median **and** more than ``GROSS_FRACTION`` × F.  The second floor is
   what leaves a magnet moved near the sensor (a few µT over a stretch) to
   ``disturbance.py``, which leaves it out of the fit as a disturbed stretch instead.

Finite values outside the range are samples, not file errors: the CSV loader refuses only
non-numeric, non-finite or overflowing cells (``bench.reference.samples.parse_cell``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bench.calibration.chunks import spans
from bench.calibration.ellipsoid import EllipsoidFitError, initial_guess
from bench.calibration.metrics import disturbed_stretches
from bench.calibration.params import apply
from bench.calibration.reduced import axial_field, fit_planar
from bench.calibration.single_axis import detect
from bench.reference.robust import robust_scale
from bench.reference.samples import MIN_SAMPLES, SampleSet

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
MAG_RANGE_UT = 1000.0
ACCEL_RANGE_MS2 = 8 * 9.80665
DISTANCE_FACTOR = 4.0
RESIDUAL_FACTOR = 10.0
GROSS_FRACTION = 0.25
MAX_PASSES = 5
SUBSETS = 24  # random subsets for the least-median first fit
SUBSET_SIZE = 60
SCORE_SAMPLES = 20000  # samples the subsets are scored on (a random choice beyond that)
WARN_FRACTION = 0.05  # more than this share removed: say the sensor or link is suspect
REASONS = ("range", "distance", "residual")


@dataclass
class Outliers:
    """Samples removed before fitting: their times and why (one of ``REASONS`` each)."""

    t_s: list[float] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)
    threshold_uT: float | None = None  # the residual gate that applied
    runs: list[tuple[float, float, int]] = field(default_factory=list)  # consecutive removals

    @property
    def count(self) -> int:
        return len(self.t_s)

    def to_dict(self) -> dict:
        return {"count": self.count, "t_s": list(self.t_s), "reason": list(self.reason)}

    def note(self) -> str | None:
        if not self.count:
            return None
        parts = []
        for code, what in (("range", "at or beyond the sensor's ±1000 µT / ±8 g range"),
                           ("distance", f"over {DISTANCE_FACTOR:g}× the median distance "
                                        "from the other readings"),
                           ("residual", "with a residual after a robust first fit over "
                                        f"{RESIDUAL_FACTOR:g}× the robust spread and "
                                        f"{GROSS_FRACTION:g}× F")):
            n = self.reason.count(code)
            if n:
                parts.append(f"{n} {what}")
        where = ", ".join(f"{a:.2f} s" if n == 1 else f"{a:.2f}–{b:.2f} s ({n})"
                          for a, b, n in self.runs[:6])
        more = f" and {len(self.runs) - 6} more" if len(self.runs) > 6 else ""
        return (f"removed {self.count} outlier sample(s) before fitting: " + "; ".join(parts)
                + f" (t = {where}{more})")


def screen(samples: SampleSet, field_uT: float, dip_deg: float) -> tuple[SampleSet, Outliers]:
    """The samples to fit and the outliers taken out (see the module docstring)."""
    reason = np.full(len(samples), "", dtype=object)
    out = (np.abs(samples.m) >= MAG_RANGE_UT).any(axis=1) | \
        (np.abs(samples.g) >= ACCEL_RANGE_MS2).any(axis=1) | \
        (np.linalg.norm(samples.g, axis=1) == 0)
    reason[out] = "range"
    far = _far(samples.m, ~out)
    reason[far] = "distance"
    kept = reason == ""
    threshold = None
    if kept.sum() >= MIN_SAMPLES:
        # the gate sees only what the first two let through (no copy when that is all)
        idx = np.flatnonzero(kept)
        g, m = (samples.g, samples.m) if kept.all() else (samples.g[idx], samples.m[idx])
        gross, threshold = _residual_gate(g, m, np.ones(len(idx), bool), field_uT, dip_deg)
        reason[idx[gross]] = "residual"
    removed = reason != ""
    outliers = Outliers([float(t) for t in samples.t_s[removed]],
                        [str(r) for r in reason[removed]], threshold,
                        disturbed_stretches(samples.t_s, removed, max_gap=0))
    return (samples if not removed.any() else samples.subset(~removed)), outliers


def warning(outliers: Outliers, total: int) -> str | None:
    if total and outliers.count / total > WARN_FRACTION:
        return (f"{outliers.count} of {total} samples ({100 * outliers.count / total:.0f} %) "
                "were outliers: check the sensor, its wiring and the link before trusting "
                "this calibration")
    return None


def _far(m: Array, use: Mask) -> Mask:
    if use.sum() < MIN_SAMPLES:
        return np.zeros(len(m), bool)
    centre = np.median(m[use], axis=0)
    d = np.empty(len(m))
    with np.errstate(over="ignore", invalid="ignore"):  # range outliers may square to inf
        for sl in spans(len(m)):
            d[sl] = np.linalg.norm(m[sl] - centre, axis=1)
    return use & (d > DISTANCE_FACTOR * np.median(d[use]))


def _residual_gate(g: Array, m: Array, kept: Mask, field_uT: float, dip_deg: float
                   ) -> tuple[Mask, float | None]:
    """Samples whose residual after a robust first fit is gross, and the gate used."""
    flagged = ~kept
    threshold = None
    rng = np.random.default_rng(0)  # the subsets of the first pass: seeded, reproducible
    for first in (True, *[False] * (MAX_PASSES - 1)):
        channels = _first_fit_residuals(g, m, ~flagged, field_uT, dip_deg,
                                        rng if first else None)
        if channels is None:
            return np.zeros(len(m), bool), None
        gross = np.zeros(len(m), bool)
        for r in channels:
            centre = np.median(r[~flagged])
            spread = robust_scale(r[~flagged], centre)
            threshold = max(RESIDUAL_FACTOR * spread, GROSS_FRACTION * field_uT)
            gross |= np.abs(r - centre) > threshold
        new = kept & gross
        if not first and np.array_equal(new, flagged & kept):
            break
        flagged = ~kept | new
        if (~flagged).sum() < MIN_SAMPLES:
            return np.zeros(len(m), bool), None
    return flagged & kept, threshold


def _first_fit_residuals(g: Array, m: Array, use: Mask, field_uT: float, dip_deg: float,
                         rng: np.random.Generator | None) -> list[Array] | None:
    """Residual channels (µT) of every sample against a fit made on ``use`` only: the
    reduced fit's in-plane and axial residuals on single-axis data, else the ellipsoid
    start's field-magnitude and dot-product residuals.

    An algebraic ellipsoid fit is dragged by a far sample (one 3×F reading among 400 moved
    the others' residuals to ~5 µT), so with ``rng`` the fit is also made on random
    subsets and the one with the least median residual over all samples is kept (least
    median of squares): some subset is free of outliers, and the median ignores them.
    """
    single = detect(m[use], g[use])
    if single is not None:
        fit = fit_planar(g[use], m[use], single, field_uT, dip_deg)
        B = apply(fit.theta[:9].reshape(3, 3), fit.theta[9:], m)
        along = B @ single.axis
        g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
        b_axial = axial_field(g_unit[use], single.axis, field_uT, dip_deg)
        in_plane = np.linalg.norm(B - np.outer(along, single.axis), axis=1)
        return [in_plane - np.sqrt(field_uT**2 - b_axial**2), along - b_axial]
    pool = np.flatnonzero(use)
    candidates: list = [slice(None) if use.all() else pool]  # no copy when all are used
    if rng is not None and len(pool) > 2 * SUBSET_SIZE:
        candidates += [rng.choice(pool, SUBSET_SIZE, replace=False) for _ in range(SUBSETS)]
    score_on = pool if len(pool) <= SCORE_SAMPLES or rng is None else \
        rng.choice(pool, SCORE_SAMPLES, replace=False)
    best, best_score = None, np.inf
    for pick in candidates:
        channels = _ellipsoid_residuals(g, m, pick, field_uT, dip_deg, score_on)
        if channels is None:
            continue
        score = float(np.median(np.abs(channels[0])))
        if score < best_score:
            best, best_score = pick, score
    if best is None:
        return None
    return _ellipsoid_residuals(g, m, best, field_uT, dip_deg, slice(None))


def _ellipsoid_residuals(g: Array, m: Array, pick: NDArray[np.intp] | slice, field_uT: float,
                         dip_deg: float, at: NDArray[np.intp] | slice) -> list[Array] | None:
    try:
        K, b = initial_guess(g[pick], m[pick], field_uT, dip_deg)
    except (EllipsoidFitError, np.linalg.LinAlgError, ValueError):
        return None
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(b))):
        return None
    g, m = g[at], m[at]
    magnitude, dot = np.empty(len(m)), np.empty(len(m))
    for sl in spans(len(m)):  # a block at a time: the gate runs on every sample
        B = apply(K, b, m[sl])
        g_unit = g[sl] / np.linalg.norm(g[sl], axis=1, keepdims=True)
        magnitude[sl] = np.linalg.norm(B, axis=1) - field_uT
        dot[sl] = np.sum(g_unit * B, axis=1) - field_uT * np.sin(np.radians(dip_deg))
    return [magnitude, dot]
