"""The search box of the population optimisers in plain coordinates θ = (K, b), derived
from the data (issue 9, item 4).  ``--search data`` now searches conditioned coordinates
(``search.py``) and falls back to this box where the readings determine no ellipsoid;
``auto``'s ISO fallback searches it too.

The paper's box (eq. 12: k1..k9 in ±2, b in ±50 µT) pins b at the bound for any sensor
whose offset exceeds 50 µT — about 10° of azimuth error, silently.  The data say where
the solution is: the closed-form ellipsoid fit's centre is close to b and its semi-axes
r_i = F/σ_i(K) bound K.  The box is

* b: centre ± r_max (the largest semi-axis: an offset error that large would make the
  readings miss the ellipsoid entirely);
* K elements: ± ``K_MARGIN`` × F / r_min (every element of K is at most σ_max(K)),
  centred on 0 so that every rotation and both handednesses stay inside.

The optimisers search the offset relative to the centre (a shifted objective): SO's
practice step ``x + (lb + r(ub − lb))/t`` drifts unless the box is centred on 0.  When
the readings do not determine an ellipsoid (single-axis data) the box falls back to the
readings' mid-range and spread.  Any parameter that ends within ``HIT_FRACTION`` of the
box width from a bound is reported in ``bound_hits``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bench.calibration.ellipsoid import EllipsoidFitError, fit_ellipsoid, semi_axes
from bench.calibration.params import PARAM_NAMES, paper_bounds

Array = NDArray[np.float64]
K_MARGIN = 1.5
HIT_FRACTION = 0.01
BOXES = ("data", "paper")


@dataclass(frozen=True)
class SearchBox:
    lb: Array
    ub: Array
    source: str  # "data" (ellipsoid), "spread" (fallback) or "paper"

    @property
    def centre(self) -> Array:
        return 0.5 * (self.lb + self.ub)

    def hits(self, theta: Array) -> list[str]:
        """Parameters within ``HIT_FRACTION`` of the box width from a bound."""
        margin = HIT_FRACTION * (self.ub - self.lb)
        near = (theta - self.lb <= margin) | (self.ub - theta <= margin)
        return [PARAM_NAMES[i] for i in np.flatnonzero(near)]


def search_box(m: Array, field_uT: float, kind: str = "data") -> SearchBox:
    if kind == "paper":
        lb, ub = paper_bounds()
        return SearchBox(lb, ub, "paper")
    try:
        centre, M = fit_ellipsoid(m)
        # not 1/√eigvalsh(M) behind a strict > 0: semi_axes refuses an eigenvalue that
        # is not resolved from zero (relative to the largest), where 1/√λ is rounding
        semi = semi_axes(M)
        if not (np.all(np.isfinite(centre)) and np.all(np.isfinite(semi))):
            raise EllipsoidFitError("not finite")
        half_b, k_limit, source = float(semi.max()), K_MARGIN * field_uT / float(semi.min()), \
            "data"
    except (EllipsoidFitError, np.linalg.LinAlgError, ValueError):
        lo, hi = m.min(axis=0), m.max(axis=0)
        centre = 0.5 * (lo + hi)
        spread = float(np.max(hi - lo)) or 1.0
        half_b, k_limit, source = 0.5 * spread + field_uT, \
            max(2.0, K_MARGIN * 2.0 * field_uT / spread), "spread"
    half = np.array([k_limit] * 9 + [half_b] * 3)
    mid = np.concatenate([np.zeros(9), centre])
    return SearchBox(mid - half, mid + half, source)


class ShiftedObjective:
    """The objective of θ = δ + shift, for optimisers that search δ in a box centred on 0."""

    def __init__(self, objective, shift: Array) -> None:
        self.objective = objective
        self.shift = np.asarray(shift, float)

    def __call__(self, population: Array) -> Array:
        return self.objective(np.asarray(population, float) + self.shift)
