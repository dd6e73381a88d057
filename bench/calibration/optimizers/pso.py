"""Global-best particle swarm optimisation, as the seed paper's baseline (its Table 1).

20 particles, c1 = 2 (cognitive), c2 = 1.5 (social).  The paper gives no inertia; we use
the usual linearly decreasing inertia w = 0.9 → 0.4 (Shi & Eberhart 1998), switchable.
Velocities are clamped to ``vmax_fraction`` of the search range; positions are clipped to
the bounds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bench.calibration.optimizers.base import (
    Array,
    IterationCallback,
    OptimizerResult,
    PopulationObjective,
    clip_,
)


@dataclass(frozen=True)
class PSOOptions:
    c1: float = 2.0
    c2: float = 1.5
    w_start: float = 0.9
    w_end: float = 0.4
    vmax_fraction: float = 0.2


def pso(objective: PopulationObjective, lb: Array, ub: Array, *, population: int = 20,
        iterations: int = 600, seed: int | None = None,
        options: PSOOptions = PSOOptions(), callback: IterationCallback | None = None,
        every: int = 10) -> OptimizerResult:
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    dim = len(lb)
    span = ub - lb
    vmax = options.vmax_fraction * span
    x = lb + rng.random((population, dim)) * span
    v = np.zeros_like(x)
    fx = objective(x)
    pbest, pbest_f = x.copy(), fx.copy()
    g = int(np.argmin(pbest_f))
    history = np.empty(iterations)
    for t in range(iterations):
        w = options.w_start + (options.w_end - options.w_start) * t / max(iterations - 1, 1)
        r = rng.random((2, population, dim))
        v *= w
        cognitive = options.c1 * r[0]
        cognitive *= pbest - x
        social = options.c2 * r[1]
        social *= pbest[g] - x
        cognitive += social
        v += cognitive
        clip_(v, -vmax, vmax)
        x += v
        clip_(x, lb, ub)
        fx = objective(x)
        improved = fx < pbest_f
        np.copyto(pbest, x, where=improved[:, None])
        np.copyto(pbest_f, fx, where=improved)
        g = int(pbest_f.argmin())
        history[t] = pbest_f[g]
        if callback is not None and ((t + 1) % every == 0 or t + 1 == iterations):
            callback(t + 1, iterations)
    return OptimizerResult("pso", pbest[g].copy(), float(pbest_f[g]), history,
                           population * (iterations + 1), time.perf_counter() - start, seed)
