"""Residuals of the classical fit and their Jacobian, shared by the solver and the
observability check.

r = [ ‖K(m_k − b)‖ − F ,  ĝ_k·K(m_k − b) − F·sin(dip) ]  (µT), each scaled by √w_k.

Besides the whole vector and Jacobian (for scipy's solvers), the residuals come a block of
samples at a time (``chunks.py``) as the small matrices a solver or the observability
check needs — JᵀJ, Jᵀr, rᵀr, and the triangular factor R of J — so that 600 000 samples
never build the 2N × 12 Jacobian (115 MB, and scipy copies it).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from bench.calibration.chunks import spans
from bench.calibration.numerics import stacked_r
from bench.calibration.params import unpack

Array = NDArray[np.float64]


class FieldResiduals:
    n_params = 12

    def __init__(self, g: Array, m: Array, field_uT: float, dip_deg: float,
                 weights: Array | None = None, dot_weight: float = 1.0) -> None:
        self.m = np.asarray(m, float)
        self.g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
        self.field_uT = float(field_uT)
        self.dip_deg = float(dip_deg)
        self.dot_ref = self.field_uT * np.sin(np.radians(dip_deg))
        self.dot_weight = dot_weight
        self.set_weights(weights)

    def __len__(self) -> int:
        return len(self.m)

    def set_weights(self, weights: Array | None) -> None:
        n = len(self.m)
        self.sqrt_w = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, float))

    def field(self, theta: Array, sl: slice = slice(None)) -> Array:
        """The calibrated field B = K(m − b) of the samples in ``sl``."""
        K, b = unpack(theta[:12])
        return (self.m[sl] - b) @ K.T

    def raw(self, theta: Array) -> tuple[Array, Array]:
        """Unweighted (magnitude, dot) residuals."""
        B = self.field(theta)
        return np.linalg.norm(B, axis=1) - self.field_uT, \
            np.sum(self.g_unit * B, axis=1) - self.dot_ref

    def __call__(self, theta: Array) -> Array:
        mag, dot = self.raw(theta)
        return np.concatenate([mag * self.sqrt_w, self.dot_weight * dot * self.sqrt_w])

    def jacobian(self, theta: Array) -> Array:
        J_mag, J_dot = self._jacobian_rows(theta, slice(None))
        return np.vstack([J_mag, J_dot])

    def _jacobian_rows(self, theta: Array, sl: slice) -> tuple[Array, Array]:
        """Weighted Jacobian rows of the magnitude and dot residuals of ``sl``."""
        K, b = unpack(theta)
        d = self.m[sl] - b
        B = d @ K.T
        u = B / np.linalg.norm(B, axis=1, keepdims=True)
        g_unit = self.g_unit[sl]
        n = len(d)
        J_mag = np.empty((n, 12))
        J_mag[:, :9] = (u[:, :, None] * d[:, None, :]).reshape(n, 9)
        J_mag[:, 9:] = -u @ K
        J_dot = np.empty((n, 12))
        J_dot[:, :9] = (g_unit[:, :, None] * d[:, None, :]).reshape(n, 9)
        J_dot[:, 9:] = -g_unit @ K
        J_mag *= self.sqrt_w[sl, None]
        J_dot *= (self.dot_weight * self.sqrt_w[sl])[:, None]
        return J_mag, J_dot

    def block(self, theta: Array, sl: slice) -> tuple[Array, Array]:
        """Weighted residuals (magnitude rows, then dot rows) and their Jacobian for the
        samples in ``sl``."""
        B = self.field(theta, sl)
        w = self.sqrt_w[sl]
        mag = (np.linalg.norm(B, axis=1) - self.field_uT) * w
        dot = (np.sum(self.g_unit[sl] * B, axis=1) - self.dot_ref) * w * self.dot_weight
        J_mag, J_dot = self._jacobian_rows(theta, sl)
        return np.concatenate([mag, dot]), np.vstack([J_mag, J_dot])

    def normal_equations(self, theta: Array) -> tuple[Array, Array, float]:
        """(JᵀJ, Jᵀr, rᵀr) summed over blocks of samples."""
        p = self.n_params
        JtJ, Jtr, rr = np.zeros((p, p)), np.zeros(p), 0.0
        for sl in spans(len(self)):
            r, J = self.block(theta, sl)
            JtJ += J.T @ J
            Jtr += J.T @ r
            rr += float(r @ r)
        return JtJ, Jtr, rr

    def sum_of_squares(self, theta: Array) -> float:
        rr = 0.0
        for sl in spans(len(self)):
            B = self.field(theta, sl)
            w = self.sqrt_w[sl]
            mag = (np.linalg.norm(B, axis=1) - self.field_uT) * w
            dot = (np.sum(self.g_unit[sl] * B, axis=1) - self.dot_ref) * w * self.dot_weight
            rr += float(mag @ mag + dot @ dot)
        return rr

    def triangular(self, theta: Array) -> tuple[Array, float]:
        """(R, rᵀr): R the upper-triangular factor of J (J = QR), from a QR of each block
        stacked under the R so far — J's singular values to full precision, in O(p²)
        memory."""
        rr = 0.0

        def rows() -> Iterator[Array]:
            nonlocal rr
            for sl in spans(len(self)):
                r, J = self.block(theta, sl)
                rr += float(r @ r)
                yield J

        return stacked_r(rows(), self.n_params), rr
