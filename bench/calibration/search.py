"""Where the population optimisers search: their coordinates and box (issue 20, item 3).

Two searches (``calibrate(search=…)``, ``magbench calibrate --search``):

* ``paper`` — the paper as printed: eq. 12's box (k1..k9 in ±2, b in ±50 µT) in the plain
  coordinates θ = (K, b), and ISO's vertical crossover as eq. 17 prints it;
* ``data`` (the default) — coordinates conditioned by the data, below.

Why SO and ISO stopped 2–9 × above the noise floor where PSO reached it (measured on the
coupled sensors of ``sim_drivers/coupled.py``):

1. Their update rules are centre-biased.  SO's practice ``x + (1 − 2r)/t·x`` scales x
   about the origin, its expert step with I = 2, ``x(1 − 2r) + rE``, pulls towards it, and
   ISO's exploration ``E + V·I·E_prey`` moves along the best member's position vector.
   Such steps resolve an optimum finely only where it lies near the origin of the
   coordinates; elsewhere their resolution is the box over t (1/600 of it at the end),
   10–100 × coarser than the noise allows.  PSO's update is invariant to a shift.
2. In θ = (K, b) the optimum is a rotation times a stretch: the set that fits the
   magnitude is a curved valley (the rotations of K) in 9 dimensions, along which only
   the dot-product penalty (eq. 7) guides, and moves along the axes crawl through it.
   Whitening alone (the ellipsoid fit's scale and centre, linear coordinates) left SO 3–14 ×
   and ISO 2–5 × above the floor.

Polar coordinates (SO, ISO): ``K = R(ω)(I + S)W``, ``b = c + W⁻¹β``, with c and
``W = F·M^½`` the ellipsoid fit's centre and scale (``ellipsoid.py``: the closed-form fit
only, not its dot-product rotation nor the classical solution).  ω is a rotation vector
on the cube [−1, 1]³ stretched radially onto the ball of radius π (every proper
rotation); S (symmetric, 6) and β (3) are what the ellipsoid fit leaves, near 0 on any
data it fits, which is where centre-biased steps work.  Their box is ``MISFIT_MARGIN`` ×
the misfit bound: with r the magnitude residuals at the ellipsoid fit, the least-squares
optimum has no larger ones, so (linearised) ‖Jδ‖ ≤ 2‖r‖ and |δ_j| ≤ 2‖r‖·√[(JᵀJ)⁻¹]_jj.
On clean data that is about ±0.05 in S and ±2 µT in β; disturbed or poorly covering data
widen it, up to ±1 and ±F.  Only proper rotations are reached: a left-handed raw triad
(swapped axes) is not, and the convergence test (``convergence.py``) says so.

Whitened coordinates (PSO): ``K = A·W``, ``b = c + W⁻¹β``, A in ±``K_MARGIN``, β in ±F.
PSO gains nothing from the centring, and in the polar box (the rotation 20–80 × stiffer
in box units than the narrowed stretch and offset) its swarm stalled at a bound for 1–2 of
30 sensors; in the whitened box it reached the floor for all 30.

The planar sub-model (one-axis data, ``reduced.py``) is searched the same way in two
dimensions: its ellipse ``‖S(p − c)‖ = H`` in the raw plane, S symmetric (3) and c (2).
``paper``: S in ±2 and the offset's in-plane part in ±50 µT; ``data``: whitened by the
algebraic conic fit, PSO in ±``K_MARGIN`` and ±H, SO and ISO centred on it in the misfit
box.  There is no rotation: the heading reference is not identified.

Where the readings determine no ellipsoid, the full model falls back to the plain
coordinates and the box of ``bounds.py``.  Bound hits are reported in the search's own
coordinates (the rotation's never: its box holds every rotation).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import linalg

from bench.calibration.bounds import HIT_FRACTION, K_MARGIN, ShiftedObjective, search_box
from bench.calibration.chunks import CHUNK, spans
from bench.calibration.ellipsoid import EllipsoidFitError, fit_ellipsoid
from bench.calibration.kernels import kernels
from bench.calibration.objective import _QUADRIC_INDEX, PaperObjective
from bench.calibration.optimizers import ISOOptions
from bench.calibration.params import PARAM_NAMES, paper_bounds

Array = NDArray[np.float64]
try:  # np.einsum's C core without its Python-level dispatch (1-2 µs a call, 5 a call here)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - numpy < 2 or a layout that moved it
    _einsum = np.einsum
SEARCHES = ("data", "paper")
MISFIT_MARGIN = 10.0
STRETCH_CAP, STRETCH_FLOOR = 1.0, 1e-3  # limits of the polar box's S half-width
OFFSET_FLOOR = 1e-3  # × F: the least half-width of the polar box's β
PLANAR_SCALE_LIMIT = 2.0  # the paper's bound (eq. 12) applied to the planar S
PLANAR_OFFSET_LIMIT_UT = 50.0
CENTRE_BIASED = ("so", "iso")  # the methods searched in centred (polar) coordinates
# ISO's options per search.  The paper gives no crossover probabilities; in the polar
# coordinates the vertical crossover (a blend of two normalised dimensions, which there
# sit near the box centre) helps the last digits: ISO not converged (``convergence.py``)
# on 13 of 30 sensors' stations with p_vertical 0.5, 5 with 0.8, 6 with 1.0.
ISO_OPTIONS = {"data": ISOOptions(p_vertical=0.8), "paper": ISOOptions(vertical="paper")}
_SYM3 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
_SYM2 = ((0, 0), (0, 1), (1, 1))


@dataclass(frozen=True)
class SearchSpace:
    """A box ``lb ≤ z ≤ ub`` and the map from z to the model's parameters.

    ``objective(Z)`` is the paper's objective of ``to_model(Z)`` for a population Z
    (P×D); ``to_model`` returns θ (12) for the full model, the ellipse (s11, s12, s22, c1,
    c2) for the planar one.  ``names`` label the coordinates whose bounds are reported.
    """

    objective: Callable[[Array], Array]
    lb: Array
    ub: Array
    to_model: Callable[[Array], Array]
    names: tuple[str | None, ...]
    kind: str  # "paper", "spread", "whitened", "polar"

    def hits(self, z: Array) -> list[str]:
        """Coordinates within ``HIT_FRACTION`` of the box width from a bound."""
        margin = HIT_FRACTION * (self.ub - self.lb)
        near = (z - self.lb <= margin) | (self.ub - z <= margin)
        return [self.names[i] for i in np.flatnonzero(near) if self.names[i] is not None]


# --- the full model -------------------------------------------------------------------

def full_space(g: Array, m: Array, field_uT: float, dip_deg: float, method: str,
               search: str = "data") -> SearchSpace:
    """The search of ``method`` for the 12-parameter model."""
    if search == "paper":
        lb, ub = paper_bounds()
        objective = PaperObjective(g, m, field_uT, dip_deg)
        return SearchSpace(objective, lb, ub, _identity, PARAM_NAMES, "paper")
    try:
        centre, M = fit_ellipsoid(m)
        W = field_uT * np.real(linalg.sqrtm(M))
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(centre))):
            raise EllipsoidFitError("not finite")
    except (EllipsoidFitError, np.linalg.LinAlgError, ValueError):
        return _spread(g, m, field_uT, dip_deg)
    white = (m - centre) @ W.T
    objective = PaperObjective(g, white, field_uT, dip_deg)
    W_inv = np.linalg.inv(W)
    if method in CENTRE_BIASED:
        return _polar(objective, white, centre, W, W_inv, field_uT)
    return _whitened(objective, centre, W, W_inv, field_uT)


def _identity(z: Array) -> Array:
    return np.array(z, float)


def _spread(g: Array, m: Array, field_uT: float, dip_deg: float) -> SearchSpace:
    box = search_box(m, field_uT)
    objective = ShiftedObjective(PaperObjective(g, m, field_uT, dip_deg), box.centre)
    return SearchSpace(objective, box.lb - box.centre, box.ub - box.centre,
                       lambda z: np.asarray(z, float) + box.centre, PARAM_NAMES, box.source)


def _from_white(A: Array, beta: Array, centre: Array, W: Array, W_inv: Array) -> Array:
    """θ (…×12) of K = A·W, b = c + W⁻¹β for A (…×3×3) and β (…×3)."""
    K = A @ W
    b = centre + beta @ W_inv.T
    return np.concatenate([K.reshape(*K.shape[:-2], 9), b], axis=-1)


def _whitened(objective: PaperObjective, centre: Array, W: Array, W_inv: Array,
              field_uT: float) -> SearchSpace:
    half = np.array([K_MARGIN] * 9 + [field_uT] * 3)

    def to_model(z: Array) -> Array:
        z = np.asarray(z, float)
        return _from_white(z[..., :9].reshape(*z.shape[:-1], 3, 3), z[..., 9:], centre, W,
                           W_inv)

    names = tuple(f"A{i + 1}{j + 1}" for i in range(3) for j in range(3)) + (
        "βx", "βy", "βz")
    return SearchSpace(objective, -half, half, to_model, names, "whitened")


class PolarObjective:
    """The paper's objective on polar coordinates z = (ω, S, β), a population at once.

    With A = R(ω)(I + S) on the whitened readings, ‖A(m' − β)‖² = (m' − β)ᵀP²(m' − β)
    for P = I + S: the magnitude term needs no rotation, and its ten quadric coefficients
    are a fixed linear map of (P², P²β, βᵀP²β, 1), then summed over the samples by
    ``PaperObjective.absolute_sum``.  The penalty takes vec A and Aβ against
    ``PaperObjective``'s moment matrices.  Equal to
    ``PaperObjective`` of ``to_model(z)`` on the raw readings (a test checks it).  A call
    runs the compiled kernel where it is built (``kernels.py``), ``reference`` in numpy.
    """

    def __init__(self, objective: PaperObjective) -> None:
        o = objective
        self.objective = o
        mapping = np.zeros((14, 10))  # (vec P², P²β, βᵀP²β, 1) → quadric coefficients
        mapping[_QUADRIC_INDEX, np.arange(6)] = 1.0
        mapping[9:12, 6:9] = -2.0 * np.eye(3)
        mapping[12, 9], mapping[13, 9] = 1.0, -o.field_uT**2
        self._mapping = mapping
        penalty = np.hstack([o._penalty_root, o._psi_mean[:, None]])
        penalty[9:] *= -1.0  # d = (vec A, −Aβ): the sign folded into the matrix
        self._penalty = penalty
        self._penalty_offset = np.zeros(penalty.shape[1])
        self._penalty_offset[-1] = o.dot_ref
        self._penalty_scale = o._penalty_scale if o.penalty_weight else 0.0
        self._workspaces: dict[int, _PolarWorkspace] = {}
        self.evaluations = 0

    def __call__(self, population: Array) -> Array:
        z = np.asarray(population, float)
        if z.ndim == 1:
            z = z[None, :]
        kern = kernels()
        if kern is None:
            return self.reference(z)
        n = len(z)
        self.evaluations += n
        ws = self._workspace(n)
        o, total = self.objective, np.empty(n)
        kern.polar_objective(np.ascontiguousarray(z), o._phi_t, o.weights, self._penalty,
                             o.dot_ref, o.field_uT**2, self._penalty_scale, ws.coef, ws.rms,
                             total)
        return total

    def _workspace(self, n: int) -> _PolarWorkspace:
        ws = self._workspaces.get(n)
        if ws is None:
            ws = self._workspaces[n] = _PolarWorkspace(n)
            ws.e_offset[:] = self._penalty_offset
        return ws

    def reference(self, population: Array) -> Array:
        """The numpy evaluation: ``__call__`` where no kernel is built, and what the
        kernel is tested against."""
        z = np.atleast_2d(np.asarray(population, float))
        n = len(z)
        self.evaluations += n
        ws = self._workspace(n)
        A, P = polar_parts(z, ws)
        beta = z[:, 9:]
        # Every step writes into ``ws``: at 20 members an evaluation is a few dozen calls
        # on tiny arrays, whose temporaries cost as much as their arithmetic (issue 20).
        np.matmul(P, P, out=ws.P2)
        _einsum("pij,pj->pi", ws.P2, beta, out=ws.P2b)
        _einsum("pi,pi->p", beta, ws.P2b, out=ws.bP2b)
        np.matmul(ws.features, self._mapping, out=ws.coef)
        total = self.objective.absolute_sum(ws.coef)
        if self._penalty_scale:
            _einsum("pij,pj->pi", A, beta, out=ws.Ab)
            e = np.matmul(ws.d, self._penalty, out=ws.e)
            e -= ws.e_offset
            rms = _einsum("pi,pi->p", e, e, out=ws.rms)
            np.sqrt(rms, out=rms)
            np.multiply(self._penalty_scale, rms, out=rms)
            total += rms
        return total


class _PolarWorkspace:
    """The buffers of one population size: ``polar_parts``' intermediates, the quadric
    features (vec P², P²β, βᵀP²β, 1) and the penalty's d = (vec A, Aβ), whose views the
    steps write into.

    A ufunc that broadcasts a column (one number a member) over 20 rows costs about
    3 × one between arrays of one shape, so per-member numbers are spread to the row's
    width with one ``take`` (``spread3``, ``spread9``: flat indices) first."""

    def __init__(self, n: int) -> None:
        self.theta, self.rms = np.empty((2, n))
        self.trig = np.empty((4, n))  # ‖ω‖, then 1 − cos θ, sin θ, cos θ
        self.k, self.abs_w, self.length3 = np.empty((3, n, 3))
        self.R, self.term, self.P = np.empty((3, n, 9))
        self.trig9 = np.empty((3, n, 9))
        member = np.arange(n)
        self.spread3 = np.repeat(member, 3).reshape(n, 3)
        self.spread9 = (np.arange(1, 4)[:, None, None] * n
                        + np.repeat(member, 9).reshape(n, 9))
        self.outer = (3 * member[:, None] + np.repeat(np.arange(3), 3),
                      3 * member[:, None] + np.tile(np.arange(3), 3))  # k_i, k_j of kkᵀ
        self.eye = np.tile(_EYE9, (n, 1))
        self.features = np.empty((n, 14))
        self.features[:, 13] = 1.0
        self.P2 = self.features[:, :9].reshape(n, 3, 3)
        self.P2b, self.bP2b = self.features[:, 9:12], self.features[:, 12]
        self.coef = np.empty((n, 10))
        self.d = np.empty((n, 12))
        self.A, self.Ab = self.d[:, :9].reshape(n, 3, 3), self.d[:, 9:]
        self.e = np.empty((n, 13))
        self.e_offset = np.empty((n, 13))


_SKEW = np.zeros((3, 9))  # k @ _SKEW = vec [k]×
_SKEW[0, [7, 5]] = 1.0, -1.0
_SKEW[1, [2, 6]] = 1.0, -1.0
_SKEW[2, [3, 1]] = 1.0, -1.0
_SYM6 = np.zeros((6, 9))  # s @ _SYM6 = vec S for s = (Sxx, Syy, Szz, Sxy, Sxz, Syz)
for _j, (_a, _b) in enumerate(_SYM3):
    _SYM6[_j, 3 * _a + _b] = _SYM6[_j, 3 * _b + _a] = 1.0
_EYE9 = np.eye(3).reshape(9)
_TINY = np.finfo(float).tiny


def polar_parts(z: Array, ws: _PolarWorkspace | None = None) -> tuple[Array, Array]:
    """(A, P) for polar coordinates z (P×12): P = I + S and A = R(ω)P, with ω the cube
    [−1, 1]³ stretched radially onto the ball of radius π (|ω| = π‖z‖∞ about z/‖z‖₂) and
    R by Rodrigues' formula, cos θ·I + sin θ·[k]× + (1 − cos θ)·kkᵀ.

    Written into ``ws`` (views of its buffers are returned) or into a new workspace."""
    n = len(z)
    ws = _PolarWorkspace(n) if ws is None else ws
    w = z[:, :3]
    trig = ws.trig
    length = _einsum("pi,pi->p", w, w, out=trig[0])
    np.sqrt(length, out=length)
    np.maximum(length, _TINY, out=length)  # w = 0 (no rotation): k = 0
    k = np.divide(w, trig.take(ws.spread3, out=ws.length3), out=ws.k)
    abs_w = np.abs(w, out=ws.abs_w)  # ‖ω‖∞ as two maxima: a reduce over 3 costs more
    theta = np.maximum(np.maximum(abs_w[:, 0], abs_w[:, 1], out=ws.theta), abs_w[:, 2],
                       out=ws.theta)
    np.multiply(np.pi, theta, out=theta)
    np.sin(theta, out=trig[2])
    cos = np.cos(theta, out=trig[3])
    np.subtract(1.0, cos, out=trig[1])
    one_minus_cos, sin, cos = trig.take(ws.spread9, out=ws.trig9)
    R = np.multiply(k.take(ws.outer[0]), k.take(ws.outer[1]), out=ws.R)
    R *= one_minus_cos
    term = np.matmul(k, _SKEW, out=ws.term)
    term *= sin
    R += term
    np.multiply(cos, ws.eye, out=term)
    R += term
    P = np.matmul(z[:, 3:9], _SYM6, out=ws.P)
    P += ws.eye
    P = P.reshape(n, 3, 3)
    return np.matmul(R.reshape(n, 3, 3), P, out=ws.A), P


def polar_to_white(z: Array) -> Array:
    """(P×12) polar coordinates → (P×12) whitened parameters (vec A, β)."""
    z = np.atleast_2d(z)
    A, _ = polar_parts(z)
    return np.concatenate([A.reshape(len(z), 9), z[:, 9:]], axis=1)


def symmetric(v: Array, pairs: tuple[tuple[int, int], ...], n: int) -> Array:
    """Symmetric matrices (…×n×n) from their upper triangle listed as ``pairs``."""
    S = np.zeros((*v.shape[:-1], n, n))
    for j, (a, b) in enumerate(pairs):
        S[..., a, b] = v[..., j]
        S[..., b, a] = v[..., j]
    return S


def _polar(objective: PaperObjective, white: Array, centre: Array, W: Array, W_inv: Array,
           field_uT: float) -> SearchSpace:
    half = misfit_halfwidths(white, field_uT, _SYM3)
    half = np.concatenate([np.ones(3), half])

    def to_model(z: Array) -> Array:
        z = np.asarray(z, float)
        A, _ = polar_parts(np.atleast_2d(z))
        theta = _from_white(A, np.atleast_2d(z)[:, 9:], centre, W, W_inv)
        return theta.reshape(z.shape)

    names = (None, None, None, "Sxx", "Syy", "Szz", "Sxy", "Sxz", "Syz", "βx", "βy", "βz")
    return SearchSpace(PolarObjective(objective), -half, half, to_model, names, "polar")


def misfit_halfwidths(white: Array, radius: float, pairs: tuple[tuple[int, int], ...]
                      ) -> Array:
    """Half-widths of the box for (S, β) around the closed-form fit, from its misfit.

    ``white``: the readings mapped by the fit (N×d), on a sphere (circle) of ``radius``
    if it were exact.  r = ‖x‖ − radius; J its Jacobian in (S, β) at 0 (JᵀJ and ‖r‖
    summed a block of samples at a time).  The bound 2‖r‖·√[(JᵀJ)⁻¹]_jj times
    ``MISFIT_MARGIN``, between the floors and caps.
    """
    d, k = white.shape[1], len(pairs) + white.shape[1]
    JtJ, rr = np.zeros((k, k)), 0.0
    for sl in spans(len(white)):
        x = white[sl]
        norm = np.linalg.norm(x, axis=1)
        u = x / np.where(norm > 0, norm, 1.0)[:, None]
        r = norm - radius
        J = np.empty((len(x), k))
        for j, (a, b) in enumerate(pairs):
            J[:, j] = u[:, a] * x[:, b] + (u[:, b] * x[:, a] if a != b else 0.0)
        J[:, len(pairs):] = -u
        JtJ += J.T @ J
        rr += float(r @ r)
    bound = 2.0 * np.sqrt(rr) * np.sqrt(np.maximum(np.diag(np.linalg.pinv(JtJ)), 0.0))
    half = MISFIT_MARGIN * bound
    lo = np.array([STRETCH_FLOOR] * len(pairs) + [OFFSET_FLOOR * radius] * d)
    hi = np.array([STRETCH_CAP] * len(pairs) + [radius] * d)
    return np.clip(np.nan_to_num(half, nan=np.inf), lo, hi)


# --- the planar sub-model -------------------------------------------------------------

class EllipseObjective:
    """Eq. 4 in the plane: ``f = Σ_k w_k |‖A(p_k − β)‖² − H²|`` for A symmetric, a whole
    population (P×5: a11, a12, a22, β1, β2) at once, as one product with the N×6
    monomials of p (the planar analogue of ``PaperObjective``'s magnitude term).
    ``shift``: the population is taken as z + shift (as ``ShiftedObjective`` would, within
    the one copy of its columns)."""

    def __init__(self, p: Array, radius: float, weights: Array | None = None,
                 shift: Array | None = None) -> None:
        x, y = np.asarray(p, float).T
        self._phi_t = np.ascontiguousarray(np.stack([x * x, y * y, 2 * x * y, x, y,
                                                     np.ones_like(x)]))
        self.weights = np.ones(len(x)) if weights is None else np.asarray(weights, float)
        self.radius = float(radius)
        self.shift = None if shift is None else np.asarray(shift, float)[:, None]
        self._workspaces: dict[int, _EllipseWorkspace] = {}
        self.evaluations = 0

    def __call__(self, population: Array) -> Array:
        pop = np.atleast_2d(np.asarray(population, float))
        n = len(pop)
        self.evaluations += n
        ws = self._workspaces.get(n)
        if ws is None:
            ws = self._workspaces[n] = _EllipseWorkspace(n, self._phi_t.shape[1])
        # M = A² (A symmetric): ‖A(p − β)‖² = pᵀMp − 2(Mβ)·p + βᵀMβ, the six coefficients
        # as rows (m11, m22, m12, −2·mb1, −2·mb2, βᵀMβ − H²) of ``coef_t``, two at a time
        # on contiguous rows (the population's columns copied once): the same products
        # and sums as one at a time, at half the calls.
        a = ws.columns  # a11, a12, a22, β1, β2
        if self.shift is None:
            np.copyto(a, pop.T)
        else:
            np.add(pop.T, self.shift, out=a)
        coef = ws.coef_t
        sq = np.multiply(a[:3], a[:3], out=ws.squares)
        np.add(sq[::2], sq[1], out=coef[:2])  # a11² + a12², a22² + a12²
        np.multiply(a[1], np.add(a[0], a[2], out=coef[2]), out=coef[2])
        mb = np.multiply(coef[0:3:2], a[3], out=ws.mb)  # (m11, m12)·β1
        mb += np.multiply(coef[2:0:-1], a[4], out=ws.pair)  # + (m12, m22)·β2
        np.multiply(mb, -2.0, out=coef[3:5])
        bmb = np.multiply(a[3:], mb, out=ws.pair)
        np.add(bmb[0], bmb[1], out=coef[5])
        coef[5] -= self.radius**2
        block = ws.block if ws.block is not None else np.empty((n, self._phi_t.shape[1]))
        np.matmul(coef.T, self._phi_t, out=block)  # BLAS reads the transpose as it is
        np.abs(block, out=block)
        return block @ self.weights


class _EllipseWorkspace:
    """``EllipseObjective``'s buffers for one population size; the (P × N) block only
    up to ``CHUNK`` samples (beyond, one is made a call, as before)."""

    def __init__(self, n: int, samples: int) -> None:
        self.columns = np.empty((5, n))
        self.squares = np.empty((3, n))
        self.mb, self.pair = np.empty((2, 2, n))
        self.coef_t = np.empty((6, n))
        self.block = np.empty((n, samples)) if samples <= CHUNK else None


def planar_space(p: Array, radius: float, plane_origin: Array, method: str,
                 search: str = "data") -> SearchSpace:
    """The search of ``method`` for the planar ellipse of in-plane points ``p`` (N×2,
    relative to the raw plane's centre, whose in-plane coordinates are
    ``plane_origin``)."""
    if search == "paper":
        objective = EllipseObjective(p + plane_origin, radius)
        half = np.array([PLANAR_SCALE_LIMIT] * 3 + [PLANAR_OFFSET_LIMIT_UT] * 2)

        def plain(z: Array) -> Array:
            z = np.array(z, float)
            z[..., 3:] -= plane_origin
            return z

        names = ("S11", "S12", "S22", "bu", "bv")
        return SearchSpace(objective, -half, half, plain, names, "paper")
    from bench.calibration.reduced import _conic_start

    q0 = _conic_start(p, radius)
    S0 = symmetric(q0[:3], _SYM2, 2)
    white = (p - q0[3:]) @ S0.T
    S0_inv = np.linalg.inv(S0)
    centred = method in CENTRE_BIASED
    # centred: z is A − I (S and β near 0), the objective's A is z + (1, 0, 1, 0, 0)
    objective = EllipseObjective(white, radius,
                                 shift=np.array([1.0, 0.0, 1.0, 0.0, 0.0]) if centred else None)

    def to_model(z: Array) -> Array:
        z = np.asarray(z, float)
        A = symmetric(z[:3], _SYM2, 2) + (np.eye(2) if centred else 0.0)
        G = A @ S0
        S = np.real(linalg.sqrtm(G.T @ G))
        c = q0[3:] + S0_inv @ z[3:]
        return np.array([S[0, 0], S[0, 1], S[1, 1], c[0], c[1]])

    if centred:
        half = misfit_halfwidths(white, radius, _SYM2)
        return SearchSpace(objective, -half, half, to_model,
                           ("S11", "S12", "S22", "βu", "βv"), "polar")
    half = np.array([K_MARGIN] * 3 + [radius] * 2)
    return SearchSpace(objective, -half, half, to_model, ("A11", "A12", "A22", "βu", "βv"),
                       "whitened")

