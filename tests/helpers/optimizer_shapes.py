"""Issue 20's sweep of the population optimisers: 30 coupled sensors × 4 shapes × pso, so,
iso at 20 × 600, each scored against the floor of the same data.  One search a test file
(``test_optimizer_shapes_{data,paper}.py``), so xdist runs the two sweeps side by side."""

from __future__ import annotations

from sim_drivers.coupled import SHAPES, Score, score

SENSORS = 30
OPTIMISERS = ("pso", "so", "iso")


def scores(search: str) -> list[Score]:
    """Every sensor, shape and optimiser with ``search`` ("data" or "paper")."""
    return [score(shape, s, m, search) for shape in SHAPES for m in OPTIMISERS
            for s in range(SENSORS)]
