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
    tiled,
)

DRAW_BLOCK = 64  # iterations whose uniforms are drawn at once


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
    # Arrays of the swarm's shape throughout (a ufunc broadcasting a row over it costs
    # about 3 × one between equal shapes), and the uniforms drawn a block of iterations
    # at a time: the generator's stream is the same as one (2, N, D) draw an iteration.
    lo, hi, v_hi = tiled(lb, population), tiled(ub, population), tiled(vmax, population)
    v_lo = -v_hi
    cognitive, social, toward = np.empty((3, population, dim))
    g_rows = np.empty(population, int)
    improved = np.empty(population, bool)
    draws = np.empty((0, 2, population, dim))
    for t in range(iterations):
        if t % DRAW_BLOCK == 0:
            draws = rng.random((min(DRAW_BLOCK, iterations - t), 2, population, dim))
        w = options.w_start + (options.w_end - options.w_start) * t / max(iterations - 1, 1)
        r = draws[t % DRAW_BLOCK]
        v *= w
        np.multiply(options.c1, r[0], out=cognitive)
        cognitive *= np.subtract(pbest, x, out=toward)
        np.multiply(options.c2, r[1], out=social)
        g_rows.fill(g)
        social *= np.subtract(pbest.take(g_rows, axis=0, out=toward), x, out=toward)
        cognitive += social
        v += cognitive
        clip_(v, v_lo, v_hi)
        x += v
        clip_(x, lo, hi)
        fx = objective(x)
        np.less(fx, pbest_f, out=improved)
        np.copyto(pbest, x, where=improved[:, None])
        np.copyto(pbest_f, fx, where=improved)
        g = int(pbest_f.argmin())
        history[t] = pbest_f[g]
        if callback is not None and ((t + 1) % every == 0 or t + 1 == iterations):
            callback(t + 1, iterations)
    return OptimizerResult("pso", pbest[g].copy(), float(pbest_f[g]), history,
                           population * (iterations + 1), time.perf_counter() - start, seed)
