"""Handedness: K against its mirror image.

‖K(m − b)‖ does not change under any orthogonal map, and ĝ·K(m − b) does not change under
the reflection D = I − 2wwᵀ when every gravity direction ĝ lies in the plane normal to w
(dual-axis sweeps at several tilts without a roll re-clamp: gravity stays in the sensor's
x–z plane).  Then K and D·K fit equally well and a solver returns either (PSO returned
the mirror in 3 of 5 seeds, with a 90° azimuth error).  The rule (issue 9, item 2):

* gravity directions not coplanar: the data determine handedness; keep the sign they give.
  det K < 0 means the raw axes are left-handed (a swapped wire or axis map): the result is
  written with a warning and can never be certified;
* coplanar: choose det K > 0 (a right-handed sensor), say so, and report the two-fold
  ambiguity in ``observability.unobservable``.

Coplanar means the rms of ĝ·w is below ``MIRROR_TOLERANCE`` (≈ 3°): more than a clamp or
accelerometer misalignment can produce, so a "determined" verdict rests on attitudes the
plan really visited, not on small mounting errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bench.calibration.numerics import canonical_sign

Array = NDArray[np.float64]
MIRROR_TOLERANCE = 0.05  # rms of ĝ·w (rad) below which gravity counts as coplanar


@dataclass(frozen=True)
class Handedness:
    determined: bool
    det_K: float  # after the rule
    flipped: bool  # K was replaced by its mirror D·K
    mirror_normal: Array | None  # w (sensor axes) when not determined
    planar: bool = False  # decided by the reduced single-axis fit

    def unobservable(self) -> list[str]:
        if self.determined:
            return []
        if self.planar:
            return ["handedness: gravity did not turn, so the in-plane map and its mirror fit "
                    "equally; det K > 0 assumed (right-handed sensor)"]
        w = ", ".join(f"{c:+.2f}" for c in self.mirror_normal)
        return [f"handedness: gravity stayed in one plane (normal ({w}) in sensor axes), so K "
                "and its mirror (I − 2wwᵀ)K fit equally; det K > 0 assumed (right-handed "
                "sensor) — add a roll re-clamp to decide it"]

    def notes(self) -> list[str]:
        if self.flipped:
            return ["the solver returned the mirror image of K (det K < 0) on data that do not "
                    "fix handedness; replaced by its right-handed twin, which fits equally"]
        return []

    def warnings(self) -> list[str]:
        if self.determined and self.det_K < 0:
            return [f"det K = {self.det_K:.3g} < 0: the raw magnetometer axes are left-handed "
                    "(a swapped wire or axis map, e.g. mx and my exchanged); check the axis "
                    "map — a left-handed result cannot be certified"]
        return []


def mirror_normal(g_unit: Array) -> Array | None:
    """w if all gravity directions lie (within the tolerance) in the plane normal to w."""
    second = g_unit.T @ g_unit / len(g_unit)
    w, V = np.linalg.eigh(second)
    if np.sqrt(max(w[0], 0.0)) >= MIRROR_TOLERANCE:
        return None
    return canonical_sign(V[:, 0])  # largest component positive, ties by a margin


def resolve(K: Array, g_unit: Array) -> tuple[Array, Handedness]:
    """Apply the rule to a full-model K: (K to report, what was decided)."""
    w = mirror_normal(g_unit)
    det = float(np.linalg.det(K))
    if w is None:
        return K, Handedness(True, det, False, None)
    if det < 0:
        K = (np.eye(3) - 2.0 * np.outer(w, w)) @ K
        return K, Handedness(False, -det, True, w)
    return K, Handedness(False, det, False, w)


def planar(K: Array, determined: bool) -> Handedness:
    """What the reduced single-axis fit decided (``reduced.fit_planar`` applies the rule
    itself: a spin fixes the in-plane handedness, a sweep about gravity does not)."""
    return Handedness(determined, float(np.linalg.det(K)), False, None, planar=True)
