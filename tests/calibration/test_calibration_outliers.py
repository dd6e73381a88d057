"""Gross outliers (issue 9, item 3): removed before any method runs, noted, result at
the floor.  Outliers of 3×, 10× and 10⁶× the field, alone and in clusters of 5, at the
start and at the end of the data, on full-attitude data and on a single-axis sweep, with
the default sensor and with the paper's Table 2 K."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.evaluation import azimuth_error_deg, plane_heading_error_deg, rms
from bench.calibration.params import apply
from bench.calibration.screening import GROSS_FRACTION, RESIDUAL_FACTOR, screen
from bench.errors import UserInputError
from bench.reference.samples import SampleSet
from reports.paper import SENSOR_B, SENSOR_K
from sim_drivers.datasets import full_attitude, single_axis_sweep
from sim_drivers.physics import SensorErrors

PAPER = SensorErrors(K=SENSOR_K, b=SENSOR_B)
SCALES = (3.0, 10.0, 1e6)
N = 400


def spoil(data, scale: float, where: str, count: int, seed: int = 0):
    """Replace ``count`` consecutive readings by vectors of ``scale`` × F."""
    rng = np.random.default_rng(seed)
    s = data.samples
    m = s.m.copy()
    idx = np.arange(count) if where == "start" else np.arange(len(m) - count, len(m))
    u = rng.normal(size=(count, 3))
    m[idx] = scale * data.field_uT * u / np.linalg.norm(u, axis=1, keepdims=True)
    return SampleSet(s.t_s, s.g, m, s.temp_c, s.outer_deg, s.inner_deg), idx


def angle_rms(data, K, b, keep) -> float:
    B = apply(K, b, data.samples.m)[keep]
    if data.rotation_axis is None:
        return rms(azimuth_error_deg(data.samples.g[keep], data.B_true[keep], B))
    err = plane_heading_error_deg(data.B_true[keep], B, data.rotation_axis)
    return rms(err - np.mean(err))


DATA = {
    ("full", "default"): full_attitude(N, seed=1),
    ("full", "paper K"): full_attitude(N, seed=1, truth=PAPER),
    ("sweep", "default"): single_axis_sweep(N, seed=1),
    ("sweep", "paper K"): single_axis_sweep(N, seed=1, truth=PAPER),
}


@pytest.mark.parametrize("key", list(DATA), ids=lambda k: " ".join(k))
@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("count", [1, 5])
@pytest.mark.parametrize("where", ["start", "end"])
def test_outliers_removed_noted_and_result_at_the_floor(key, scale, count, where):
    data = DATA[key]
    samples, idx = spoil(data, scale, where, count)
    res = calibrate(samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.outliers.count == count
    np.testing.assert_array_equal(res.outliers.t_s, data.samples.t_s[idx])
    expected = "range" if scale == 1e6 else None
    assert all(r == expected for r in res.outliers.reason) if expected else \
        set(res.outliers.reason) <= {"distance", "residual"}
    assert any(n.startswith(f"removed {count} outlier") for n in res.notes)
    keep = np.ones(len(samples), bool)
    keep[idx] = False
    floor = angle_rms(data, data.truth.K, data.truth.b, keep)
    assert angle_rms(data, res.K, res.b, keep) <= 1.5 * floor
    assert res.metrics["samples"] == len(samples) - count
    assert res.metrics["field_error_rms_uT"] < 0.1  # the noise is 0.05 µT (× |K| ≤ 2)
    assert res.to_json()["outliers"] == {"count": count,
                                         "t_s": list(data.samples.t_s[idx]),
                                         "reason": list(res.outliers.reason)}


def test_the_issue_case_one_huge_sample_among_400():
    """1 × 10⁶ µT among 400 took the field error from 0.051 to 14.7 µT with exit 0."""
    data = DATA[("full", "default")]
    samples, _ = spoil(data, 1e6 / data.field_uT, "start", 1)
    for method in ("auto", "lm", "iso"):
        res = calibrate(samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg, seed=0)
        assert res.outliers.count == 1 and res.outliers.reason == ["range"]
    res = calibrate(samples, "lm", field_uT=data.field_uT, dip_deg=data.dip_deg,
                    robust_loss="soft_l1")
    assert res.metrics["field_error_rms_uT"] < 0.06


@pytest.mark.parametrize("method", ["pso", "so", "iso", "lm"])
def test_every_method_fits_the_clean_samples_only(method):
    """After screening, a method sees exactly the clean samples: the same answer as on
    data that never had the outliers."""
    data = DATA[("full", "default")]
    samples, idx = spoil(data, 10.0, "end", 5)
    keep = np.ones(len(samples), bool)
    keep[idx] = False
    kw = dict(field_uT=data.field_uT, dip_deg=data.dip_deg, seed=4, population=10,
              iterations=40)
    spoiled = calibrate(samples, method, **kw)
    clean = calibrate(data.samples.subset(keep), method, **kw)
    np.testing.assert_allclose(spoiled.K, clean.K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(spoiled.b, clean.b, rtol=0, atol=1e-10)
    assert spoiled.outliers.count == 5 and clean.outliers.count == 0


def test_a_moved_magnet_is_a_disturbance_not_an_outlier():
    data = single_axis_sweep(1200, seed=3, magnet_moves=4)
    res = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.outliers.count == 0
    assert any("robust re-weighting" in n for n in res.notes)


def test_the_gate_is_stated():
    data = DATA[("full", "default")]
    samples, _ = spoil(data, 3.0, "start", 1)
    _, outliers = screen(samples, data.field_uT, data.dip_deg)
    assert outliers.threshold_uT == pytest.approx(GROSS_FRACTION * data.field_uT)
    note = outliers.note()
    assert f"{RESIDUAL_FACTOR:g}× the robust spread" in note and f"{GROSS_FRACTION:g}× F" in note


def test_clean_data_lose_nothing():
    for data in DATA.values():
        kept, outliers = screen(data.samples, data.field_uT, data.dip_deg)
        assert outliers.count == 0 and kept is data.samples


def test_saturated_and_accelerometer_overrange_samples_are_range_outliers():
    data = full_attitude(200, seed=2)
    s = data.samples
    m, g = s.m.copy(), s.g.copy()
    m[10, 1] = 1000.0  # clipped at the rail: not a reading
    g[20, 2] = 100.0  # beyond ±8 g
    res = calibrate(SampleSet(s.t_s, g, m), "lm", field_uT=data.field_uT,
                    dip_deg=data.dip_deg)
    assert res.outliers.reason == ["range", "range"]
    assert res.outliers.t_s == [float(s.t_s[10]), float(s.t_s[20])]


def test_too_few_samples_left_is_a_user_error():
    data = full_attitude(40, seed=2)
    s = data.samples
    m = s.m.copy()
    m[:15] = 5000.0
    with pytest.raises(UserInputError, match="remain after removing 15 outliers"):
        calibrate(SampleSet(s.t_s, s.g, m), "auto", field_uT=data.field_uT,
                  dip_deg=data.dip_deg)


def test_many_outliers_give_a_warning():
    data = full_attitude(400, seed=2)
    s = data.samples
    m = s.m.copy()
    m[::10] = 2000.0  # 10 % of the samples
    res = calibrate(SampleSet(s.t_s, s.g, m), "auto", field_uT=data.field_uT,
                    dip_deg=data.dip_deg)
    assert res.outliers.count == 40
    assert any("were outliers" in w for w in res.warnings)
