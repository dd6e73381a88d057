"""Accuracy against a known truth (simulated data): the honest measures.

A small field-magnitude error proves nothing on single-axis data; azimuth (full attitude)
or heading in the rotation plane (single axis) against the truth does.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bench.calibration.reduced import plane_basis
from bench.reference import survey

Array = NDArray[np.float64]


def rms(x: Array) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def azimuth_error_deg(g: Array, B_true: Array, B_est: Array, min_inc_deg: float = 20.0,
                      max_inc_deg: float = 160.0) -> Array:
    """Per-sample azimuth error, over samples whose inclination leaves azimuth defined."""
    inc = survey.inclination_deg(g)
    keep = (inc >= min_inc_deg) & (inc <= max_inc_deg)
    return survey.angle_diff_deg(survey.azimuth_deg(g[keep], B_est[keep]),
                                 survey.azimuth_deg(g[keep], B_true[keep]))


def plane_heading_deg(B: Array, axis: Array) -> Array:
    """Heading in the plane normal to ``axis``; for the sensor z axis it is the paper's
    eq. 1, atan2(Bx, By)."""
    e1, e2, _ = plane_basis(axis)
    return np.degrees(np.arctan2(B @ e1, B @ e2))


def plane_heading_error_deg(B_true: Array, B_est: Array, axis: Array) -> Array:
    return survey.angle_diff_deg(plane_heading_deg(B_est, axis), plane_heading_deg(B_true, axis))


def without_constant_deg(err_deg: Array) -> Array:
    """Angle errors less their circular mean, wrapped to ±180°: what is left when a
    constant reference (the heading reference of a one-axis fit) is not scored."""
    mean = np.degrees(np.angle(np.mean(np.exp(1j * np.radians(err_deg)))))
    return survey.angle_diff_deg(np.asarray(err_deg, float), mean)


def parameter_errors(K: Array, b: Array, K_true: Array, b_true: Array) -> tuple[float, float]:
    """(largest relative error of K's elements w.r.t. ‖K_true‖ max, largest |b − b_true| µT)."""
    k_err = float(np.max(np.abs(K - K_true)) / np.max(np.abs(K_true)))
    return k_err, float(np.max(np.abs(b - b_true)))
