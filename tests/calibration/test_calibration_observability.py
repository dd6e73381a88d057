"""Observability of the 12-parameter model, the reduced single-axis model, and ``auto``."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.evaluation import parameter_errors, plane_heading_error_deg, rms
from bench.calibration.lm import calibrate_lm
from bench.calibration.observability import assess, describe_axis, rotation_axis
from bench.calibration.params import apply, pack, unpack
from bench.calibration.reduced import fit_planar
from bench.calibration.residuals import FieldResiduals
from bench.calibration.single_axis import detect
from bench.reference.samples import SampleSet
from reports.comparison import angle_error, noise_floor
from sim_drivers.datasets import full_attitude, single_axis_sweep
from sim_drivers.physics import SensorErrors

Z = np.array([0.0, 0.0, 1.0])


def run(data, method, **kw):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg, **kw)


def heading_rms(data, K, b):
    keep = ~data.disturbed
    B_est = apply(K, b, data.samples.m)[keep]
    return rms(plane_heading_error_deg(data.B_true[keep], B_est, data.rotation_axis))


@pytest.fixture(scope="module")
def full():
    return full_attitude(1200, seed=2)


@pytest.fixture(scope="module")
def sweep():
    return single_axis_sweep(1200, seed=2)


@pytest.fixture(scope="module")
def magnet_sweep():
    return single_axis_sweep(1200, seed=3, magnet_moves=4)


# --- the plane of the readings ----------------------------------------------------------

def test_rotation_axis_finds_sensor_z_on_the_sweep(sweep):
    axis = rotation_axis(sweep.samples.m)
    assert axis is not None
    assert np.linalg.norm(axis) == pytest.approx(1.0)
    assert axis[2] > 0.99  # z, sign chosen so the largest component is positive
    assert describe_axis(axis) == "sensor z"


def test_rotation_axis_is_none_on_full_attitude(full):
    assert rotation_axis(full.samples.m) is None


def test_rotation_axis_survives_a_magnet(magnet_sweep):
    axis = rotation_axis(magnet_sweep.samples.m)
    assert axis is not None and axis[2] > 0.99


def test_rotation_axis_other_axes():
    rng = np.random.default_rng(0)
    th = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    circle = np.column_stack([np.full_like(th, 5.0), 30 * np.cos(th), 30 * np.sin(th)])
    circle += rng.normal(0.0, 0.05, circle.shape)
    axis = rotation_axis(circle + np.array([10.0, -3.0, 2.0]))
    assert axis is not None and axis[0] > 0.999
    assert describe_axis(axis) == "sensor x"
    assert describe_axis(np.array([0.6, 0.0, 0.8])).startswith("axis (")


# --- observability ----------------------------------------------------------------------

def test_full_attitude_is_identifiable(full):
    res = run(full, "lm")
    obs = res.observability
    assert obs.identifiable is True
    assert obs.rank == 12
    assert obs.unobservable == []
    assert obs.rotation_axis is None
    assert 1.0 <= obs.condition < 100.0


def test_single_axis_sweep_is_not_identifiable(sweep):
    res = run(sweep, "lm")
    obs = res.observability
    assert obs.identifiable is False
    assert obs.rank < 12
    text = " ".join(obs.unobservable)
    assert "one axis" in text and "sensor z" in text
    assert any(s.startswith("not determined:") for s in obs.unobservable)
    # lm fits the sub-model there (issue 20): the heading plane is what is identified
    assert res.model == "planar" and obs.identified == "heading-plane"
    # the symptom the domain notes warn about, of the full model: a tiny magnitude error,
    # offsets far off
    full_fit = calibrate_lm(sweep.samples.g, sweep.samples.m, sweep.field_uT, sweep.dip_deg)
    K, b = unpack(full_fit.theta)
    assert np.sqrt(np.mean((np.linalg.norm(apply(K, b, sweep.samples.m), axis=1)
                            - sweep.field_uT) ** 2)) < 0.2
    assert np.max(np.abs(b - sweep.truth.b)) > 20.0


def test_assess_at_the_truth_of_a_sweep_is_still_not_identifiable(sweep):
    res = FieldResiduals(sweep.samples.g, sweep.samples.m, sweep.field_uT, sweep.dip_deg)
    obs = assess(res, pack(sweep.truth.K, sweep.truth.b), noise_uT=0.05)
    assert not obs.identifiable and obs.rank < 12
    assert "sensor z" in " ".join(obs.unobservable)


def test_observability_names_the_lost_parameters(sweep):
    res = FieldResiduals(sweep.samples.g, sweep.samples.m, sweep.field_uT, sweep.dip_deg)
    obs = assess(res, pack(sweep.truth.K, sweep.truth.b), noise_uT=0.05)
    lost = " ".join(s for s in obs.unobservable if s.startswith("not determined"))
    assert "bz" in lost and "K33" in lost  # axial offset and axial scale


def two_sweeps(n_flat, n_tilted, tilt_deg=60.0):
    """A plan of two azimuth sweeps: vertical, then tilted; the pair identifies all 12."""
    flat = single_axis_sweep(n_flat, seed=1)
    tilted = single_axis_sweep(n_tilted, seed=2, inclination_deg=tilt_deg)
    g = np.vstack([flat.samples.g, tilted.samples.g])
    m = np.vstack([flat.samples.m, tilted.samples.m])
    return SampleSet(np.arange(len(m)) / 20.0, g, m), flat


def test_two_sweeps_at_two_tilts_fix_all_but_the_mirror():
    """Two tilts without a roll: rank 12, but gravity stays in the x–z plane, so K and
    its mirror fit equally: det K > 0 is assumed and the ambiguity reported."""
    samples, flat = two_sweeps(700, 300)
    assert rotation_axis(samples.m) is None
    res = calibrate(samples, "auto", field_uT=flat.field_uT, dip_deg=flat.dip_deg)
    assert res.model == "full" and res.observability.rank == 12
    assert res.observability.identifiable is False
    assert any(s.startswith("handedness") for s in res.observability.unobservable)
    k_err, b_err = parameter_errors(res.K, res.b, flat.truth.K, flat.truth.b)
    assert k_err < 0.005 and b_err < 0.1


def test_a_short_tilted_sweep_is_not_mistaken_for_a_disturbance():
    samples, flat = two_sweeps(900, 100)
    res = calibrate(samples, "auto", field_uT=flat.field_uT, dip_deg=flat.dip_deg)
    assert res.model == "full"
    k_err, b_err = parameter_errors(res.K, res.b, flat.truth.K, flat.truth.b)
    assert k_err < 0.005 and b_err < 0.1


# --- the reduced single-axis model ------------------------------------------------------

def test_fit_planar_is_exact_up_to_the_heading_reference_on_noise_free_data():
    truth = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
    d = single_axis_sweep(600, seed=0, truth=truth)
    single = detect(d.samples.m, d.samples.g)
    fit = fit_planar(d.samples.g, d.samples.m, single, d.field_uT, d.dip_deg)
    assert fit.evaluations > 0
    assert np.max(np.abs(fit.residual)) < 1e-9
    err = plane_heading_error_deg(d.B_true, apply(*unpack(fit.theta), d.samples.m), Z)
    # what is left is one constant angle (the in-plane rotation is not identifiable)
    assert np.std(err) < 1e-9
    assert abs(np.mean(err)) < 0.1
    assert fit.handedness_from_data is False  # a sweep about gravity: det K > 0 assumed
    assert np.linalg.det(unpack(fit.theta)[0]) > 0


def test_auto_on_the_sweep_fits_the_planar_model(sweep):
    res = run(sweep, "auto")
    assert res.model == "planar"
    assert res.observability.identifiable is False
    assert res.observability.rank < 12
    assert any("sub-model" in n for n in res.notes)
    assert heading_rms(sweep, res.K, res.b) <= 0.3
    assert heading_rms(sweep, np.eye(3), np.zeros(3)) > 20.0
    assert heading_rms(sweep, res.K, res.b) < 2.0 * noise_floor(sweep)


@pytest.mark.parametrize("seed", [0, 5])
def test_auto_on_other_sweeps(seed):
    d = single_axis_sweep(1200, seed=seed)
    res = run(d, "auto")
    assert res.model == "planar"
    assert heading_rms(d, res.K, res.b) <= 0.3


def test_auto_with_a_magnet_reweights_and_keeps_the_heading(magnet_sweep):
    res = run(magnet_sweep, "auto")
    assert res.model == "planar"
    assert any("robust re-weighting" in n for n in res.notes)
    assert heading_rms(magnet_sweep, res.K, res.b) <= 0.35
    assert heading_rms(magnet_sweep, np.eye(3), np.zeros(3)) > 20.0


def test_robust_reweighting_finds_the_disturbed_stretches(magnet_sweep):
    note = next(n for n in run(magnet_sweep, "auto").notes if "robust re-weighting" in n)
    flagged = int(note.split("robust re-weighting: ")[1].split(" samples")[0])
    truly = int(magnet_sweep.disturbed.sum())
    assert 0.8 * truly <= flagged <= 1.5 * truly


@pytest.mark.parametrize("seed", [1, 5])
def test_auto_with_a_magnet_on_other_seeds(seed):
    d = single_axis_sweep(1200, seed=seed, magnet_moves=4)
    res = run(d, "auto")
    assert res.model == "planar"
    assert heading_rms(d, res.K, res.b) <= 0.35


def test_auto_on_a_clean_sweep_does_not_reweight(sweep):
    assert not any("robust" in n for n in run(sweep, "auto").notes)


# --- auto on full attitude --------------------------------------------------------------

def test_auto_on_full_attitude_matches_lm(full):
    auto, lm = run(full, "auto"), run(full, "lm")
    assert auto.model == "full" and lm.model == "full"
    assert auto.observability.identifiable
    np.testing.assert_allclose(auto.K, lm.K, rtol=0, atol=1e-8)
    np.testing.assert_allclose(auto.b, lm.b, rtol=0, atol=1e-6)
    assert auto.notes == []


@pytest.mark.parametrize("method", ["lm", "auto"])
def test_azimuth_error_at_the_noise_floor(full, method):
    res = run(full, method)
    floor = noise_floor(full)
    assert 0.0 < floor < 0.5
    assert angle_error(full, res.K, res.b) <= 1.1 * floor
    assert angle_error(full, np.eye(3), np.zeros(3)) > 10 * floor
