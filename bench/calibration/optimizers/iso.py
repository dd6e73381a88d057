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
* ``vertical="paper"`` uses (I2 − ε2) with I2 ∈ (−1, 1) as printed; ``"crisscross"`` the
  original (1 − ε2).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bench.calibration.optimizers.base import (
    Array,
    OptimizerResult,
    PopulationObjective,
    clip_,
    expert_indices,
    practice_step,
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
    vertical: Literal["paper", "crisscross"] = "paper"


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


def iso(objective: PopulationObjective, lb: Array, ub: Array, *, population: int = 20,
        iterations: int = 600, seed: int | None = None,
        options: ISOOptions = ISOOptions()) -> OptimizerResult:
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    n, dim = population, len(lb)
    span = ub - lb
    x, fx, evaluations = tent_opposition_init(objective, lb, ub, n, rng, options)
    cap = np.inf if options.intensity_cap is None else options.intensity_cap
    rows = np.arange(n)
    successor = np.roll(rows, -1)
    inv_span = 1.0 / span
    vertical_paper = options.vertical == "paper"
    history = np.empty(iterations)
    for t in range(1, iterations + 1):
        u = rng.random((n, 3 * dim + 12))  # every uniform draw of this iteration
        best = int(np.argmin(fx))
        # (b) adaptive skill intensity and the exploration move (eqs. 13–15).
        z = (x - lb) * inv_span
        dz = z[successor] - z
        dp = z[best] - z
        dist_sq = np.einsum("ij,ij->i", dp, dp)
        np.maximum(dist_sq, options.distance_floor, out=dist_sq)
        intensity = u[:, 1] * np.einsum("ij,ij->i", dz, dz) / (4.0 * np.pi * dist_sq)
        np.minimum(intensity, cap, out=intensity)
        intensity[u[:, 2] < 0.5] *= -1.0  # V = ±1
        cand = x[expert_indices(fx, u[:, 3])] + intensity[:, None] * x[best]
        # (c) skill crossover: horizontal with a random other member (eq. 16) ...
        partner = x[(rows + 1 + (u[:, 4] * (n - 1)).astype(int)) % n]
        eps1 = u[:, 12:12 + dim]
        c1 = 2.0 * u[:, 12 + dim:12 + 2 * dim] - 1.0
        crossed = eps1 * cand + (1.0 - eps1) * partner + c1 * (cand - partner)
        cand = np.where((u[:, 5] < options.p_horizontal)[:, None], crossed, cand)
        # ... and vertical between two dimensions of the same member (eq. 17).
        vertical = u[:, 6] < options.p_vertical
        if vertical.any():
            _vertical_crossover(cand, lb, span, vertical, u[:, 8:12], vertical_paper)
        # Members with r ≤ 0.5 practise instead (eq. 9).
        practice = practice_step(x, t, lb, ub, u[:, 12 + 2 * dim:], u[:, 7] < 0.5)
        cand = clip_(np.where((u[:, 0] > 0.5)[:, None], cand, practice), lb, ub)
        fc = objective(cand)
        better = fc < fx
        x[better] = cand[better]
        fx[better] = fc[better]
        evaluations += n
        history[t - 1] = fx.min()
    best = int(np.argmin(fx))
    return OptimizerResult("iso", x[best].copy(), float(fx[best]), history, evaluations,
                           time.perf_counter() - start, seed)


def _vertical_crossover(cand: Array, lb: Array, span: Array, chosen: Array, u: Array,
                        paper_form: bool) -> None:
    """Eq. 17 in place on the chosen rows: dimension m takes a blend with dimension n.

    ``u`` holds four U[0, 1) draws per row: the two dimensions, ε2 and I2.
    """
    dim = cand.shape[1]
    rows = np.flatnonzero(chosen)
    u = u[rows]
    m_dim = (u[:, 0] * dim).astype(int)
    n_dim = (m_dim + 1 + (u[:, 1] * (dim - 1)).astype(int)) % dim
    eps2 = u[:, 2]
    weight_n = (2.0 * u[:, 3] - 1.0 - eps2) if paper_form else (1.0 - eps2)
    zm = (cand[rows, m_dim] - lb[m_dim]) / span[m_dim]
    zn = (cand[rows, n_dim] - lb[n_dim]) / span[n_dim]
    blended = np.clip(eps2 * zm + weight_n * zn, 0.0, 1.0)
    cand[rows, m_dim] = lb[m_dim] + blended * span[m_dim]
