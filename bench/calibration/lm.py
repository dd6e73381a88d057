"""Classical baseline: ellipsoid-fit start, then Levenberg–Marquardt on the geometric
residual (‖B‖ − F) together with the dot-product residual.

A robust loss (``soft_l1``, ``huber``, ``cauchy``) down-weights disturbed stretches such
as a magnet moved near the sensor; scipy's 'lm' has no robust loss, so robust fits use
its trust-region reflective solver instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from bench.calibration.ellipsoid import EllipsoidFitError, initial_guess
from bench.calibration.params import pack
from bench.calibration.residuals import FieldResiduals
from bench.reference import robust

Array = NDArray[np.float64]
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")
LARGE_N = 100_000  # samples above which the linear fit runs on normal equations (normal_lm)


@dataclass
class LMFit:
    theta: Array
    success: bool
    evaluations: int
    start: str  # "ellipsoid" or "given"
    message: str


def start_point(g: Array, m: Array, field_uT: float, dip_deg: float) -> tuple[Array, str]:
    """The closed-form start, or identity K and the mean reading as offset if the data
    do not determine an ellipsoid."""
    try:
        K, b = initial_guess(g, m, field_uT, dip_deg)
        if np.all(np.isfinite(K)) and np.all(np.isfinite(b)):
            return pack(K, b), "ellipsoid"
    except (EllipsoidFitError, np.linalg.LinAlgError, ValueError):
        pass
    return pack(np.eye(3), m.mean(axis=0)), "mean"


def fit_lm(residuals: FieldResiduals, theta0: Array, loss: str = "linear",
           f_scale: float = 1.0, start: str = "given") -> LMFit:
    """Levenberg–Marquardt from θ0: scipy's MINPACK up to ``LARGE_N`` samples, above it
    ``normal_lm`` (scipy would hold the 2N × p Jacobian, and copies of it).  Robust losses
    always go to scipy's trust-region solver."""
    if loss == "linear" and len(residuals) > LARGE_N:
        return normal_lm(residuals, theta0, start=start)
    method = "lm" if loss == "linear" else "trf"
    res = least_squares(residuals, theta0, jac=residuals.jacobian, method=method, loss=loss,
                        f_scale=f_scale, x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                        max_nfev=500)
    nfev = int(res.nfev) + int(res.njev or 0)
    return LMFit(res.x, bool(res.success), nfev, start, str(res.message))


def calibrate_lm(g: Array, m: Array, field_uT: float, dip_deg: float, loss: str = "linear",
                 f_scale: float | None = None) -> LMFit:
    """Full 12-parameter classical fit from the closed-form start."""
    theta0, start = start_point(g, m, field_uT, dip_deg)
    residuals = FieldResiduals(g, m, field_uT, dip_deg)
    if loss != "linear" and f_scale is None:
        first = fit_lm(residuals, theta0, start=start)
        f_scale = robust_scale(residuals(first.theta))
        theta0 = first.theta
    return fit_lm(residuals, theta0, loss=loss, f_scale=f_scale or 1.0, start=start)


def robust_scale(r: Array, floor: float = 0.01) -> float:
    """2.5 × the MAD-estimated noise (µT): residuals beyond it count as disturbed."""
    sigma = robust.robust_scale(r)
    return 2.5 * max(sigma, floor)


def normal_lm(residuals: FieldResiduals, theta0: Array, start: str = "given",
              max_iterations: int = 200, tol: float = 1e-12) -> LMFit:
    """Levenberg–Marquardt on the normal equations, accumulated a block of samples at a
    time (``FieldResiduals.normal_equations``): memory O(p²) whatever the sample count.

    Marquardt's damping (JᵀJ + λ·diag JᵀJ) δ = −Jᵀr; λ shrinks after a step that lowers
    rᵀr and grows after one that does not.  Squaring J's condition number costs nothing
    here: the scaled problem's condition is ~10², its square far from double precision.
    Stops when rᵀr falls by less than ``tol`` relatively, or the step is below ``tol`` ×
    ‖θ‖.
    """
    theta = np.asarray(theta0, float).copy()
    A, g, cost = residuals.normal_equations(theta)
    evaluations, lam, message, converged = 1, 1e-3, "iteration limit", False
    for _ in range(max_iterations):
        diag = np.maximum(np.diag(A), 1e-30)
        try:
            step = np.linalg.solve(A + lam * np.diag(diag), -g)
        except np.linalg.LinAlgError:
            lam *= 10.0
            continue
        trial = theta + step
        A_t, g_t, cost_t = residuals.normal_equations(trial)
        evaluations += 1
        if np.isfinite(cost_t) and cost_t <= cost:
            small_gain = cost - cost_t <= tol * max(cost, 1e-300)
            small_step = np.linalg.norm(step) <= tol * (np.linalg.norm(theta) + tol)
            theta, A, g, cost = trial, A_t, g_t, cost_t
            lam = max(lam / 3.0, 1e-12)
            if small_gain or small_step:
                message, converged = "converged", True
                break
        else:
            lam *= 4.0
            if lam > 1e16:
                message, converged = "no further decrease", True
                break
    return LMFit(theta, converged, evaluations, start, message)
