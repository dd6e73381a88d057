"""Numerical decisions that do not hang on the sign of a rounding error (issue 19).

A quantity that is exactly zero in exact arithmetic (the residual of noise-free data, the
smallest singular value of exactly dependent columns, a component tie of a symmetric axis)
comes out of floating point as ±(a few ε × its scale), and which sign or which of two tied
entries wins depends on the CPU's SIMD path and the BLAS kernel.  So:

* ranks and null spaces are counted against ``rank_tolerance`` — ``max(rows, cols) · ε ·
  σ_max``, the rule of ``numpy.linalg.matrix_rank`` (Golub & Van Loan): a backward-stable
  factorisation perturbs every singular value by at most a modest multiple of ε·σ_max, so
  below it a singular value cannot be told from zero, far above it it is data;
* square roots of moment matrices are taken as the triangular factor of a QR of the rows
  (``stacked_r``), never from an eigendecomposition of the squared matrix, whose null
  eigenvalues come out at ±ε·λ_max and, rooted, at √ε·σ_max;
* a sign convention for a direction (``canonical_sign``) picks its component by a margin,
  so that components equal in exact arithmetic do not decide by rounding.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

Array = NDArray[np.float64]
EPS = float(np.finfo(float).eps)
# Two components of a unit vector closer than this count as tied for the sign convention:
# eigenvectors and normalised means come out to ~1e-12 at worst, well inside it, while an
# axis the data really tilt by 1e-6 rad differs by far more than rounding can.
TIE_MARGIN = 1e-6


def rank_tolerance(shape: tuple[int, int], s_max: float) -> float:
    """The singular value below which a direction is numerically null (see the module)."""
    return max(shape) * EPS * s_max


QR_ROWS = 500  # rows per LAPACK QR: below OpenBLAS's threading threshold (12 columns), where
# one thread runs it at full speed (600 000 × 12: 0.05 s; 4096-row QRs threaded: 0.4–1 s)


def stacked_r(blocks: Iterable[Array], cols: int) -> Array:
    """The upper-triangular R (≤ cols × cols) with RᵀR = AᵀA for A the blocks stacked,
    from a QR of each piece under the R so far: AᵀA's root without forming it, so a
    direction A maps to zero keeps a singular value at rounding level (ε·‖A‖), not at
    √(ε·‖AᵀA‖)."""
    R = np.zeros((0, cols))
    for block in blocks:
        for start in range(0, len(block), QR_ROWS):
            stacked = np.asfortranarray(np.vstack([R, block[start:start + QR_ROWS]]))
            qr, _, _, info = lapack.dgeqrf(stacked, overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dgeqrf failed (info {info})")
            R = np.triu(qr[:min(len(qr), cols)])
    return R


def null_dimension(s: Array, shape: tuple[int, int]) -> int:
    """How many of the ``min(shape)`` singular values ``s`` (descending; missing ones are
    zero) are numerically zero."""
    n = min(shape)
    if len(s) == 0 or s[0] == 0:
        return n
    return n - int(np.sum(s > rank_tolerance(shape, float(s[0]))))


def dominant_index(v: Array) -> int:
    """The index of v's largest |component|; components within ``TIE_MARGIN`` of it are
    tied and the first of them is taken (argmax alone picks whichever of two equal
    components rounding made larger)."""
    mags = np.abs(np.asarray(v, float))
    top = float(mags.max())
    return int(np.flatnonzero(mags >= top - TIE_MARGIN * top)[0])


def canonical_sign(v: Array) -> Array:
    """±v with its dominant component (``dominant_index``) positive: the same sign on
    every CPU for an axis with two equal components, e.g. (1, 1, 0)/√2."""
    v = np.asarray(v, float)
    return v if v[dominant_index(v)] >= 0 else -v
