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

Array = NDArray[np.float64]
ROBUST_LOSSES = ("soft_l1", "huber", "cauchy", "arctan")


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
    sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return 2.5 * max(sigma, floor)
