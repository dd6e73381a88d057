"""Skill optimization (SO), Givi & Hubalovska, CMC 74(1):179–202 (2023).

Each iteration, every member goes through two phases, each accepted only if it improves:

1. *Acquiring skills from experts* (exploration): an expert E is drawn at random from the
   members with a better objective (the global best if none);
   ``x' = x + r ⊙ (E − I ⊙ x)``, I = round(1 + rand) ∈ {1, 2}, and — with probability ½
   each — r and I one number for the member, or one number per dimension.
2. *Practice* (exploitation), with probability ½ each:
   ``x' = x + (1 − 2r)/t ⊙ x`` or ``x' = x + (lb + r ⊙ (ub − lb))/t``.

No control parameters besides the population N and iterations T; 2N evaluations per
iteration.

The factor I (issue 9): the paper (and ``domain.md``) gives I ∈ {1, 2} and says r is
scalar or per dimension, but not how I is drawn.  Two independent transcriptions of the
authors' MATLAB code (found with the code search; the File Exchange original could not
be read here) draw I *with* r: ``I = round(1 + rand)`` and ``r = rand`` for the member,
or ``I = round(1 + rand(1, dim))`` and ``r = rand(1, dim)`` — so the default is
``intensity="linked"``.  ``"member"`` (always one I) and ``"dimension"`` (always one per
dimension, this module's earlier choice) remain options.

Choice: the phases update the whole population at once (the original updates
member by member), so each phase is one vectorised objective call; experts are chosen
from the objective values at the start of the phase.
"""

from __future__ import annotations

import time

import numpy as np

from bench.calibration.optimizers.base import (
    Array,
    IterationCallback,
    OptimizerResult,
    PopulationObjective,
    clip_,
    expert_indices,
    practice_step,
    tiled,
)

INTENSITY = ("linked", "member", "dimension")


def learn_from_experts(x: Array, fx: Array, rng: np.random.Generator,
                       intensity: str = "linked") -> Array:
    """SO phase 1 candidates for the whole population (``intensity``: how I is drawn).

    The uniforms (expert pick, scalar-r coin, the member's r, r per dimension) come from
    one draw and the factors I from another: the generator's stream is the same as
    drawing each apart, at a third of the calls."""
    if intensity not in INTENSITY:
        raise ValueError(f"intensity must be one of {INTENSITY}")
    n, dim = x.shape
    u = rng.random(n * (dim + 3))
    experts = x.take(expert_indices(fx, u[:n]), axis=0)
    scalar_r = u[n:2 * n] < 0.5
    r = u[3 * n:].reshape(n, dim)
    np.copyto(r, u[2 * n:3 * n, None], where=scalar_r[:, None])
    factors = rng.integers(1, 3, size=n * (dim + 1))
    per_dim = factors[:n * dim].reshape(n, dim)
    per_member = factors[n * dim:].reshape(n, 1)
    one = scalar_r[:, None] if intensity == "linked" else intensity == "member"
    if one is True:
        factor = np.broadcast_to(per_member, per_dim.shape)
    else:
        factor = per_dim
        if one is not False:
            np.copyto(factor, per_member, where=one)
    experts -= factor * x
    experts *= r
    experts += x
    return experts


def accept(x: Array, fx: Array, cand: Array, fc: Array) -> None:
    """Greedy selection, in place: a member moves only if its candidate is better."""
    better = fc < fx
    np.copyto(x, cand, where=better[:, None])
    np.copyto(fx, fc, where=better)


def so(objective: PopulationObjective, lb: Array, ub: Array, *, population: int = 20,
       iterations: int = 600, seed: int | None = None,
       intensity: str = "linked", callback: IterationCallback | None = None,
       every: int = 10) -> OptimizerResult:
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    dim = len(lb)
    x = lb + rng.random((population, dim)) * (ub - lb)
    fx = objective(x)
    history = np.empty(iterations)
    lo, hi = tiled(lb, population), tiled(ub, population)  # no broadcasting (base.tiled)
    for t in range(1, iterations + 1):
        cand = clip_(learn_from_experts(x, fx, rng, intensity), lo, hi)
        accept(x, fx, cand, objective(cand))
        u = rng.random(population * (dim + 1))  # r, then the branch coin: one draw
        r = u[:population * dim].reshape(population, dim)
        branch = u[population * dim:] < 0.5
        cand = clip_(practice_step(x, t, lo, hi, r, branch), lo, hi)
        accept(x, fx, cand, objective(cand))
        history[t - 1] = fx[fx.argmin()]  # = fx.min() (NaN first too), at a fifth of the cost
        if callback is not None and (t % every == 0 or t == iterations):
            callback(t, iterations)
    best = int(np.argmin(fx))
    return OptimizerResult("so", x[best].copy(), float(fx[best]), history,
                           population * (2 * iterations + 1), time.perf_counter() - start, seed)
