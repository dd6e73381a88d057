"""Temperature (issue 9, item 5): ``thermal`` = auto, off or linear.

Checks: a thermal scenario with known coefficients — slopes recovered within 10 %, the
azimuth back within 1.5× the floor (the floor: the true parameters *with* the true drift
on the same data); a bench-like 1–2 °C run: detected and noted, not fitted; no drift: not
detected.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.evaluation import azimuth_error_deg, rms
from bench.calibration.params import apply
from bench.calibration.thermal import MIN_SPAN_C
from bench.errors import UserInputError
from bench.reference.samples import SampleSet
from sim_drivers.datasets import single_axis_sweep, thermal_drift
from sim_drivers.physics import ThermalDrift

SEEDS = (1, 2, 3)


def run(data, method="auto", **kw):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg, **kw)


def azimuth_rms(data, res) -> float:
    m_ref = res.thermal.raw_at_reference(data.samples.m, data.samples.temp_c, res.b)
    return rms(azimuth_error_deg(data.samples.g, data.B_true, apply(res.K, res.b, m_ref)))


def floor(data) -> float:
    B = data.drift.field(data.truth, data.samples.m, data.samples.temp_c)
    return rms(azimuth_error_deg(data.samples.g, data.B_true, B))


@pytest.fixture(scope="module", params=SEEDS)
def chamber(request):
    """An 18 °C warm-up: enough span to determine the drift."""
    return thermal_drift(1200, seed=request.param)


@pytest.mark.parametrize("mode", ["auto", "linear"])
@pytest.mark.parametrize("method", ["auto", "lm"])
def test_slopes_recovered_and_azimuth_back_at_the_floor(chamber, mode, method):
    res = run(chamber, method, thermal=mode)
    th = res.thermal
    assert th.model == "linear" and th.detected is True
    assert th.span_c >= MIN_SPAN_C
    true_db = np.array(chamber.drift.offset_tc_uT_per_c)
    true_dk = -np.array(chamber.drift.scale_tc_per_c)  # k_T ≈ −s (see thermal.py)
    np.testing.assert_allclose(th.db_dT_uT_per_c, true_db, rtol=0.10)
    np.testing.assert_allclose(th.dk_dT_per_c, true_dk, rtol=0.10)
    assert azimuth_rms(chamber, res) <= 1.5 * floor(chamber)
    assert res.metrics["field_error_rms_uT"] < 0.06
    assert any(n.startswith("thermal model fitted") for n in res.notes)
    out = res.to_json()["thermal"]
    assert out["model"] == "linear" and len(out["db_dT_uT_per_c"]) == 3
    assert out["t_ref_c"] == pytest.approx(np.median(chamber.samples.temp_c))


def test_without_the_model_the_drift_costs_azimuth(chamber):
    res = run(chamber, thermal="off")
    assert res.thermal.model == "off" and res.thermal.detected is None
    assert azimuth_rms(chamber, res) > 2.0 * floor(chamber)
    assert res.thermal.span_c == pytest.approx(run(chamber).thermal.span_c)


def test_bench_span_is_detected_and_noted_not_fitted():
    """The residual tracking temp_c at many times the noise, over 1.5 °C: say so."""
    drift = ThermalDrift(ref_c=30.0, offset_tc_uT_per_c=(0.4, -0.3, 0.35),
                         scale_tc_per_c=(0.0, 0.0, 0.0))
    data = thermal_drift(1200, seed=4, drift=drift, start_c=29.0, set_c=30.5)
    res = run(data)
    th = res.thermal
    assert th.model == "off" and th.detected is True
    assert th.span_c < MIN_SPAN_C and th.range_c[1] - th.range_c[0] < 2.0
    note = next(n for n in res.notes if "track temp_c" in n)
    assert "no thermal model fitted" in note and "°C" in note
    assert res.to_json()["thermal"]["detected"] is True


def test_no_drift_is_not_detected():
    drift = ThermalDrift(offset_tc_uT_per_c=(0.0, 0.0, 0.0), scale_tc_per_c=(0.0, 0.0, 0.0))
    data = thermal_drift(1200, seed=5, drift=drift, start_c=29.0, set_c=30.5)
    res = run(data)
    assert res.thermal.detected is False and res.thermal.model == "off"
    assert any("do not track it" in n for n in res.notes)


def test_a_wide_span_without_drift_fits_coefficients_near_zero():
    drift = ThermalDrift(offset_tc_uT_per_c=(0.0, 0.0, 0.0), scale_tc_per_c=(0.0, 0.0, 0.0))
    data = thermal_drift(1200, seed=6, drift=drift)
    res = run(data)
    assert res.thermal.model == "linear" and res.thermal.detected is False
    assert np.max(np.abs(res.thermal.db_dT_uT_per_c)) < 0.005


def test_temperature_in_step_with_attitude_is_not_fitted():
    """A 20 °C ramp along one single-axis sweep: heading and temperature change together,
    and the sub-model has no thermal terms — detection only."""
    data = single_axis_sweep(1200, seed=2)
    s = data.samples
    samples = SampleSet(s.t_s, s.g, s.m, temp_c=np.linspace(20.0, 40.0, len(s.t_s)))
    res = calibrate(samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.model == "planar" and res.thermal.model == "off"
    assert res.thermal.detected is not None
    with pytest.raises(UserInputError, match="single-axis"):
        calibrate(samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg,
                  thermal="linear")


def test_no_temp_column():
    data = thermal_drift(300, seed=1)
    s = data.samples
    bare = SampleSet(s.t_s, s.g, s.m)
    res = calibrate(bare, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.thermal.to_dict() == {"model": "off", "t_ref_c": None, "db_dT_uT_per_c": None,
                                     "dk_dT_per_c": None, "detected": None, "span_c": None,
                                     "range_c": None}
    with pytest.raises(UserInputError, match="temp_c"):
        calibrate(bare, "lm", field_uT=data.field_uT, dip_deg=data.dip_deg, thermal="linear")


@pytest.mark.parametrize("method", ["pso", "so", "iso"])
def test_optimisers_detect_only(method):
    data = thermal_drift(600, seed=1)
    res = calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                    seed=0, population=10, iterations=30)
    assert res.thermal.model == "off" and res.thermal.detected is not None
    with pytest.raises(UserInputError, match="lm and auto"):
        calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                  thermal="linear")


def test_unknown_mode_is_a_user_error():
    data = thermal_drift(300, seed=1)
    with pytest.raises(UserInputError, match="--thermal"):
        run(data, thermal="quadratic")
