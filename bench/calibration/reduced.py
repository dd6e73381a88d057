"""The identifiable sub-model for data that rotate about one axis.

On a single-axis rotation the true field turns in the **heading plane** (normal to the
physical axis a, which gravity gives; see ``single_axis.py``) while the raw readings
trace an ellipse in the **raw plane**, the image of the heading plane under K⁻¹.  For any
non-singular K the map from that raw ellipse to a circle in the heading plane is
identified up to a rotation of the plane (the heading reference) — this is what we fit:

    B = Eᵀ·R·S·U·(m − b)  +  κ·a·nᵀ(m − b)

with U (2×3) and n the raw plane's basis and normal, S the symmetric 2×2 that makes the
raw ellipse a circle of the in-plane field's radius, R a 2×2 orthogonal map into the
heading-plane basis E (2×3, with (e1, e2, a) right-handed).  Not identified, and held at
prior values: the rotation in R (the heading reference: chosen to keep K as close to the
identity as the fit allows), the axial scale κ = 1 and the axial offset (set so that the
axial field has its expected value).  The old fit took the axis from the tilted raw
plane and let the axial part leak into the heading (87.5° heading error with the paper's
Table 2 K); this one leaves only the constant heading reference unknown.

Handedness in the plane (det R): with gravity circling the axis (a spin) the data fix it —
the field must turn with gravity, so the angle between the in-plane field and gravity's
in-plane part is constant; on a sweep about gravity itself nothing does, and a right-handed
sensor (det K > 0) is assumed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import linalg
from scipy.optimize import least_squares

from bench.calibration.ellipsoid import SHAPE_RTOL
from bench.calibration.numerics import dominant_index
from bench.calibration.params import pack
from bench.calibration.single_axis import RawPlane, SingleAxis, raw_plane

Array = NDArray[np.float64]
AXIAL_FIELD_LIMIT = 0.95  # |B·a| ≤ this × F when the axial field is inferred
AXIAL_GRAVITY_MIN = 0.2  # below this |ĝ·a| the axial field is not inferred from the dip
# (in-plane points, radius, √weights) → ((s11, s12, s22, c1, c2), evaluations)
EllipseFit = Callable[[Array, float, Array], tuple[Array, int]]


@dataclass
class PlanarFit:
    """The reduced fit expressed as the full model, plus what the caller must report."""

    theta: Array  # 12 parameters of B = K(m − b)
    evaluations: int
    residual: Array  # in-plane magnitude residual per sample (µT)
    off_plane: Array  # raw distance from the raw plane per sample (µT)
    handedness_from_data: bool  # True: the spin fixed det R; False: det K > 0 assumed


def plane_basis(axis: Array) -> Array:
    """Rows (e1, e2, a), right-handed, with a the (normalised) axis.

    When the axis lies within 10° of a sensor axis, e1 and e2 are the other two sensor
    axes projected on the plane, so that a heading in that plane reads like the sensor's
    own (the paper's atan2(Bx, By) for the z axis).
    """
    axis = axis / np.linalg.norm(axis)
    k = dominant_index(axis)  # ties by a margin: the heading reference must not flip by CPU
    eye = np.eye(3)
    if abs(axis[k]) > np.cos(np.radians(10.0)):
        i = (k + 1) % 3 if axis[k] > 0 else (k + 2) % 3
        e1 = eye[i] - (eye[i] @ axis) * axis
    else:
        e1 = eye[(k + 1) % 3] - (eye[(k + 1) % 3] @ axis) * axis
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(axis, e1), axis])


def axial_field(g_unit: Array, axis: Array, field_uT: float, dip_deg: float) -> float:
    """Expected B·a.  On a sweep about gravity it is F·sin(dip)·(ĝ·a), exact.  On a spin it
    is not determined (it depends on the unknown azimuth of the axis); we take the value
    for which the in-plane field contributes nothing on average to ĝ·B = F·sin(dip), and
    0 when the axis is nearly horizontal."""
    g_axial = float(np.mean(g_unit @ axis))
    if abs(g_axial) < AXIAL_GRAVITY_MIN:
        return 0.0
    b_axial = field_uT * np.sin(np.radians(dip_deg)) / g_axial
    limit = AXIAL_FIELD_LIMIT * field_uT
    return float(np.clip(b_axial, -limit, limit))


def _conic_start(p: Array, radius: float) -> Array:
    """Algebraic ellipse fit → (s11, s12, s22, c1, c2)."""
    x, y = p.T
    D = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    norm = np.max(np.abs(D), axis=0)
    _, _, Vt = np.linalg.svd(D / norm, full_matrices=False)
    a, b, c, d, e, f = Vt[-1] / norm
    A = np.array([[a, b / 2], [b / 2, c]])
    try:
        centre = -0.5 * np.linalg.solve(A, [d, e])
        M = A / (centre @ A @ centre - f)
        lam = np.linalg.eigvalsh(M)
        # an ellipse by a margin (ellipsoid.SHAPE_RTOL), not by the sign of a rounding error
        if lam[-1] > 0 and lam[0] > SHAPE_RTOL * lam[-1]:
            S = radius * np.real(linalg.sqrtm(M))
            return np.array([S[0, 0], S[0, 1], S[1, 1], *centre])
    except np.linalg.LinAlgError:
        pass
    centre = p.mean(axis=0)
    r0 = float(np.mean(np.linalg.norm(p - centre, axis=1))) or 1.0
    return np.array([radius / r0, 0.0, radius / r0, *centre])


def _fit_ellipse(p: Array, radius: float, sqrt_w: Array) -> tuple[Array, int]:
    """(s11, s12, s22, c1, c2) with ‖S(p − c)‖ ≈ radius, S symmetric."""
    keep = sqrt_w > 0

    def residual(q: Array) -> Array:
        S = np.array([[q[0], q[1]], [q[1], q[2]]])
        return (np.linalg.norm((p - q[3:]) @ S.T, axis=1) - radius) * sqrt_w

    res = least_squares(residual, _conic_start(p[keep], radius), method="lm",
                        x_scale="jac", max_nfev=2000)
    return res.x, int(res.nfev)


def _orthogonal(M: Array, det_sign: float) -> Array:
    """The 2×2 orthogonal R with det R = det_sign that maximises trace(R·M)."""
    W, _, Vt = np.linalg.svd(M)
    V = Vt.T
    fix = np.diag([1.0, det_sign * np.sign(np.linalg.det(V @ W.T))])
    return V @ fix @ W.T


def _turns_with_gravity(h_e: Array, g_e: Array) -> float:
    """How constant the angle between the in-plane field and gravity's in-plane part is:
    1 when they turn together (the right handedness), near 0 for the mirror."""
    phase = np.arctan2(h_e[:, 1], h_e[:, 0]) - np.arctan2(g_e[:, 1], g_e[:, 0])
    return float(np.abs(np.mean(np.exp(1j * phase))))


def fit_planar(g: Array, m: Array, single: SingleAxis, field_uT: float, dip_deg: float,
               weights: Array | None = None, ellipse: EllipseFit | None = None) -> PlanarFit:
    """Fit the raw ellipse's map onto the heading plane; the result as the full model.

    ``weights`` (0 … 1 per sample) take disturbed samples out of the fit (the raw plane
    is then refitted on the samples kept).  ``ellipse`` solves for the ellipse in the raw
    plane (default: least squares); the population optimisers pass their own search.
    """
    axis = single.axis
    plane: RawPlane = single.plane
    if weights is not None:
        plane = (raw_plane(m, weights) or plane).oriented(axis)
    sqrt_w = np.ones(len(m)) if weights is None else np.sqrt(np.asarray(weights, float))
    g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
    b_axial = axial_field(g_unit, axis, field_uT, dip_deg)
    radius = float(np.sqrt(field_uT**2 - b_axial**2))

    U, n = plane.basis, plane.normal
    p = (m - plane.centre) @ U.T
    q, evaluations = (ellipse or _fit_ellipse)(p, radius, sqrt_w)
    S = np.array([[q[0], q[1]], [q[1], q[2]]])
    if np.linalg.det(S) < 0:  # the fit may land on an improper S; keep S positive definite
        w_, V_ = np.linalg.eigh(S)
        S = V_ @ np.diag(np.abs(w_)) @ V_.T
    E = plane_basis(axis)[:2]
    M = S @ U @ E.T  # trace(Eᵀ R S U) = trace(R · S U Eᵀ): R closest to the identity map
    h_u = (p - q[3:]) @ S.T
    keep = sqrt_w > 0
    if single.gravity_turns:
        g_e = g_unit[keep] @ E.T
        scores = {s: _turns_with_gravity(h_u[keep] @ _orthogonal(M, s).T, g_e)
                  for s in (1.0, -1.0)}
        det_sign = max(scores, key=scores.get)
    else:
        det_sign = 1.0
    R = _orthogonal(M, det_sign)
    K = E.T @ R @ S @ U + np.outer(axis, n)
    b = plane.centre + U.T @ q[3:] - b_axial * n
    residual = np.linalg.norm(h_u, axis=1) - radius
    off_plane = (m - plane.centre) @ n
    return PlanarFit(pack(K, b), evaluations, residual, off_plane, single.gravity_turns)
