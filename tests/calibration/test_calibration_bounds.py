"""The optimisers' search box comes from the data (issue 9, item 4).

With offsets beyond ±50 µT the paper's box pinned b at the bound (about 10° of azimuth)
silently.  Checks: an 80 µT offset gives no bound hit and the azimuth within 2× the
floor; the paper's box is still available and its hits are reported.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.bounds import HIT_FRACTION, search_box
from bench.calibration.params import PARAM_NAMES, pack, paper_bounds
from reports.comparison import angle_error, noise_floor
from sim_drivers.datasets import full_attitude
from sim_drivers.physics import SensorErrors

OFFSET_80 = SensorErrors(b=np.array([80.0, -21.0, 6.2]))


@pytest.fixture(scope="module")
def offset80():
    return full_attitude(1200, seed=2, truth=OFFSET_80)


def run(data, method, **kw):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                     seed=1, **kw)


@pytest.mark.parametrize("method", ["pso", "so", "iso"])
def test_80_uT_offset_no_bound_hit(offset80, method):
    res = run(offset80, method)
    assert res.bound_hits == []
    assert not any("search box" in w for w in res.warnings)
    assert abs(res.b[0] - 80.0) < 0.5  # not pinned at 50


@pytest.mark.parametrize("method", ["lm", "auto"])
def test_80_uT_offset_azimuth_within_2x_the_floor(offset80, method):
    res = run(offset80, method)
    floor = noise_floor(offset80)
    assert angle_error(offset80, res.K, res.b) <= 2.0 * floor, method


@pytest.mark.parametrize("method", ["pso", "so", "iso"])
def test_80_uT_offset_optimisers_are_no_longer_pinned(offset80, method):
    """Pinned at the paper's bound they were ~500× the floor; in the data's box they are
    within a few times it (a 20 × 600 metaheuristic does not promise the floor)."""
    res = run(offset80, method)
    assert angle_error(offset80, res.K, res.b) <= 5.0 * noise_floor(offset80), method


@pytest.mark.parametrize("method", ["pso", "iso"])
def test_the_paper_box_pins_b_and_says_so(offset80, method):
    res = run(offset80, method, search="paper")
    assert "bx" in res.bound_hits
    assert any("bx" in w and "search box" in w for w in res.warnings)
    assert res.to_json()["bound_hits"] == res.bound_hits
    assert angle_error(offset80, res.K, res.b) > 20 * noise_floor(offset80)


def test_data_box_holds_the_truth_for_large_offsets_and_cross_coupling():
    rng = np.random.default_rng(3)
    for _ in range(20):
        K = rng.uniform(-0.5, 0.5, (3, 3))
        np.fill_diagonal(K, rng.uniform(0.7, 1.5, 3))
        if np.linalg.det(K) <= 0 or np.linalg.cond(K) > 10:
            continue
        truth = SensorErrors(K=K, b=rng.uniform(-300.0, 300.0, 3))
        data = full_attitude(600, seed=int(rng.integers(1000)), truth=truth)
        box = search_box(data.samples.m, data.field_uT)
        assert box.source == "data"
        theta = pack(truth.K, truth.b)
        width = box.ub - box.lb
        # inside, and away from the bounds by more than the hit margin
        assert np.all(theta - box.lb > HIT_FRACTION * width)
        assert np.all(box.ub - theta > HIT_FRACTION * width)


def test_hits_are_named():
    lb, ub = paper_bounds()
    box = search_box(np.zeros((3, 3)), 50.0, "paper")
    theta = np.zeros(12)
    theta[1] = ub[1] - 0.001
    theta[9] = lb[9]
    assert box.hits(theta) == [PARAM_NAMES[1], PARAM_NAMES[9]]


def test_the_box_is_centred_for_the_optimisers(offset80):
    """SO's practice step drifts unless the box is centred on 0: the optimisers search the
    offset relative to the ellipsoid's centre."""
    box = search_box(offset80.samples.m, offset80.field_uT)
    np.testing.assert_allclose(box.centre[:9], 0.0)
    assert abs(box.centre[9] - 80.0) < 1.0
