"""Closed-form starting point for the classical fit.

1. Ellipsoid fit (Li & Griffiths 2004): the quadric through the raw readings with the
   constraint 4J − I² > 0 that makes it an ellipsoid; from it the offset b and a
   symmetric K₀ with ‖K₀(m − b)‖ = F.
2. Rotation from the dot-product invariance (Li & Li 2012): the 3×3 M that best gives
   ĝ·M·K₀(m − b) = F·sin(dip) is a linear least-squares problem; its nearest orthogonal
   map R (a rotation, or a reflection when the data clearly ask for one) turns K₀ into
   K = R·K₀ in the accelerometer's frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import linalg

from bench.calibration.chunks import spans
from bench.calibration.handedness import mirror_normal
from bench.calibration.numerics import null_dimension, rank_tolerance, stacked_r

Array = NDArray[np.float64]


class EllipsoidFitError(ValueError):
    """The readings do not determine an ellipsoid (e.g. they lie on a circle)."""


# Li & Griffiths' constraint 4J − I² = vᵀCv (k = 4) on the quadric's quadratic part v.
_K = 4.0
_C = np.zeros((6, 6))
_C[:3, :3] = _K / 2 - 1
np.fill_diagonal(_C[:3, :3], -1.0)
_C[3:, 3:] = -_K * np.eye(3)
# An eigenvalue of the quadric's shape below SHAPE_RTOL × the largest is not resolved from
# zero: its coefficients carry a relative error of about ε·cond(design), and √ε keeps that
# below the margin for designs up to cond 1e8 (centred, scaled sensor data: 1e2–1e4).  It
# is a semi-axis ratio of ε^(-1/4) ≈ 8000, far beyond any sensor (cond K ≤ 10).  Below it
# the quadric is a cylinder or paraboloid that rounding made look closed, and 1/√λ would
# be a "semi-axis" of 10⁵ µT.
SHAPE_RTOL = float(np.sqrt(np.finfo(float).eps))


def fit_ellipsoid(m: Array) -> tuple[Array, Array]:
    """Return (centre b, shape M) with (m − b)ᵀ M (m − b) ≈ 1 for every reading.

    The decisions do not hang on the sign of a rounding error (issue 19):

    * the design matrix D (N × 10 monomials of the centred, scaled readings) enters only
      through its triangular factor R (``stacked_r``), never through DᵀD;
    * degenerate readings (on a plane: a circle; on a line) are those whose D has more
      than one numerically null direction (``null_dimension``: ε·scale relative); the
      quadrics through a circle form a 5-dimensional family, through a line more;
    * exactly one null direction is an exact quadric through every reading (noise-free
      data: a sphere, an ellipsoid); it is taken as it is (Li & Griffiths' constraint
      chooses among candidates, and there is one);
    * otherwise the solution is the generalised eigenvector of Li & Griffiths' problem
      that satisfies their constraint vᵀCv > 0 (as Halíř & Flusser choose it), found as
      the largest eigenvalue of a symmetric matrix: never by the sign of an eigenvalue
      that is zero in exact arithmetic on noise-free data;
    * the quadric is an ellipsoid when its shape matrix is definite by ``SHAPE_RTOL``
      (a cylinder's zero eigenvalue, ±ε by rounding, is not a semi-axis of 10⁵ µT).
    """
    m = np.asarray(m, float)
    origin = m.mean(axis=0) if len(m) else np.zeros(3)
    scale = float(np.max(np.abs(m - origin))) if len(m) else 0.0
    scale = scale or 1.0
    R = stacked_r((_design(m[sl], origin, scale) for sl in spans(len(m))), 10)
    s = np.linalg.svd(R, compute_uv=False)
    nulls = null_dimension(s, (max(len(m), 10), 10))
    if nulls > 1 or R.shape[0] < 10:
        raise EllipsoidFitError("readings are degenerate for an ellipsoid fit")
    Ra, Rb, Rc = R[:4, :4], R[:4, 4:], R[4:, 4:]  # linear part first: its Schur complement
    v1 = _null_vector(Rc) if nulls == 1 else _constrained_vector(Rc)  # is RcᵀRc
    v2 = -linalg.solve_triangular(Ra, Rb @ v1)
    a, b_, c, f, g, h = v1
    A = np.array([[a, h, g], [h, b_, f], [g, f, c]])
    # A definite by the margin, of either sign (v1's sign is arbitrary); then A is
    # invertible and the quadric has a centre
    lam = np.linalg.eigvalsh(A)
    if lam[0] * lam[-1] <= 0 or np.min(np.abs(lam)) <= SHAPE_RTOL * np.max(np.abs(lam)):
        raise EllipsoidFitError("the fitted quadric is not an ellipsoid")
    centre = -np.linalg.solve(A, v2[:3])
    M = A / (centre @ A @ centre - v2[3])
    semi_axes(M)  # raises unless M is positive definite by the same margin
    return origin + centre * scale, M / scale**2


def semi_axes(M: Array) -> Array:
    """The semi-axes 1/√λ of the ellipsoid xᵀMx = 1, ascending eigenvalue order.

    Raises ``EllipsoidFitError`` unless every eigenvalue exceeds ``SHAPE_RTOL`` × the
    largest (a strict ``> 0`` would let a rounding error decide, and 1/√λ blow up)."""
    if not np.all(np.isfinite(M)):
        raise EllipsoidFitError("the fitted quadric is not an ellipsoid")
    lam = np.linalg.eigvalsh(M)
    if not lam[-1] > 0 or lam[0] <= SHAPE_RTOL * lam[-1]:
        raise EllipsoidFitError("the fitted quadric is not an ellipsoid")
    return 1.0 / np.sqrt(lam)


def _design(m: Array, origin: Array, scale: float) -> Array:
    """Rows (2x, 2y, 2z, 1, x², y², z², 2yz, 2xz, 2xy) of the centred, scaled readings."""
    x, y, z = ((m - origin) / scale).T
    return np.column_stack([2 * x, 2 * y, 2 * z, np.ones_like(x), x * x, y * y, z * z,
                            2 * y * z, 2 * x * z, 2 * x * y])


def _null_vector(Rc: Array) -> Array:
    """The quadratic part of the exact quadric: Rc's null direction (right singular
    vector), unit length."""
    return np.linalg.svd(Rc)[2][-1]


def _constrained_vector(Rc: Array) -> Array:
    """The v of RcᵀRc·v = λ·C·v with vᵀCv > 0 (Li & Griffiths; unique because C has one
    positive eigenvalue), unit length.

    With u = Rc·v the problem is Rc⁻ᵀ C Rc⁻¹ u = (1/λ) u, symmetric: 1/λ = vᵀCv / ‖Rc v‖²
    is positive for that v alone, so it is the largest eigenvalue — a choice by the
    constraint, by a margin, not by the sign of an eigenvalue near zero.  (Rc is
    invertible here: its smallest singular value is at least D's, above the rank
    tolerance.)
    """
    T = linalg.solve_triangular(Rc, _C, trans="T")  # Rc⁻ᵀ C
    T = linalg.solve_triangular(Rc, T.T, trans="T").T  # Rc⁻ᵀ C Rc⁻¹ (C symmetric)
    _, U = np.linalg.eigh(0.5 * (T + T.T))
    v = linalg.solve_triangular(Rc, U[:, -1])
    return v / np.linalg.norm(v)


def initial_guess(g: Array, m: Array, field_uT: float, dip_deg: float) -> tuple[Array, Array]:
    """(K, b) from the ellipsoid fit and the dot-product rotation."""
    b, M = fit_ellipsoid(m)
    lam, V = np.linalg.eigh(M)  # M is symmetric positive definite (fit_ellipsoid checked)
    K0 = field_uT * (V * np.sqrt(lam)) @ V.T  # its symmetric square root
    g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
    c = field_uT * np.sin(np.radians(dip_deg))

    # least squares ĝ·M·B0 = c over the 9 entries of M, from the triangular factor of the
    # rows [ĝ⊗B0 | c] built a block at a time: ‖rows·v − c‖ = ‖R·(v, −1)‖ with no normal
    # equations, so a direction gravity leaves undetermined has a singular value at
    # rounding level, below the rank tolerance (ε·scale), and the minimum-norm M drops it
    # (lstsq on the squared normal equations kept or dropped it by rounding).
    def rows(sl: slice) -> Array:
        B0 = (m[sl] - b) @ K0.T
        outer = (g_unit[sl, :, None] * B0[:, None, :]).reshape(-1, 9)
        return np.column_stack([outer, np.full(len(outer), c)])

    R = stacked_r((rows(sl) for sl in spans(len(m))), 10)
    rcond = rank_tolerance((max(len(m), 9), 9), 1.0)
    vec_M, *_ = np.linalg.lstsq(R[:, :9], R[:, 9], rcond=rcond)
    U, _, Vt = np.linalg.svd(vec_M.reshape(3, 3))
    # The nearest rotation and the nearest reflection: where the attitudes fix handedness
    # the data decide between them (a left-handed raw triad — swapped axes — needs the
    # reflection); where they cannot (gravity in one plane) the rotation is taken.
    # See ``handedness.py``.
    proper = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    mirror = U @ np.diag([1.0, 1.0, -np.linalg.det(U @ Vt)]) @ Vt

    def misfit(Q: Array) -> float:  # ‖rows·vec Q − c‖²: a norm, no cancellation
        return float(np.sum((R @ np.append(Q.reshape(9), -1.0)) ** 2))

    decidable = mirror_normal(g_unit) is None
    Q = mirror if decidable and misfit(mirror) < misfit(proper) else proper
    return Q @ K0, b
