"""Finding disturbed stretches (a magnet moved near the sensor) in the residuals.

A sample is flagged when any residual channel lies more than ``sigmas`` robust standard
deviations (1.4826 × MAD) from its median; flags are widened by a few samples on each side
because a disturbance rises and falls over a stretch, and its edges hide in the noise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bench.reference.robust import robust_scale

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
SIGMAS = 5.0
DILATE_SAMPLES = 3
MIN_FRACTION = 0.005
MIN_FLAGGED = 3


def robust_z(r: Array, floor: float = 1e-3) -> Array:
    centre = np.median(r)
    sigma = max(robust_scale(r, centre), floor)
    return np.abs(r - centre) / sigma


def flag_disturbed(channels: list[Array], sigmas: float = SIGMAS,
                   dilate: int = DILATE_SAMPLES) -> Mask | None:
    """The disturbed samples, or None when there are too few to call it a disturbance."""
    z = np.max(np.vstack([robust_z(c) for c in channels]), axis=0)
    flagged = z > sigmas
    if flagged.sum() < MIN_FLAGGED or flagged.mean() <= MIN_FRACTION:
        return None
    if dilate:
        kernel = np.ones(2 * dilate + 1)
        flagged = np.convolve(flagged.astype(float), kernel, mode="same") > 0
    return flagged


def axial_residual(m: Array, basis: Array) -> Array:
    """How far the axial reading departs from a linear function of the in-plane readings.

    On a single-axis rotation the axial field is constant, so the axial reading is an
    affine function of the in-plane readings (cross-axis errors); a magnet breaks that.
    """
    local = m @ basis.T
    design = np.column_stack([np.ones(len(m)), local[:, :2]])
    coef, *_ = np.linalg.lstsq(design, local[:, 2], rcond=None)
    r = local[:, 2] - design @ coef
    inliers = robust_z(r) < SIGMAS
    if inliers.sum() > 3:
        coef, *_ = np.linalg.lstsq(design[inliers], local[inliers, 2], rcond=None)
    return local[:, 2] - design @ coef
