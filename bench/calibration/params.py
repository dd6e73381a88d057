"""The paper's 12-parameter error model ``B = K(m − b)`` and its parameter vector.

Parameter vector θ = (k1 … k9, k10 … k12): K row-major, then b (µT), as in the paper.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
N_PARAMS = 12
PARAM_NAMES = ("K11", "K12", "K13", "K21", "K22", "K23", "K31", "K32", "K33",
               "bx", "by", "bz")


def pack(K: ArrayLike, b: ArrayLike) -> Array:
    return np.concatenate([np.asarray(K, float).reshape(-1), np.asarray(b, float)])


def unpack(theta: ArrayLike) -> tuple[Array, Array]:
    """(K, b) from θ; works on a population too: (..., 12) → (..., 3, 3), (..., 3)."""
    t = np.asarray(theta, float)
    return t[..., :9].reshape(*t.shape[:-1], 3, 3), t[..., 9:]


def paper_bounds(k_limit: float = 2.0, b_factor: float = 25.0) -> tuple[Array, Array]:
    """Search bounds of the paper's eq. 12: k1..k9 in ±2, k10..k12 in 25·(±2) µT."""
    ub = np.array([k_limit] * 9 + [b_factor * k_limit] * 3)
    return -ub, ub


def apply(K: ArrayLike, b: ArrayLike, m: ArrayLike) -> Array:
    """Calibrated field ``K(m − b)`` for raw readings m (N×3)."""
    return (np.asarray(m, float) - np.asarray(b, float)) @ np.asarray(K, float).T
