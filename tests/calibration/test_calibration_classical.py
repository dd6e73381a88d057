"""The classical baseline: closed-form ellipsoid start, then Levenberg–Marquardt."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from bench.calibration import calibrate
from bench.calibration import lm as classical
from bench.calibration.ellipsoid import EllipsoidFitError, fit_ellipsoid, initial_guess
from bench.calibration.evaluation import parameter_errors, plane_heading_error_deg
from bench.calibration.params import apply, pack, unpack
from bench.calibration.residuals import FieldResiduals
from sim_drivers.datasets import full_attitude, single_axis_sweep
from sim_drivers.physics import SensorErrors

NOISE_FREE = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)


def unit_sphere(n, rng):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def full():
    return full_attitude(1200, seed=4)


# --- ellipsoid fit ----------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1])
def test_fit_ellipsoid_recovers_centre_and_shape(seed):
    rng = np.random.default_rng(seed)
    L = np.array([[38.0, 4.0, -2.5], [1.5, 52.0, 3.0], [-3.0, 2.0, 45.0]])
    centre = np.array([14.0, -21.0, 6.2]) * (1 + seed)
    m = centre + unit_sphere(500, rng) @ L.T
    b, M = fit_ellipsoid(m)
    np.testing.assert_allclose(b, centre, rtol=0, atol=1e-8)
    np.testing.assert_allclose(M, np.linalg.inv(L @ L.T), rtol=1e-8)
    d = m - b
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", d, M, d), 1.0, rtol=1e-10)


def test_fit_ellipsoid_on_a_sphere_far_from_the_origin():
    """Large offsets relative to the radius (the input is rescaled before the fit)."""
    rng = np.random.default_rng(2)
    centre = np.array([900.0, -700.0, 400.0])
    m = centre + 50.0 * unit_sphere(300, rng)
    b, M = fit_ellipsoid(m)
    np.testing.assert_allclose(b, centre, atol=1e-6)
    np.testing.assert_allclose(M * 2500.0, np.eye(3), rtol=0, atol=1e-6)


def test_initial_guess_on_noise_free_full_attitude():
    """Ellipsoid fit + dot-product rotation give K including the misalignment rotation."""
    d = full_attitude(600, seed=1, truth=NOISE_FREE)
    K, b = initial_guess(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    assert np.max(np.abs(K - NOISE_FREE.K)) < 1e-3
    assert np.max(np.abs(b - NOISE_FREE.b)) < 1e-3
    # the rotation part matters: the symmetric square root alone is off by the misalignment
    K_sym = d.field_uT * np.real(linalg.sqrtm(fit_ellipsoid(d.samples.m)[1]))
    assert np.max(np.abs(K_sym - NOISE_FREE.K)) > 1e-3


def test_initial_guess_on_noisy_data_is_close(full):
    K, b = initial_guess(full.samples.g, full.samples.m, full.field_uT, full.dip_deg)
    k_err, b_err = parameter_errors(K, b, full.truth.K, full.truth.b)
    assert k_err < 0.01 and b_err < 0.5


def test_fit_ellipsoid_rejects_noise_free_planar_readings():
    """Readings on a circle (one-axis rotation) determine no ellipsoid."""
    d = single_axis_sweep(400, seed=0, truth=NOISE_FREE)
    with pytest.raises(EllipsoidFitError):
        fit_ellipsoid(d.samples.m)
    assert issubclass(EllipsoidFitError, ValueError)


def test_start_point_falls_back_to_the_mean_on_planar_readings():
    d = single_axis_sweep(400, seed=0, truth=NOISE_FREE)
    theta, start = classical.start_point(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    assert start == "mean"
    K, b = unpack(theta)
    np.testing.assert_array_equal(K, np.eye(3))
    np.testing.assert_allclose(b, d.samples.m.mean(axis=0))


def test_start_point_uses_the_ellipsoid_on_full_attitude(full):
    theta, start = classical.start_point(full.samples.g, full.samples.m, full.field_uT,
                                         full.dip_deg)
    assert start == "ellipsoid"
    k_err, b_err = parameter_errors(*unpack(theta), full.truth.K, full.truth.b)
    assert k_err < 0.01 and b_err < 0.5


def test_lm_on_noise_free_planar_data_fits_the_sub_model():
    """The contract on one-axis data: no silent garbage from ``lm``; it fits the sub-model
    ``auto`` fits (issue 20), exact on noise-free data up to the heading reference."""
    d = single_axis_sweep(400, seed=0, truth=NOISE_FREE)
    res = calibrate(d.samples, "lm", field_uT=d.field_uT, dip_deg=d.dip_deg)
    assert res.model == "planar" and res.observability.identified == "heading-plane"
    assert not res.observability.identifiable
    err = plane_heading_error_deg(d.B_true, apply(res.K, res.b, d.samples.m),
                                  d.rotation_axis)
    assert np.ptp(err) < 1e-3


# --- Levenberg–Marquardt ----------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 4])
def test_lm_recovers_the_truth_on_full_attitude(seed):
    d = full_attitude(1200, seed=seed)
    res = calibrate(d.samples, "lm", field_uT=d.field_uT, dip_deg=d.dip_deg)
    k_err, b_err = parameter_errors(res.K, res.b, d.truth.K, d.truth.b)
    assert k_err < 0.005
    assert b_err < 0.1
    assert res.method == "lm" and res.model == "full"
    assert res.notes == []
    # the residual is the sensor noise (0.05 µT), not more
    assert res.metrics["field_error_rms_uT"] < 0.06
    assert res.metrics["dip_error_rms_deg"] < 0.1
    assert res.evaluations > 0


def test_lm_from_a_poor_start_still_converges(full):
    res = FieldResiduals(full.samples.g, full.samples.m, full.field_uT, full.dip_deg)
    theta0 = pack(np.eye(3), full.samples.m.mean(axis=0))
    fit = classical.fit_lm(res, theta0)
    assert fit.success and fit.start == "given"
    k_err, b_err = parameter_errors(*unpack(fit.theta), full.truth.K, full.truth.b)
    assert k_err < 0.005 and b_err < 0.1


@pytest.mark.parametrize("loss", ["cauchy", "soft_l1"])
def test_robust_lm_on_clean_data_matches_the_truth(full, loss):
    res = calibrate(full.samples, "lm", field_uT=full.field_uT, dip_deg=full.dip_deg,
                    robust_loss=loss)
    k_err, b_err = parameter_errors(res.K, res.b, full.truth.K, full.truth.b)
    assert k_err < 0.005 and b_err < 0.1


def test_robust_lm_resists_a_disturbed_stretch():
    d = full_attitude(1200, seed=6)
    m = d.samples.m.copy()
    m[300:360] += np.array([4.0, -3.0, 5.0])  # a magnet near the sensor for 3 s
    g = d.samples.g
    plain = classical.calibrate_lm(g, m, d.field_uT, d.dip_deg)
    robust = classical.calibrate_lm(g, m, d.field_uT, d.dip_deg, loss="cauchy")
    _, b_plain = parameter_errors(*unpack(plain.theta), d.truth.K, d.truth.b)
    _, b_robust = parameter_errors(*unpack(robust.theta), d.truth.K, d.truth.b)
    assert b_robust < 0.1
    assert b_robust < 0.5 * b_plain


def test_robust_scale_is_mad_based():
    rng = np.random.default_rng(0)
    r = rng.normal(0.0, 0.2, 20000)
    r[:500] += 50.0  # outliers do not move it
    assert classical.robust_scale(r) == pytest.approx(2.5 * 0.2, rel=0.05)
    assert classical.robust_scale(np.zeros(10)) == pytest.approx(2.5 * 0.01)


# --- residuals and their Jacobian -------------------------------------------------------

def test_residuals_vanish_at_the_truth_on_noise_free_data():
    d = full_attitude(300, seed=2, truth=NOISE_FREE)
    res = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    r = res(pack(NOISE_FREE.K, NOISE_FREE.b))
    assert r.shape == (600,)
    assert np.max(np.abs(r)) < 1e-9


def test_residual_layout_magnitude_then_dot(full):
    res = FieldResiduals(full.samples.g, full.samples.m, full.field_uT, full.dip_deg)
    theta = pack(full.truth.K, full.truth.b + np.array([1.0, 0.0, 0.0]))
    r = res(theta)
    mag, dot = res.raw(theta)
    n = len(full.samples.m)
    np.testing.assert_array_equal(r[:n], mag)
    np.testing.assert_array_equal(r[n:], dot)
    B = (full.samples.m - unpack(theta)[1]) @ full.truth.K.T
    np.testing.assert_allclose(mag, np.linalg.norm(B, axis=1) - full.field_uT, rtol=1e-12)


def finite_difference_jacobian(f, theta, h):
    J = np.empty((len(f(theta)), len(theta)))
    for j in range(len(theta)):
        step = np.zeros_like(theta)
        step[j] = h[j]
        J[:, j] = (f(theta + step) - f(theta - step)) / (2 * h[j])
    return J


@pytest.mark.parametrize("weighted", [False, True])
def test_analytic_jacobian_matches_finite_differences(weighted):
    d = full_attitude(80, seed=3)
    rng = np.random.default_rng(3)
    weights = rng.uniform(0.2, 2.0, 80) if weighted else None
    res = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg, weights=weights,
                         dot_weight=0.7 if weighted else 1.0)
    theta = pack(d.truth.K + 0.03 * rng.normal(size=(3, 3)), d.truth.b + rng.normal(size=3))
    h = np.r_[[1e-6] * 9, [1e-4] * 3]
    J_fd = finite_difference_jacobian(res, theta, h)
    J = res.jacobian(theta)
    assert J.shape == (160, 12)
    np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(J_fd)))


def test_weights_scale_the_residuals():
    d = full_attitude(50, seed=8)
    w = np.linspace(0.0, 2.0, 50)
    plain = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    weighted = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg, weights=w)
    theta = pack(d.truth.K, d.truth.b)
    np.testing.assert_allclose(weighted(theta), plain(theta) * np.r_[np.sqrt(w), np.sqrt(w)])
