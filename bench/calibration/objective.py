"""The paper's objective (eq. 4) with its dot-product constraint (eq. 7) as a penalty.

    f(θ) = Σ_k |‖K(m_k − b)‖² − F²|  +  μ · 2F · N · rms_k(ĝ_k·K(m_k − b) − F·sin I)

The first term is eq. 4 exactly (its √((·)²) is an absolute value).  The paper states
eq. 7 (ĝ·B = c, c fixed by the dip) as a constraint without saying how it is enforced; we
add it as a penalty.  The factor 2F puts a dot-product error δ in the same units as the
magnitude term (‖B‖² − F² ≈ 2F·δ‖B‖), N·rms makes it comparable to the sum, and μ (default
1) weighs it.  Squared-then-rooted (rather than L1) lets the penalty be computed from a
12×12 moment matrix, independent of the sample count.

Both terms are evaluated for a whole population at once: ‖K(m − b)‖² is a quadric in m,
so it is one product of the N×10 monomial matrix of m with the population's 10 quadric
coefficients, taken a cache-sized block of samples at a time.

A call runs the compiled kernel (``kernels.py``) where it is built; ``reference`` is the
numpy evaluation it is tested against (equal to rounding: only the sums' order differs).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bench.calibration.chunks import CHUNK, spans
from bench.calibration.kernels import kernels
from bench.calibration.numerics import stacked_r
from bench.calibration.params import unpack

Array = NDArray[np.float64]
_QUADRIC_INDEX = np.array([0, 4, 8, 1, 2, 5])  # A11 A22 A33 A12 A13 A23 of a flattened 3×3


class PaperObjective:
    """Callable objective: ``f(population (P×12)) → (P,)``, vectorised over P and samples."""

    chunk = CHUNK  # samples per block of the magnitude term

    def __init__(self, g: ArrayLike, m: ArrayLike, field_uT: float, dip_deg: float,
                 penalty_weight: float = 1.0, weights: ArrayLike | None = None) -> None:
        m = np.asarray(m, float)
        g = np.asarray(g, float)
        self.m = m
        self.g_unit = g / np.linalg.norm(g, axis=1, keepdims=True)
        self.field_uT = float(field_uT)
        self.dip_deg = float(dip_deg)
        self.dot_ref = self.field_uT * np.sin(np.radians(dip_deg))
        self.penalty_weight = float(penalty_weight)
        self.n = len(m)
        w = np.ones(self.n) if weights is None else np.ascontiguousarray(weights, float)
        self.weights = w
        x, y, z = m.T
        # Monomials of m: the quadric ‖K(m − b)‖² − F² = c·Φ, one row per monomial.
        self._phi_t = np.ascontiguousarray(np.stack(
            [x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, x, y, z, np.ones_like(x)]))
        # Dot-product features ĝ_i m_j (9) and ĝ_i (3): ĝ·K(m − b) = Ψ·(vec K, −K b).
        # E_w[(ψ·d − c)²] = ‖d Rᵀ‖² + (ψ̄·d − c)² with R the triangular factor of
        # √w̃·(Ψ − ψ̄) (w̃ = w/Σw): one small product per population, and centring keeps
        # the cancellation small where the residuals vanish.  R comes from a QR of Ψ's
        # blocks stacked under the R so far (``numerics.stacked_r``), never from an
        # eigendecomposition of the covariance RᵀR: that squares the problem, and its
        # null-space eigenvalues (exactly zero on noise-free data at the truth) come out
        # at ±ε·λ_max, whose roots (√ε·σ_max) times 2F·N put 0.47 on a zero objective
        # (issue 19).  Through R the truth's penalty is ε·‖R‖·‖d‖, and anywhere else the
        # value agrees with the eigendecomposition's to rounding (≤ 1e-10 relative, as
        # ``plain`` does).  Ψ is N×12: it is built a block at a time (``chunks.py``),
        # never whole.  ``_penalty_root`` is 12×k (k ≤ 12), used as ``d @ root``.
        wn = w / w.sum()
        self._psi_mean = np.zeros(12)
        for sl in spans(self.n):
            self._psi_mean += wn[sl] @ self._psi(sl)
        root_w = np.sqrt(wn)
        R = stacked_r(((self._psi(sl) - self._psi_mean) * root_w[sl, None]
                       for sl in spans(self.n)), 12)
        self._penalty_root = np.ascontiguousarray(R.T)
        self._penalty_scale = self.penalty_weight * 2.0 * self.field_uT * w.sum()
        self.evaluations = 0

    def _psi(self, sl: slice) -> Array:
        gu, m = self.g_unit[sl], self.m[sl]
        return np.concatenate([(gu[:, :, None] * m[:, None, :]).reshape(len(m), 9), gu],
                              axis=1)

    def __call__(self, population: ArrayLike) -> Array:
        pop = np.asarray(population, float)
        if pop.ndim == 1:
            pop = pop[None, :]
        kern = kernels()
        if kern is None:
            return self.reference(pop)
        self.evaluations += len(pop)
        f = np.empty(len(pop))
        kern.paper_objective(np.ascontiguousarray(pop), self._phi_t, self.weights,
                             self._penalty_root, self._psi_mean, self.dot_ref,
                             self.field_uT**2, self._penalty_scale,
                             self._workspace(len(pop)).coef, f)
        return f

    def reference(self, population: ArrayLike) -> Array:
        """The objective in numpy: what ``__call__`` computes where no kernel is built,
        and what the kernel is tested against."""
        pop = np.atleast_2d(np.asarray(population, float))
        self.evaluations += len(pop)
        ws = self._workspace(len(pop))
        K = pop[:, :9].reshape(-1, 3, 3)
        Kb = np.matmul(K, pop[:, 9:, None], out=ws.Kb)[:, :, 0]
        f = self._magnitude_term(K, Kb, ws)
        if self.penalty_weight:
            f += self._penalty_term(pop, Kb, ws)
        return f

    def _workspace(self, rows: int) -> _Workspace:
        """The buffers of one population size, kept between calls: at 20 members the
        temporaries of an evaluation cost as much as its arithmetic (issue 20)."""
        spaces = self.__dict__.setdefault("_workspaces", {})
        ws = spaces.get(rows)
        if ws is None:
            ws = spaces[rows] = _Workspace(rows, self._penalty_root.shape[1])
        return ws

    def _magnitude_term(self, K: Array, Kb: Array, ws: _Workspace) -> Array:
        # ‖Km − Kb‖² − F² = mᵀ(KᵀK)m − 2(KᵀKb)·m + ‖Kb‖² − F²
        Kt = K.transpose(0, 2, 1)
        coef = ws.coef
        np.matmul(Kt, K, out=ws.KtK).reshape(-1, 9).take(_QUADRIC_INDEX, axis=1,
                                                         out=ws.quadratic)
        coef[:, :6] = ws.quadratic
        np.multiply(np.matmul(Kt, Kb[:, :, None], out=ws.KtKb)[:, :, 0], -2.0,
                    out=coef[:, 6:9])
        np.add.reduce(np.multiply(Kb, Kb, out=ws.Kb2), axis=1, out=coef[:, 9])
        coef[:, 9] -= self.field_uT**2
        return self.absolute_sum(coef)

    def absolute_sum(self, coef: Array) -> Array:
        """Σ_k w_k |c·Φ_k| for each row c of ``coef`` (P×10 quadric coefficients), a
        cache-sized block of samples at a time (``chunks.py``): the (population × samples)
        product never exists whole."""
        if self.n <= self.chunk:  # one block, the paper's size: no loop around it
            r = self._block(len(coef), self.n)
            np.matmul(coef, self._phi_t, out=r)
            np.abs(r, out=r)
            return r @ self.weights
        total = None
        for sl in spans(self.n, self.chunk):
            r = self._block(len(coef), sl.stop - sl.start)
            np.matmul(coef, self._phi_t[:, sl], out=r)
            np.abs(r, out=r)
            part = r @ self.weights[sl]
            total = part if total is None else total + part
        return total

    def _block(self, rows: int, width: int) -> Array:
        """A contiguous rows × width buffer, kept between calls: a strided one (a view of
        a wider buffer) sends the product down numpy's slow path (1.7× the time)."""
        blocks = self.__dict__.setdefault("_blocks", {})
        block = blocks.get((rows, width))
        if block is None:
            block = blocks[(rows, width)] = np.empty((rows, width))
        return block

    def _penalty_term(self, pop: Array, Kb: Array, ws: _Workspace) -> Array:
        d = ws.d
        d[:, :9] = pop[:, :9]
        np.negative(Kb, out=d[:, 9:])
        spread = np.matmul(d, self._penalty_root, out=ws.spread)
        offset = np.matmul(d, self._psi_mean, out=ws.offset)
        offset -= self.dot_ref
        spread *= spread
        mean_sq = np.add.reduce(spread, axis=1, out=ws.mean_sq)
        offset *= offset
        mean_sq += offset
        np.sqrt(mean_sq, out=mean_sq)
        mean_sq *= self._penalty_scale
        return mean_sq

    def plain(self, population: ArrayLike) -> Array:
        """The same objective computed the direct way, from B = K(m − b) for every sample.

        A reference for tests, and the objective an outside optimiser library is handed
        in the benchmark: it is what a user of such a library would write.
        """
        pop = np.atleast_2d(np.asarray(population, float))
        self.evaluations += len(pop)
        K, b = unpack(pop)
        B = np.tensordot(K, self.m.T, axes=([2], [0]))  # P×3×N
        B -= np.matmul(K, b[:, :, None])
        mag = np.abs(np.sum(B * B, axis=1) - self.field_uT**2) @ self.weights
        dot = np.sum(B * self.g_unit.T, axis=1) - self.dot_ref
        wn = self.weights / self.weights.sum()
        rms = np.sqrt((dot * dot) @ wn)
        return mag + self._penalty_scale * rms


class _Workspace:
    """``PaperObjective``'s buffers for one population size (``_workspace``)."""

    def __init__(self, n: int, root_columns: int) -> None:
        self.Kb, self.KtKb = np.empty((2, n, 3, 1))
        self.Kb2 = np.empty((n, 3))
        self.KtK = np.empty((n, 3, 3))
        self.quadratic = np.empty((n, 6))
        self.coef = np.empty((n, 10))
        self.d = np.empty((n, 12))
        self.spread = np.empty((n, root_columns))
        self.offset, self.mean_sq = np.empty((2, n))
