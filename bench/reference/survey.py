"""MWD survey quantities from gravity and magnetic field vectors in sensor axes.

Conventions (see ``docs/conventions.md``):

* Sensor (body) axes are right-handed; z lies along the tool and points down-hole,
  x is the tool's reference (scribe line) axis, y completes the triad.
* ``G`` is the gravity vector in sensor axes (m/s²): a vertical tool pointing down reads
  ``G = (0, 0, +9.81)``.  ``B`` is the magnetic field in sensor axes (µT).
* Angles are returned in degrees.  Azimuth is measured clockwise from magnetic north in
  [0, 360); toolfaces clockwise looking down-hole in [0, 360).

Every function is vectorised: inputs are ``(..., 3)`` arrays, outputs drop the last axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bench.reference.angles import wrap180, wrap360

if TYPE_CHECKING:
    from bench.reference.samples import SampleSet

Array = NDArray[np.float64]


def _vec(v: ArrayLike) -> Array:
    a = np.asarray(v, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"expected vectors with 3 components, got shape {a.shape}")
    return a


def total(v: ArrayLike) -> Array:
    """Magnitude of each vector: total gravity Gt or total field Bt."""
    return np.linalg.norm(_vec(v), axis=-1)


def inclination_deg(G: ArrayLike) -> Array:
    """Angle between the tool axis (z) and vertical: 0° pointing down, 90° horizontal."""
    G = _vec(G)
    return np.degrees(np.arctan2(np.hypot(G[..., 0], G[..., 1]), G[..., 2]))


def azimuth_deg(G: ArrayLike, B: ArrayLike) -> Array:
    """Magnetic azimuth of the tool axis, the toolface-independent MWD formula.

    ``atan2(Gt·(Gx·By − Gy·Bx), Bz·(Gx² + Gy²) − Gz·(Gx·Bx + Gy·By))`` (ISCWSA eBook §22.1).
    Undefined (noisy) for a vertical tool.
    """
    G, B = _vec(G), _vec(B)
    gx, gy, gz = G[..., 0], G[..., 1], G[..., 2]
    bx, by, bz = B[..., 0], B[..., 1], B[..., 2]
    gt = np.linalg.norm(G, axis=-1)
    num = gt * (gx * by - gy * bx)
    den = bz * (gx**2 + gy**2) - gz * (gx * bx + gy * by)
    return wrap360(np.degrees(np.arctan2(num, den)))


def dip_deg(G: ArrayLike, B: ArrayLike) -> Array:
    """Magnetic dip: angle of the field below the horizontal, ``asin(G·B / (Gt·Bt))``."""
    G, B = _vec(G), _vec(B)
    cos = np.sum(G * B, axis=-1) / (np.linalg.norm(G, axis=-1) * np.linalg.norm(B, axis=-1))
    return np.degrees(np.arcsin(np.clip(cos, -1.0, 1.0)))


def gravity_toolface_deg(G: ArrayLike) -> Array:
    """Angle from the high side to the x axis, clockwise looking down-hole.

    0° when x points to the high side.  With ``G`` the gravity vector (down) this is
    ``atan2(Gy, −Gx)``; the often-quoted ``atan2(−Gy, Gx)`` is the same angle for
    accelerometers that report specific force (up) instead.
    """
    G = _vec(G)
    return wrap360(np.degrees(np.arctan2(G[..., 1], -G[..., 0])))


def magnetic_toolface_deg(B: ArrayLike) -> Array:
    """Angle from magnetic north (projected on the tool's cross-section) to the x axis,
    clockwise looking down-hole: ``atan2(−By, Bx)``.  Used below about 5° inclination."""
    B = _vec(B)
    return wrap360(np.degrees(np.arctan2(-B[..., 1], B[..., 0])))


def paper_heading_deg(B: ArrayLike) -> Array:
    """The seed paper's heading (eq. 1), ``ψ = atan(Bx/By)``, taken over four quadrants.

    Meaningful when x and y are horizontal (a vertical tool, or the paper's sweep about
    the sensor z axis).  In our axes it equals the magnetic toolface plus 90°, so its
    errors are the same as the toolface's.
    """
    B = _vec(B)
    return wrap360(np.degrees(np.arctan2(B[..., 0], B[..., 1])))


def angle_diff_deg(a: ArrayLike, b: ArrayLike) -> Array:
    """Signed difference a − b wrapped to [−180, 180)."""
    return wrap180(np.asarray(a, float) - np.asarray(b, float))


def heading_vs_encoder_deg(revolutions: Sequence[SampleSet], K: ArrayLike,
                           b: ArrayLike) -> list[Array]:
    """Per-sample heading error of a calibration against the table's encoder, one array per
    revolution (the turns about the sensor's z axis of an azimuth sweep).

    On such a turn the calibrated heading (paper eq. 1) equals ± the outer angle plus a
    constant (the mounting, and the horizontal field's direction during that turn); the
    constant per turn and the sign are fitted, what remains is the calibration's heading
    error, measured against the encoder, not against the model.  Here, in the core, so
    that a procedure and a report compute the same number.
    """
    K, b = np.asarray(K, float), np.asarray(b, float)
    best: list[Array] = []
    best_rms = np.inf
    for sign in (1.0, -1.0):
        errors = []
        for rev in revolutions:
            heading = paper_heading_deg((np.asarray(rev.m, float) - b) @ K.T)
            diff = np.radians(heading - sign * np.asarray(rev.outer_deg, float))
            offset = np.angle(np.mean(np.exp(1j * diff)))
            errors.append(np.degrees(np.angle(np.exp(1j * (diff - offset)))))
        rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
        if rms < best_rms:
            best, best_rms = errors, rms
    return best


def heading_vs_encoder_rms(revolutions: Sequence[SampleSet], K: ArrayLike,
                           b: ArrayLike) -> float:
    """RMS of ``heading_vs_encoder_deg`` over all revolutions (deg)."""
    errors = heading_vs_encoder_deg(revolutions, K, b)
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
