"""The identifiable sub-model for data that rotate about one axis.

Readings from a single-axis rotation lie on a circle: only the in-plane part of the model
is identified, the 2-D offset and the symmetric 2×2 shape.  We fit those so that the
in-plane field has constant magnitude, and hold the rest (axial offset and scale) at prior
values.  The in-plane rotation of K is not identified either: it is the heading reference
itself, held at the prior's.  For a tool whose azimuth depends only on the in-plane
components (the paper's heading, a horizontal tool on the table) this reaches the noise
floor; the total field cannot be checked on such data.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import linalg
from scipy.optimize import least_squares

from bench.calibration.params import pack

Array = NDArray[np.float64]


def plane_basis(axis: Array) -> Array:
    """Rows (e1, e2, a), right-handed, with a the rotation axis.

    When the axis lies within 10° of a sensor axis the rows are the sensor axes
    themselves: the readings' plane is tilted a little by the sensor's cross-axis errors,
    and the in-plane components must stay the sensor's own for the fit to be exact.
    """
    axis = axis / np.linalg.norm(axis)
    k = int(np.argmax(np.abs(axis)))
    eye = np.eye(3)
    if abs(axis[k]) > np.cos(np.radians(10.0)):
        i, j = (k + 1) % 3, (k + 2) % 3
        if axis[k] < 0:
            i, j = j, i
        return np.vstack([eye[i], eye[j], np.sign(axis[k]) * eye[k]])
    e1 = eye[(k + 1) % 3] - (eye[(k + 1) % 3] @ axis) * axis
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(axis, e1), axis])


def in_plane_radius(g: Array, m: Array, axis: Array, field_uT: float, dip_deg: float,
                    prior_K: Array, prior_b: Array) -> float:
    """Magnitude of the in-plane field: √(F² − B_axial²).

    When the axis is vertical the axial field is the vertical field F·sin(dip); otherwise
    it is read through the prior calibration.
    """
    g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
    g_axial = float(np.mean(g_unit @ axis))
    if abs(g_axial) > 0.95:
        b_axial = field_uT * np.sin(np.radians(dip_deg)) / g_axial
    else:
        b_axial = float(np.mean(((m - prior_b) @ prior_K.T) @ axis))
    return float(np.sqrt(max(field_uT**2 - b_axial**2, (0.05 * field_uT) ** 2)))


def _conic_start(p: Array, radius: float) -> Array:
    """Algebraic ellipse fit → (s11, s12, s22, c1, c2)."""
    x, y = p.T
    D = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    _, _, Vt = np.linalg.svd(D / np.max(np.abs(D), axis=0), full_matrices=False)
    a, b, c, d, e, f = Vt[-1] / np.max(np.abs(D), axis=0)
    A = np.array([[a, b / 2], [b / 2, c]])
    try:
        centre = -0.5 * np.linalg.solve(A, [d, e])
        M = A / (centre @ A @ centre - f)
        if np.all(np.linalg.eigvalsh(M) > 0):
            S = radius * np.real(linalg.sqrtm(M))
            return np.array([S[0, 0], S[0, 1], S[1, 1], *centre])
    except np.linalg.LinAlgError:
        pass
    centre = p.mean(axis=0)
    r0 = float(np.mean(np.linalg.norm(p - centre, axis=1))) or 1.0
    return np.array([radius / r0, 0.0, radius / r0, *centre])


def fit_planar(g: Array, m: Array, axis: Array, field_uT: float, dip_deg: float,
               prior_K: Array | None = None, prior_b: Array | None = None,
               weights: Array | None = None) -> tuple[Array, int, Array]:
    """Fit the in-plane sub-model; returns (θ for the full model, evaluations, residuals).

    ``weights`` (0 … 1 per sample) take disturbed samples out of the fit.
    """
    prior_K = np.eye(3) if prior_K is None else np.asarray(prior_K, float)
    prior_b = np.zeros(3) if prior_b is None else np.asarray(prior_b, float)
    Q = plane_basis(axis)
    p = (m @ Q.T)[:, :2]
    radius = in_plane_radius(g, m, Q[2], field_uT, dip_deg, prior_K, prior_b)

    sqrt_w = np.ones(len(m)) if weights is None else np.sqrt(weights)

    def residual(q: Array) -> Array:
        S = np.array([[q[0], q[1]], [q[1], q[2]]])
        return np.linalg.norm((p - q[3:]) @ S.T, axis=1) - radius

    keep = sqrt_w > 0
    res = least_squares(lambda q: residual(q) * sqrt_w, _conic_start(p[keep], radius),
                        method="lm", x_scale="jac", max_nfev=2000)
    q = res.x
    K_rot = Q @ prior_K @ Q.T
    K_rot[:2, :2] = [[q[0], q[1]], [q[1], q[2]]]
    K_rot[:2, 2] = 0.0
    K_rot[2, :2] = 0.0
    b_rot = Q @ prior_b
    b_rot[:2] = q[3:]
    return pack(Q.T @ K_rot @ Q, Q.T @ b_rot), int(res.nfev), residual(q)
