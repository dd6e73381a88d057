"""Issue 20's checks for ``--search data`` (slow): 30 coupled sensors × 4 shapes × pso, so,
iso at 20 × 600 against the floor of the same data, and lm on one-axis data.

The paper's search is in ``test_optimizer_shapes_paper.py``: a file to an xdist worker,
so the two sweeps run side by side.
"""

from __future__ import annotations

import pytest
from helpers.optimizer_shapes import OPTIMISERS, SENSORS, scores

from sim_drivers.coupled import ONE_AXIS, score


@pytest.fixture(scope="module")
def scores_data():
    return scores("data")


@pytest.mark.slow
def test_every_one_axis_case_is_within_twice_the_floor(scores_data):
    worst = max((r for r in scores_data if r.shape in ONE_AXIS), key=lambda r: r.ratio)
    assert worst.ratio <= 2.0, worst
    assert all(r.model == "planar" for r in scores_data if r.shape in ONE_AXIS)


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["stations", "full"])
@pytest.mark.parametrize("method", OPTIMISERS)
def test_stations_and_full_attitude_reach_the_floor(scores_data, shape, method):
    rows = [r for r in scores_data if r.shape == shape and r.method == method]
    assert len(rows) == SENSORS
    within = sum(r.ratio <= 1.5 for r in rows)
    assert within >= 27, sorted(round(r.ratio, 2) for r in rows)


@pytest.mark.slow
def test_no_silent_miss_in_the_data_search(scores_data):
    assert [r for r in scores_data if r.silent_miss] == []


@pytest.mark.slow
def test_lm_on_one_axis_data_fits_the_planar_model_at_the_floor():
    for shape in ONE_AXIS:
        for sensor in range(SENSORS):
            r = score(shape, sensor, "lm")
            assert r.model == "planar" and r.identified == "heading-plane"
            assert r.ratio <= 2.0, r
