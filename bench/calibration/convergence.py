"""Converged, or it says so (issue 20, item 2): an optimiser's result against the classical
optimum on the same data and model.

Two comparisons, both with the classical fit of the same model (``auto``'s: least squares
on the samples free of disturbance):

1. **Residuals against the noise** — the extra-sum-of-squares F-ratio of the least-squares
   residuals (magnitude and dot product, ``residuals.py``, for the full model; the in-plane
   magnitude for the planar sub-model) on the samples free of disturbance:

       F = ((RSS − RSS₀) / p) / (RSS₀ / (n − p)),

   p the model's parameters, n the residuals.  Inside the classical fit's joint
   confidence region at ``LEVEL`` (Beale's, F ≤ F_{p, n−p}(LEVEL)) the result fits as well
   as the noise allows.  A converged least-absolute search (eq. 4) sits near F ≈ 0.6 (the
   median's efficiency, π/2 − 1) against a 99 % limit of 2.2 (full model, 1200 samples)
   or 3.0 (planar).
2. **Its own objective** — the paper's objective (the one the search minimised, on every
   sample it was given) at the result against its value at the classical fit.  On data
   with disturbance or heavy tails the least-absolute optimum and the least-squares one
   differ by more than the noise, and a search that found its optimum fails (1) for the
   objective's sake, not its own; it is then no worse than the classical fit on that
   objective.

Not converged, and warned, when it fails both.  The classical solution only judges: the
optimiser never sees it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from bench.calibration.chunks import spans
from bench.calibration.params import unpack
from bench.calibration.reduced import axial_field, plane_basis
from bench.calibration.residuals import FieldResiduals

Array = NDArray[np.float64]
LEVEL = 0.99
FULL_PARAMS, PLANAR_PARAMS = 12, 5
NOT_CONVERGED = "the solution does not fit the data as well as the classical optimum"


@dataclass(frozen=True)
class Convergence:
    f_ratio: float
    limit: float  # F_{p, n−p}(LEVEL)
    params: int
    residuals: int
    objective: float = np.nan  # the paper's objective at the result
    objective_ref: float = np.nan  # … and at the classical fit

    @property
    def fits(self) -> bool:
        """Test 1: the residuals are within the noise of the classical fit's."""
        return bool(self.f_ratio <= self.limit)

    @property
    def converged(self) -> bool:
        return self.fits or bool(self.objective <= self.objective_ref)

    def message(self) -> str:
        return (f"{NOT_CONVERGED} on the same data and model (F-ratio of the residual sums "
                f"{self.f_ratio:.3g} > {self.limit:.3g}, the {100 * LEVEL:g} % limit of "
                f"F({self.params}, {self.residuals - self.params})), and its own objective "
                f"is worse there ({self.objective:.6g} against {self.objective_ref:.6g}): "
                "the search has not converged")


def f_test(rss: float, rss_ref: float, residuals: int, params: int) -> Convergence:
    """The F-ratio of ``rss`` against the reference ``rss_ref`` and its ``LEVEL`` limit."""
    dof = max(residuals - params, 1)
    sigma_sq = max(rss_ref / dof, np.finfo(float).tiny)
    f_ratio = (rss - rss_ref) / params / sigma_sq
    limit = float(stats.f.ppf(LEVEL, params, dof))
    return Convergence(float(f_ratio), limit, params, residuals)


def in_plane(g: Array, m: Array, theta: Array, axis: Array, field_uT: float,
             dip_deg: float) -> tuple[Array, float]:
    """(‖E·K(m − b)‖ per sample, H): the in-plane field's magnitude under θ and the value
    the planar sub-model fits it to (E the heading plane's basis, H as in
    ``reduced.fit_planar``)."""
    g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
    radius = np.sqrt(field_uT**2 - axial_field(g_unit, axis, field_uT, dip_deg) ** 2)
    K, b = unpack(theta)
    h = (m - b) @ (plane_basis(axis)[:2] @ K).T
    return np.linalg.norm(h, axis=1), float(radius)


def check(g: Array, m: Array, theta: Array, reference: Array, model: str,
          axis: Array | None, field_uT: float, dip_deg: float,
          clean: NDArray[np.bool_] | None = None) -> Convergence:
    """``theta`` against the classical ``reference``: test 1 on the samples ``clean``
    (default all), test 2 on all."""
    clean = np.ones(len(m), bool) if clean is None else clean
    if model == "planar":
        if axis is None:
            raise ValueError("the planar model needs its rotation axis")
        (h, radius), (h_ref, _) = (in_plane(g, m, t, axis, field_uT, dip_deg)
                                   for t in (theta, reference))
        r, r_ref = h[clean] - radius, h_ref[clean] - radius
        verdict = f_test(float(r @ r), float(r_ref @ r_ref), int(clean.sum()), PLANAR_PARAMS)
        objective = float(np.abs(h * h - radius**2).sum())
        objective_ref = float(np.abs(h_ref * h_ref - radius**2).sum())
    else:
        residuals = FieldResiduals(g, m, field_uT, dip_deg, weights=clean.astype(float))
        verdict = f_test(residuals.sum_of_squares(theta), residuals.sum_of_squares(reference),
                         2 * int(clean.sum()), FULL_PARAMS)
        objective, objective_ref = (paper_objective(residuals, t) for t in (theta, reference))
    return replace(verdict, objective=float(objective), objective_ref=float(objective_ref))


def paper_objective(residuals: FieldResiduals, theta: Array) -> float:
    """``PaperObjective``'s value at θ on every sample (the weights of ``residuals`` are not
    used), from B = K(m − b) a block of samples at a time: Σ |‖B‖² − F²| +
    2F·N·rms(ĝ·B − F sin I)."""
    magnitude = dot_sq = 0.0
    for sl in spans(len(residuals)):
        B = residuals.field(theta, sl)
        magnitude += float(np.abs(np.einsum("ij,ij->i", B, B) - residuals.field_uT**2).sum())
        dot = np.einsum("ij,ij->i", residuals.g_unit[sl], B) - residuals.dot_ref
        dot_sq += float(dot @ dot)
    n = len(residuals)
    return magnitude + 2.0 * residuals.field_uT * n * float(np.sqrt(dot_sq / n))
