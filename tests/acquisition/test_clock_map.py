"""bench.acquisition.clock_map against wrong stamps: one wild point must not move the fit.

A lower-envelope fit takes its line from the hull vertices, and the points at either end of
the device-time range are always vertices: before the robust pre-filter a single frame
stamped 10¹⁹ µs took the rate from 0.02 to 9.9 × 10⁻¹⁴.  The clean fits themselves (latency
jitter, brackets, drift) are tested in ``tests/acquisition/test_driver_pairing.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.acquisition import clock_map
from bench.acquisition.clock_map import ClockMap, fit_clock, inliers


def one_sided(n: int = 2000, rate: float = 0.02, seed: int = 0) -> np.ndarray:
    """A 20 Hz stream at speed 50 (rate 0.02 host s per device s), 0.2 ms minimum latency
    and 1 ms of exponential jitter."""
    rng = np.random.default_rng(seed)
    d = 3.0 + 0.05 * np.arange(n)
    host = 100.0 + rate * d + 2e-4 + rng.exponential(1e-3, n)
    return np.c_[d, np.full(n, np.nan), host]


@pytest.mark.parametrize("wild_device_s", [1e13, -1e13, 1e6, 0.0])
def test_one_wild_device_stamp_moves_the_rate_by_less_than_1_ppm(wild_device_s):
    obs = one_sided()
    clean = fit_clock(obs)
    wild = obs.copy()
    wild[1000, 0] = wild_device_s  # t_us = 10¹⁹, or far in the past, or in the window's past
    fit = fit_clock(wild)
    assert abs(fit.rate / clean.rate - 1) < 1e-6
    assert abs(fit.to_host(50.0) - clean.to_host(50.0)) < 1e-6
    assert fit.n == clean.n - 1  # the wild one is left out, nothing else


def test_without_the_filter_the_wild_stamp_wrecks_the_fit(monkeypatch):
    """The test above can fail: the same data through the envelope alone."""
    wild = one_sided()
    wild[1000, 0] = 1e13
    monkeypatch.setattr(clock_map, "OUTLIER_MADS", np.inf)
    fit = fit_clock(wild)
    assert fit.rate < 1e-10  # 9.9 × 10⁻¹⁴ in the issue: the line runs to the wild point


def test_a_wild_host_stamp_and_a_wild_bracket_are_left_out_too():
    rng = np.random.default_rng(1)
    d = np.linspace(0.0, 60.0, 600)
    before = 10.0 + d - rng.uniform(1e-4, 2e-3, d.size)
    after = 10.0 + d + rng.uniform(1e-4, 2e-3, d.size)
    obs = np.c_[d, before, after]
    clean = fit_clock(obs)
    for column, value in ((2, -5.0), (1, 1e6)):  # an "after" far early, a "before" far late
        wild = obs.copy()
        wild[300, column] = value
        fit = fit_clock(wild)
        assert abs(fit.rate / clean.rate - 1) < 1e-6
        assert fit.bound_s == pytest.approx(clean.bound_s, abs=1e-6)


def test_latency_and_a_few_very_late_points_are_kept_or_harmless():
    """Only stamps far off the robust line go; late points (a host stall) never bound the
    envelope, so dropping them changes nothing."""
    obs = one_sided(seed=2)
    late = obs.copy()
    late[::97, 2] += 0.5  # a few frames read very late
    assert fit_clock(late).rate == pytest.approx(fit_clock(obs).rate, rel=1e-9)
    x, y = obs[:, 0], obs[:, 2]
    assert inliers(x, y).all()  # jitter alone: nothing is left out


def test_few_points_are_never_filtered():
    x = np.arange(5.0)
    y = 2.0 * x
    y[2] = 1e9
    assert inliers(x, y).all()


def test_the_online_map_is_robust_too():
    cmap = ClockMap()
    for dev, _, host in one_sided(500):
        cmap.add(dev, host)
    clean = cmap.fit().rate
    cmap.add(1e13, 200.0)
    assert abs(cmap.fit().rate / clean - 1) < 1e-6


def test_collinear_points_are_never_hull_vertices_whatever_the_rounding():
    """Points on a line in exact arithmetic (0.1·x is not exact in binary) come out at ±
    rounding from the chord: none is a vertex, so the hull does not depend on the CPU."""
    from bench.acquisition.clock_map import envelope_line, lower_hull

    x = np.arange(1000.0) * 0.05
    y = 0.1 * x + 3.0
    assert lower_hull(x, y).tolist() == [0, len(x) - 1]
    y2 = y.copy()
    y2[500] -= 1e-9  # a point really below is a vertex
    assert lower_hull(x, y2).tolist() == [0, 500, len(x) - 1]
    value, slope, _ = envelope_line(x, y)
    assert value == pytest.approx(0.1 * x.mean() + 3.0, rel=1e-12)
    assert slope == pytest.approx(0.1, rel=1e-12)
