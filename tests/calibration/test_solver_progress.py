"""Solver progress: the population optimisers' iteration callback and ``calibrate``'s
``progress``: called every k iterations and after the last, and the search is the same
with and without it, bit for bit (same seed)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.api import progress_every
from bench.calibration.optimizers import OPTIMIZERS
from sim_drivers.datasets import full_attitude

CENTRE = np.array([0.3, -0.7, 1.1, -1.4, 0.05, 0.9])
LB, UB = -2.0 * np.ones(6), 2.0 * np.ones(6)


def sphere(pop: np.ndarray) -> np.ndarray:
    return np.sum((np.atleast_2d(pop) - CENTRE) ** 2, axis=1)


@pytest.mark.parametrize("method", sorted(OPTIMIZERS))
def test_the_callback_hears_every_kth_iteration_and_changes_nothing(method: str) -> None:
    optimise = OPTIMIZERS[method]
    calls: list[tuple[int, int]] = []
    plain = optimise(sphere, LB, UB, population=12, iterations=95, seed=7)
    heard = optimise(sphere, LB, UB, population=12, iterations=95, seed=7,
                     callback=lambda done, total: calls.append((done, total)), every=10)
    assert calls == [(k, 95) for k in range(10, 91, 10)] + [(95, 95)]
    assert np.array_equal(plain.x, heard.x) and plain.fun == heard.fun
    assert np.array_equal(plain.history, heard.history)
    assert plain.evaluations == heard.evaluations


def test_calibrate_reports_the_search_and_gives_the_same_result() -> None:
    ds = full_attitude(300, seed=3)
    kwargs = dict(field_uT=ds.field_uT, dip_deg=ds.dip_deg, seed=5, population=10,
                  iterations=200)
    calls: list[tuple[int, int]] = []
    plain = calibrate(ds.samples, "iso", **kwargs)
    heard = calibrate(ds.samples, "iso", progress=lambda d, t: calls.append((d, t)), **kwargs)
    assert progress_every(200) == 2 and len(calls) == 100 and calls[-1] == (200, 200)
    assert np.array_equal(plain.K, heard.K) and np.array_equal(plain.b, heard.b)
    lm_calls: list[tuple[int, int]] = []
    calibrate(ds.samples, "lm", progress=lambda d, t: lm_calls.append((d, t)), **kwargs)
    assert lm_calls == []  # no population search, nothing to report
