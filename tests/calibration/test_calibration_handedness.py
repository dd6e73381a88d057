"""Handedness and mirrors (issue 9, item 2).

Dual-axis sweeps without a roll re-clamp keep gravity in the sensor x–z plane, and then
K and diag(1, −1, 1)·K fit equally well.  Rule: where gravity directions are not
coplanar keep the sign the data give (det K < 0: warning); where they are, det K > 0,
said so, and the ambiguity in ``observability.unobservable``.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.handedness import mirror_normal, resolve
from bench.calibration.objective import PaperObjective
from bench.calibration.params import pack
from bench.reference.samples import SampleSet, load_csv, save_csv
from reports.comparison import angle_error, noise_floor
from sim_drivers.datasets import dual_axis_sweeps, full_attitude

METHODS = ("pso", "so", "iso", "lm", "auto")
SEEDS = (0, 1, 2, 3, 4)


def unit(g):
    return g / np.linalg.norm(g, axis=1, keepdims=True)


@pytest.fixture(scope="module", params=SEEDS)
def no_roll(request):
    return request.param, dual_axis_sweeps(300, seed=request.param)


def run(data, method, seed=0):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                     seed=seed)


def test_no_roll_gravity_is_coplanar(no_roll):
    _, data = no_roll
    w = mirror_normal(unit(data.samples.g))
    assert w is not None and abs(w[1]) > 0.999  # the sensor y axis


@pytest.mark.parametrize("method", METHODS)
def test_every_method_right_handed_without_roll(no_roll, method):
    seed, data = no_roll
    res = run(data, method, seed)
    assert np.linalg.det(res.K) > 0
    assert res.observability.identifiable is False
    assert any(s.startswith("handedness") for s in res.observability.unobservable)
    assert not any("left-handed" in w for w in res.warnings)


@pytest.mark.parametrize("method", ["auto", "lm"])
def test_azimuth_at_the_floor_without_roll(no_roll, method):
    """det > 0 alone proves nothing: the azimuth must be right too."""
    _, data = no_roll
    res = run(data, method)
    floor = noise_floor(data)
    assert 0.0 < floor < 0.5
    assert angle_error(data, res.K, res.b) <= 1.5 * floor


def test_the_mirror_fits_equally_and_the_rule_flips_it():
    data = dual_axis_sweeps(300, seed=1)
    K, b = data.truth.K, data.truth.b
    mirror = np.diag([1.0, -1.0, 1.0]) @ K
    objective = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    f = objective(np.vstack([pack(K, b), pack(mirror, b)]))
    assert f[1] == pytest.approx(f[0], rel=0.01)  # equal but for the accelerometer noise
    # the mirror is 90°-class wrong in azimuth, which is why it must not get through
    assert angle_error(data, mirror, b) > 20 * noise_floor(data)
    fixed, hand = resolve(mirror, unit(data.samples.g))
    assert hand.flipped and not hand.determined and hand.det_K > 0
    np.testing.assert_allclose(fixed, K, atol=1e-3)  # w is estimated from noisy gravity
    assert hand.notes() and hand.unobservable() and hand.warnings() == []


def test_a_roll_reclamp_fixes_handedness():
    a = dual_axis_sweeps(300, seed=5)
    b = dual_axis_sweeps(300, seed=6, roll_deg=90.0)
    samples = SampleSet(np.arange(2 * len(a.samples)) / 20.0,
                        np.vstack([a.samples.g, b.samples.g]),
                        np.vstack([a.samples.m, b.samples.m]))
    assert mirror_normal(unit(samples.g)) is None
    res = calibrate(samples, "auto", field_uT=a.field_uT, dip_deg=a.dip_deg)
    assert res.observability.identifiable is True
    assert res.observability.unobservable == [] and res.warnings == []
    assert np.linalg.det(res.K) > 0


@pytest.mark.parametrize("method", ["lm", "auto"])
def test_swapped_mx_my_csv_gives_left_handed_K_and_the_warning(tmp_path, method):
    data = full_attitude(1200, seed=7)
    swapped = SampleSet(data.samples.t_s, data.samples.g, data.samples.m[:, [1, 0, 2]])
    path = tmp_path / "swapped.csv"
    save_csv(swapped, path)
    samples = load_csv(path)
    res = calibrate(samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert np.linalg.det(res.K) < 0
    assert any("left-handed" in w and "swapped" in w for w in res.warnings)
    assert res.to_json()["warnings"] == res.warnings
    # the data determine it: no ambiguity is claimed, and the fit is at the floor
    assert not any(s.startswith("handedness") for s in res.observability.unobservable)
    np.testing.assert_allclose(res.K, data.truth.K[:, [1, 0, 2]], atol=0.005)
    assert res.metrics["field_error_rms_uT"] < 0.1


def test_right_handed_full_attitude_has_no_warning():
    data = full_attitude(1200, seed=7)
    res = run(data, "auto")
    assert np.linalg.det(res.K) > 0 and res.warnings == []
    assert res.observability.identifiable


def test_a_search_that_did_not_converge_is_a_warning():
    """SO in the paper's box on dual-axis sweeps without roll ends far from any fit
    (field error ~4 µT): said in observability, and a warning, so that nobody certifies
    it."""
    data = dual_axis_sweeps(300, seed=0)
    res = calibrate(data.samples, "so", field_uT=data.field_uT, dip_deg=data.dip_deg, seed=0,
                    search="paper")
    assert res.metrics["field_error_rms_uT"] > 1.0
    assert any(w.startswith("the solution does not fit the data") for w in res.warnings)
    good = run(data, "lm")
    assert not any("does not fit" in w for w in good.warnings)
