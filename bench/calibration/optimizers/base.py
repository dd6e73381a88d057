"""What every population optimiser shares: its result type and small helpers."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
PopulationObjective = Callable[[Array], Array]  # (P×D) → (P,); the population may be a
# buffer the optimiser reuses next iteration: an objective reads it and keeps no reference
# (iterations done, iterations): called every ``every`` iterations and after the last, for
# a progress display; it never sees or changes the search, so results are bit-identical
IterationCallback = Callable[[int, int], None]


@dataclass
class OptimizerResult:
    """The common result: best parameters, their objective, and how the search went."""

    method: str
    x: Array
    fun: float
    history: Array  # best objective after each iteration (convergence plot)
    evaluations: int
    runtime_s: float
    seed: int | None


def expert_indices(fitness: Array, uniform: Array) -> Array:
    """For each member, a random expert among the members strictly better than it.

    The best member (no one better) gets the global best, i.e. itself.  ``uniform`` holds
    one U[0, 1) draw per member.
    """
    return experts_and_best(fitness, uniform)[0]


def experts_and_best(fitness: Array, uniform: Array) -> tuple[Array, int]:
    """``expert_indices`` and the index of the best member, from one sort.

    Written with array methods and ``take`` (not ``np.argsort``, ``np.searchsorted`` and
    fancy indexing): on 20 members their dispatch was most of the time.
    """
    order = fitness.argsort(kind="stable")
    better_count = fitness.take(order).searchsorted(fitness, side="left")
    # No one better (count 0): u·0 = 0 picks order[0], the best, as u·1 would (u < 1).
    return order.take((uniform * better_count).astype(int)), int(order[0])


def practice_step(x: Array, t: int, lb: Array, ub: Array, r: Array, branch: Array) -> Array:
    """SO's practice phase (the paper's eq. 9): local moves that shrink as 1/t.

    ``branch`` True: ``x + (1 − 2r)/t · x``; False: ``x + (lb + r(ub − lb))/t``.
    """
    local = x + (1.0 - 2.0 * r) / t * x
    wide = x + (lb + r * (ub - lb)) / t
    np.copyto(wide, local, where=branch[:, None])
    return wide


def tiled(v: Array, n: int) -> Array:
    """``v`` repeated as n rows: a ufunc between two arrays of one shape takes numpy's
    fast path, one that broadcasts a row over 20 × 12 costs about 3 × as much."""
    return np.tile(v, (n, 1))


def clip_(x: Array, lb: Array, ub: Array) -> Array:
    np.maximum(x, lb, out=x)
    np.minimum(x, ub, out=x)
    return x



def evaluations_to_reach(history: Array, evaluations: int, startup: int,
                         factor: float = 1.1) -> int:
    """Evaluations a search spent until its best objective first came within ``factor`` ×
    its final value: ``startup`` (those before the first iteration, e.g. ISO's 2N) plus
    an equal share of the rest per iteration."""
    history = np.asarray(history, float)
    per_iteration = (evaluations - startup) / len(history)
    first = int(np.argmax(history <= factor * history[-1]))
    return int(round(startup + per_iteration * (first + 1)))
