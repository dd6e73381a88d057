"""The nightly regression rule (bench.app.nightly.regression): median of the last 14 nights, at
least 5,
flagged beyond max(4 × 1.4826 × MAD, an absolute floor, 5 % relative) in the worse direction."""

from __future__ import annotations

import numpy as np
import pytest

from bench.app.nightly.regression import IMPROVED, NO_BASELINE, OK, REGRESSION, judge


def scatter(n: int = 14, centre: float = 0.1, sigma: float = 0.002, seed: int = 3) -> list:
    return list(np.random.default_rng(seed).normal(centre, sigma, n))


def test_a_sudden_jump_is_flagged() -> None:
    j = judge(scatter(), 0.2, "lower", abs_floor=0.002)
    assert j.status == REGRESSION and j.flagged
    assert j.nights == 14 and j.median == pytest.approx(0.1, abs=0.002)


def test_ordinary_scatter_is_not_flagged() -> None:
    rng = np.random.default_rng(7)
    history = scatter()
    for value in rng.normal(0.1, 0.002, 50):
        assert judge(history, float(value), "lower", abs_floor=0.0).status in (OK, IMPROVED)


def test_mad_zero_and_a_1e_12_change_is_not_flagged() -> None:
    j = judge([0.123] * 10, 0.123 + 1e-12, "lower", abs_floor=0.002)
    assert j.mad == 0.0 and j.status == OK


def test_mad_zero_still_flags_a_real_move() -> None:
    assert judge([0.123] * 10, 0.2, "lower", abs_floor=0.002).status == REGRESSION


def test_fewer_than_five_nights_is_no_baseline() -> None:
    assert judge([0.1] * 4, 10.0, "lower", abs_floor=0.0).status == NO_BASELINE
    assert judge([0.1] * 5, 10.0, "lower", abs_floor=0.0).status == REGRESSION


def test_the_direction_counts() -> None:
    assert judge([100.0] * 8, 50.0, "higher", abs_floor=1.0).status == REGRESSION
    assert judge([100.0] * 8, 150.0, "higher", abs_floor=1.0).status == IMPROVED
    assert judge([100.0] * 8, 50.0, "lower", abs_floor=1.0).status == IMPROVED


def test_only_the_last_14_nights_count() -> None:
    history = [5.0] * 20 + [0.1] * 14  # an old bad stretch, then 14 good nights
    assert judge(history, 0.5, "lower", abs_floor=0.01).status == REGRESSION


def test_the_relative_floor_allows_five_percent() -> None:
    assert judge([10.0] * 8, 10.49, "lower", abs_floor=0.0).status == OK
    assert judge([10.0] * 8, 10.51, "lower", abs_floor=0.0).status == REGRESSION


def test_missing_values_are_skipped_and_a_missing_tonight_is_not_flagged() -> None:
    assert judge([0.1, None, float("nan")] * 3, 0.1, "lower", abs_floor=0.0).nights == 3
    assert not judge([0.1] * 8, None, "lower", abs_floor=0.0).flagged
