"""Residuals of the classical fit and their Jacobian, shared by the solver and the
observability check.

r = [ ‖K(m_k − b)‖ − F ,  ĝ_k·K(m_k − b) − F·sin(dip) ]  (µT), each scaled by √w_k.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bench.calibration.params import unpack

Array = NDArray[np.float64]


class FieldResiduals:
    def __init__(self, g: Array, m: Array, field_uT: float, dip_deg: float,
                 weights: Array | None = None, dot_weight: float = 1.0) -> None:
        self.m = np.asarray(m, float)
        self.g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
        self.field_uT = float(field_uT)
        self.dip_deg = float(dip_deg)
        self.dot_ref = self.field_uT * np.sin(np.radians(dip_deg))
        self.dot_weight = dot_weight
        self.set_weights(weights)

    def set_weights(self, weights: Array | None) -> None:
        n = len(self.m)
        self.sqrt_w = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, float))

    def raw(self, theta: Array) -> tuple[Array, Array]:
        """Unweighted (magnitude, dot) residuals."""
        K, b = unpack(theta)
        B = (self.m - b) @ K.T
        return np.linalg.norm(B, axis=1) - self.field_uT, \
            np.sum(self.g_unit * B, axis=1) - self.dot_ref

    def __call__(self, theta: Array) -> Array:
        mag, dot = self.raw(theta)
        return np.concatenate([mag * self.sqrt_w, self.dot_weight * dot * self.sqrt_w])

    def jacobian(self, theta: Array) -> Array:
        K, b = unpack(theta)
        d = self.m - b
        B = d @ K.T
        u = B / np.linalg.norm(B, axis=1, keepdims=True)
        n = len(d)
        J_mag = np.empty((n, 12))
        J_mag[:, :9] = (u[:, :, None] * d[:, None, :]).reshape(n, 9)
        J_mag[:, 9:] = -u @ K
        J_dot = np.empty((n, 12))
        J_dot[:, :9] = (self.g_unit[:, :, None] * d[:, None, :]).reshape(n, 9)
        J_dot[:, 9:] = -self.g_unit @ K
        J_mag *= self.sqrt_w[:, None]
        J_dot *= (self.dot_weight * self.sqrt_w)[:, None]
        return np.vstack([J_mag, J_dot])
