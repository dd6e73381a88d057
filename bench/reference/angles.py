"""Angle wrapping, the one copy: a signed difference to [−180, 180), an angle to [0, 360).

Both keep numpy's ``np.mod`` semantics bit for bit (the copies they replaced used it or
Python's ``%``, which rounds the same way for floats).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def wrap180(deg: ArrayLike) -> Array:
    """An angle (or a difference of two) wrapped to [−180, 180): the shortest way round."""
    return np.mod(np.asarray(deg, float) + 180.0, 360.0) - 180.0


def wrap360(deg: ArrayLike) -> Array:
    """An angle wrapped to [0, 360), exactly: ``np.mod(−1e−15, 360)`` is 360.0, so an
    angle of 0 computed a rounding error below it would read 360 on one CPU and 0 on
    another; this reads 0 on both."""
    wrapped = np.mod(np.asarray(deg, float), 360.0)
    return wrapped - 360.0 * (wrapped >= 360.0)


__all__ = ["wrap180", "wrap360"]
