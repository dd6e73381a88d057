"""Improved skill optimization (ISO), as the seed paper defines it (its §3.2–3.5).

ISO is SO (see ``so.py``) with three changes:

(a) **Tent chaotic opposition initialisation** (eqs. 10–12): N members from a Tent-map
    orbit z ← z/α (z < α) or (1 − z)/(1 − α), x = lb + z(ub − lb), their opposites
    lb + ub − x, and the best N of the 2N kept.
(b) **Adaptive skill-intensity factor** (eqs. 13–15), borrowed from the honey badger
    algorithm: I_i = r·S_i/(4π D_i²), S_i = ‖X_{i+1} − X_i‖², D_i = ‖E_prey − X_i‖, and the
    exploration move ``x' = E_i + V·I_i·E_prey`` with V = ±1, E_i a random better member
    (as in SO) and E_prey the current best.
(c) **Skill crossover** (eqs. 16–17, from crisscross optimisation, Meng et al. 2014):
    horizontal ``x'_d = ε1 x_d + (1 − ε1) x_{j,d} + c1 (x_d − x_{j,d})``, c1 ∈ (−1, 1),
    and vertical ``y_m = ε2 x_m + (I2 − ε2) x_n`` on dimensions normalised to [0, 1].

The loop follows the paper's steps: each member draws r; r > 0.5 explores with (b) then
(c), otherwise it practises as in SO's phase 2 (eq. 9).  Every candidate competes with
its member (greedy), so an iteration costs N evaluations.

Where the paper is silent we chose, and each choice is an option of ``ISOOptions``:
* α = 0.7 (the paper: "a random value"; α = 0.5 collapses to 0 in binary floating point);
* S and D are Euclidean norms in normalised coordinates (the bounds of k and b differ by
  25×); D² gets a floor ``distance_floor`` and I_i is capped at ``intensity_cap`` so that
  the best member (D = 0) does not jump to infinity;
* the crossover partner X_j is a random other member's current position; horizontal
  crossover is applied with probability ``p_horizontal``, vertical with ``p_vertical``;
* the vertical crossover's second weight: ``vertical="crisscross"`` (the default) uses
  (1 − ε2), ``"paper"`` the (I2 − ε2), I2 ∈ (−1, 1), that eq. 17 prints.

Why crisscross is the default (issue 9, "the paper's comparison"):

1. The paper presents its skill crossover as crisscross optimisation's (its ref. to Meng
   et al. 2014), and crisscross's vertical crossover is the convex blend
   ``ε·x_m + (1 − ε)·x_n`` of two normalised dimensions (``../shared/notes/domain.md``;
   an independent CSO implementation found with the code search states the same,
   ``MSvc(i,d1) = r·X(i,d1) + (1 − r)·X(i,d2)``).  The paper's own horizontal crossover,
   eq. 16, keeps crisscross's (1 − ε1); only eq. 17 has an "I2" where crisscross has a 1.
2. With I2 ∈ (−1, 1) the weights sum to I2, not 1: the blend pulls a normalised dimension
   towards 0 (or below it, then clipped to the lower bound) instead of mixing two
   dimensions, which is the opposite of the diversity the paper says the step is for.
3. Measured here (the paper's K, 20 × 600, three seeds): the literal form leaves ISO
   27.2/26.3/7.9° of azimuth error, the crisscross form 1.3/3.9/0.3° — only the latter
   resembles the ranking the paper reports (ISO best).

The paper does define I2 as a random number in (−1, 1) in its text, so the literal reading
has a source too: it stays available as ``ISOOptions(vertical="paper")``.  The seed paper
(``../shared/seed/000_fa3e96bbc1890080.txt``, §3.4) and the notes were read; Meng et al.
itself was not available to read here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from types import ModuleType
from typing import Literal

import numpy as np

from bench.calibration.kernels import kernels
from bench.calibration.optimizers.base import (
    Array,
    IterationCallback,
    OptimizerResult,
    PopulationObjective,
    clip_,
    experts_and_best,
    tiled,
)


@dataclass(frozen=True)
class ISOOptions:
    tent_alpha: float = 0.7
    tent_burn_in: int = 10
    opposition: bool = True
    intensity_cap: float | None = 1.0
    distance_floor: float = 1e-12
    p_horizontal: float = 1.0
    p_vertical: float = 0.5
    vertical: Literal["paper", "crisscross"] = "crisscross"


def tent_orbit(n: int, dim: int, alpha: float, rng: np.random.Generator,
               burn_in: int = 10) -> Array:
    """n successive points (rows) of a Tent-map orbit in [0, 1]^dim, one orbit per dim."""
    if not 0.0 < alpha < 1.0:
        raise ValueError("tent_alpha must lie in (0, 1)")
    z = rng.random(dim)
    out = np.empty((n, dim))
    for k in range(burn_in + n):
        z = np.where(z < alpha, z / alpha, (1.0 - z) / (1.0 - alpha))
        # Keep off the map's fixed points and its collapse to 0 in floating point.
        stuck = (z <= 1e-12) | (z >= 1.0 - 1e-12)
        if stuck.any():
            z[stuck] = rng.random(int(stuck.sum()))
        if k >= burn_in:
            out[k - burn_in] = z
    return out


def tent_opposition_init(objective: PopulationObjective, lb: Array, ub: Array, n: int,
                         rng: np.random.Generator, options: ISOOptions
                         ) -> tuple[Array, Array, int]:
    """Eqs. 10–12: chaotic members and their opposites; the best n of both."""
    x = lb + tent_orbit(n, len(lb), options.tent_alpha, rng, options.tent_burn_in) * (ub - lb)
    if not options.opposition:
        return x, objective(x), n
    both = np.vstack([x, lb + ub - x])
    f = objective(both)
    keep = np.argsort(f, kind="stable")[:n]
    return both[keep], f[keep], 2 * n


@dataclass
class _Draws:
    """Every random number of a run, drawn up front: the loop only does the arithmetic
    that depends on the population, which keeps an iteration to a few dozen array ops."""

    explore: Array  # T×N×1 bool: r > 0.5 explores, else practises
    signed_r: Array  # T×N: V·r/(4π) of eq. 13–14
    expert_u: Array  # T×N: uniform draw picking the expert
    partner: Array  # T×N: index of the horizontal-crossover partner
    horizontal_gain: Array  # T×N×D: ε1 + c1 where crossing (eq. 16 rearranged), else 1
    # eq. 17 on normalised dimensions, z_m' = ε2 z_m + w z_n with w = (I2 − ε2) or (1 − ε2),
    # written on raw values as z_m' = a·x_m + c·x_n + d, then x_m' = lb_m + span_m·z_m';
    # rows not crossed get a = 1/span_m, c = 0, d = −lb_m/span_m, which leaves x_m as it is.
    flat_m: Array  # T×N: index of (row, m) in the flattened population
    flat_mn: Array  # T×2N: those of (row, m), then of (row, n)
    coef_mn: Array  # T×2×N: a, then c
    shift: Array  # T×N: d
    lb_m: Array  # T×N
    span_m: Array  # T×N
    practice_scale: Array  # T×N×D: eq. 9 as x·scale + shift
    practice_shift: Array  # T×N×D


def _draw(rng: np.random.Generator, iterations: int, n: int, lb: Array, ub: Array,
          options: ISOOptions) -> _Draws:
    T, dim = iterations, len(lb)
    u = rng.random((T, n, 12))
    t = np.arange(1, T + 1, dtype=float)[:, None, None]
    gain = rng.random((T, n, dim))  # ε1, then ε1 + c1
    c1 = rng.random((T, n, dim))
    c1 *= 2.0
    c1 -= 1.0
    gain += c1
    del c1
    crossing = (u[:, :, 5] < options.p_horizontal)[:, :, None]
    if not crossing.all():
        np.copyto(gain, 1.0, where=~crossing)
    r = rng.random((T, n, dim))
    local = (u[:, :, 7] < 0.5)[:, :, None]
    m_dim = (u[:, :, 8] * dim).astype(int)
    n_dim = (m_dim + 1 + (u[:, :, 9] * (dim - 1)).astype(int)) % dim
    eps2 = u[:, :, 10]
    weight_n = (2.0 * u[:, :, 11] - 1.0 - eps2) if options.vertical == "paper" else 1.0 - eps2
    span = ub - lb
    crossed = u[:, :, 6] < options.p_vertical
    coef_m = np.where(crossed, eps2, 1.0) / span[m_dim]
    coef_n = np.where(crossed, weight_n, 0.0) / span[n_dim]
    rows = np.arange(n) * dim
    return _Draws(
        explore=(u[:, :, 0] > 0.5)[:, :, None],
        signed_r=np.where(u[:, :, 2] < 0.5, -1.0, 1.0) * u[:, :, 1] / (4.0 * np.pi),
        expert_u=u[:, :, 3],
        partner=(np.arange(n) + 1 + (u[:, :, 4] * (n - 1)).astype(int)) % n,
        horizontal_gain=gain,
        flat_m=rows + m_dim,
        flat_mn=np.concatenate([rows + m_dim, rows + n_dim], axis=1),
        coef_mn=np.stack([coef_m, coef_n], axis=1),
        shift=-coef_m * lb[m_dim] - coef_n * lb[n_dim],
        lb_m=lb[m_dim],
        span_m=span[m_dim],
        **_practice(r, t, lb, ub, local),
    )


def _practice(r: Array, t: Array, lb: Array, ub: Array, local: Array) -> dict[str, Array]:
    """Eq. 9 as x·scale + shift: ``x + (1 − 2r)/t·x`` (local) or ``x + (lb + r(ub − lb))/t``,
    computed in place on the T×N×D draws (``r`` becomes the scale: a fresh T×N×D array
    costs more in first-touch page faults than its arithmetic)."""
    shift = r * (ub - lb)
    shift += lb
    shift /= t
    np.copyto(shift, 0.0, where=local)
    scale = np.multiply(r, 2.0, out=r)
    np.subtract(1.0, scale, out=scale)
    scale /= t
    scale += 1.0
    np.copyto(scale, 1.0, where=~local)
    return {"practice_scale": scale, "practice_shift": shift}


def iso(objective: PopulationObjective, lb: Array, ub: Array, *, population: int = 20,
        iterations: int = 600, seed: int | None = None,
        options: ISOOptions = ISOOptions(), callback: IterationCallback | None = None,
        every: int = 10, reference: bool = False) -> OptimizerResult:
    """ISO from seeded draws.  The iterations run in the compiled kernel where it is
    built (``kernels.py``); ``reference`` (or no kernel): in numpy, the loop the kernel is
    tested against (the same draws, equal to rounding: only its short sums' order differs)."""
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    n = population
    x, fx, evaluations = tent_opposition_init(objective, lb, ub, n, rng, options)
    draws = _draw(rng, iterations, n, lb, ub, options)
    kern = None if reference else kernels()
    loop = _numpy_loop if kern is None else partial(_compiled_loop, kern)
    history = loop(objective, x, fx, draws, lb, ub, options, callback, every)
    evaluations += n * iterations
    best = int(np.argmin(fx))
    return OptimizerResult("iso", x[best].copy(), float(fx[best]), history, evaluations,
                           time.perf_counter() - start, seed)


def _compiled_loop(kern: ModuleType, objective: PopulationObjective, x: Array, fx: Array,
                   draws: _Draws, lb: Array, ub: Array, options: ISOOptions,
                   callback: IterationCallback | None, every: int) -> Array:
    """The iterations with ``_kernels.ISOStep``: the candidates, then the objective (any
    callable), then the greedy selection; x and fx are updated in place."""
    n = len(x)
    iterations = len(draws.signed_r)
    history = np.empty(iterations)
    practice = np.empty_like(x)
    cap = np.inf if options.intensity_cap is None else options.intensity_cap
    norm_sq = (1.0 / (ub - lb)) ** 2
    step = kern.ISOStep(x, fx, practice, tiled(lb, n), tiled(ub, n), norm_sq, history, draws,
                        cap, options.distance_floor)
    for k in range(iterations):
        step.propose(k)
        step.accept(k, np.ascontiguousarray(objective(practice), dtype=float))
        if callback is not None and ((k + 1) % every == 0 or k + 1 == iterations):
            callback(k + 1, iterations)
    return history


def _numpy_loop(objective: PopulationObjective, x: Array, fx: Array, draws: _Draws,
                lb: Array, ub: Array, options: ISOOptions,
                callback: IterationCallback | None, every: int) -> Array:
    """The iterations in numpy (the reference); x and fx are updated in place."""
    n = len(x)
    iterations = len(draws.signed_r)
    span = ub - lb
    inv_span = 1.0 / span
    cap = np.inf if options.intensity_cap is None else options.intensity_cap
    rows = np.arange(n)
    successor = np.roll(rows, -1)
    norm_sq = inv_span**2  # S and D are measured on dimensions normalised to [0, 1]
    history = np.empty(iterations)
    # The loop is a few dozen operations on 20 × 12 arrays, each about a microsecond of
    # dispatch: ``take`` rather than fancy indexing, ufuncs into the buffers below rather
    # than temporaries (issue 20: the loop was as dear as the objective's arithmetic).
    # Arrays of the population's shape throughout: a ufunc that broadcasts a row or a
    # column over it costs about 3 × one between equal shapes.
    cand, partner, practice, step, spread = np.empty((5, n, len(lb)))
    lo, hi = tiled(lb, n), tiled(ub, n)
    # X_{i+1} and E_prey for every member, gathered in one take, then their differences
    # from X_i, squared: dz (for S_i) and dp (for D_i²) in one call each.
    pair_rows = np.concatenate([successor, successor])
    pair = np.empty((2, n, len(lb)))
    prey, diff = pair[1], np.empty((2, n, len(lb)))
    dz, dp = diff
    by_member = np.repeat(rows, len(lb)).reshape(n, len(lb))
    s_sq, dist_sq = np.empty((2, n))
    improved = np.empty(n, bool)
    for k in range(iterations):
        # (b) adaptive skill intensity and the exploration move (eqs. 13–15): experts are
        # random strictly better members, E_prey the best.
        experts, best = experts_and_best(fx, draws.expert_u[k])
        pair_rows[n:] = best
        x.take(pair_rows, axis=0, out=pair.reshape(2 * n, -1))
        np.subtract(pair, x, out=diff)
        diff *= diff
        np.maximum(np.matmul(dp, norm_sq, out=dist_sq), options.distance_floor, out=dist_sq)
        intensity = np.multiply(draws.signed_r[k], np.matmul(dz, norm_sq, out=s_sq),
                                out=s_sq)
        intensity /= dist_sq
        np.minimum(intensity, cap, out=intensity)
        np.maximum(intensity, -cap, out=intensity)
        x.take(experts, axis=0, out=cand)
        cand += np.multiply(intensity.take(by_member, out=spread), prey, out=step)
        # (c) skill crossover: horizontal with a random other member (eq. 16) ...
        x.take(draws.partner[k], axis=0, out=partner)
        cand -= partner
        cand *= draws.horizontal_gain[k]
        cand += partner
        # ... and vertical between two dimensions of the same member (eq. 17).
        _vertical_crossover(cand, draws, k)
        # Members with r ≤ 0.5 practise instead (eq. 9).
        np.multiply(x, draws.practice_scale[k], out=practice)
        practice += draws.practice_shift[k]
        np.copyto(practice, cand, where=draws.explore[k])
        clip_(practice, lo, hi)
        fc = objective(practice)
        np.less(fc, fx, out=improved)
        np.copyto(x, practice, where=improved[:, None])  # greedy: keep the better of the two
        np.minimum(fx, fc, out=fx)
        history[k] = fx[fx.argmin()]  # = fx.min() (NaN first too), at a fifth of the cost
        if callback is not None and ((k + 1) % every == 0 or k + 1 == iterations):
            callback(k + 1, iterations)
    return history


def _vertical_crossover(cand: Array, draws: _Draws, k: int) -> None:
    """Eq. 17 in place: on the chosen rows dimension m takes a blend with dimension n,
    computed on dimensions normalised to [0, 1] (coefficients prepared in ``_draw``)."""
    n = len(cand)
    terms = cand.take(draws.flat_mn[k]).reshape(2, n)  # x_m of each row, then x_n
    terms *= draws.coef_mn[k]
    blended = np.add(terms[0], terms[1])
    blended += draws.shift[k]
    np.minimum(np.maximum(blended, 0.0, out=blended), 1.0, out=blended)
    blended *= draws.span_m[k]
    cand.put(draws.flat_m[k], np.add(draws.lb_m[k], blended, out=blended))
