"""Noise-free data are a legitimate input, and no decision hangs on the sign of a rounding
error (issue 19).

Simulated data are exact: quantities that vanish in exact arithmetic (the ellipsoid fit's
eigenvalue, the penalty's null directions, the smallest singular value of a single-axis
Jacobian) come out as ±(a few ε × their scale), with a sign that depends on the CPU's
SIMD path and BLAS kernel.  Each check below is also run on the same data moved by one
ulp up or down in every reading — what a different rounding does — and must give the
same verdict: that is the property a fresh clone on any x86-64 machine relies on.

Tolerances: exact data are recovered to ~1e-12 relative (rounding times the condition of
the problem, ≤ 1e3 here); the tests ask 1e-9 of parameters and 1e-9·N·F² of a zero
objective.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.bounds import search_box
from bench.calibration.ellipsoid import EllipsoidFitError, fit_ellipsoid, semi_axes
from bench.calibration.evaluation import parameter_errors
from bench.calibration.numerics import canonical_sign, dominant_index, null_dimension
from bench.calibration.objective import PaperObjective
from bench.calibration.observability import assess
from bench.calibration.params import pack
from bench.calibration.reduced import plane_basis
from bench.calibration.residuals import FieldResiduals
from bench.reference.samples import SampleSet
from sim_drivers.datasets import drilling_spin, full_attitude, single_axis_sweep
from sim_drivers.physics import SensorErrors

NOISE_FREE = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
ROUNDINGS = ("as computed", "one ulp up", "one ulp down")


def rounded(x: np.ndarray, how: str) -> np.ndarray:
    """x as a different rounding could have left it: every entry moved by one ulp."""
    if how == "one ulp up":
        return np.nextafter(x, np.inf)
    if how == "one ulp down":
        return np.nextafter(x, -np.inf)
    return x


def sphere(n: int, centre, radius: float, seed: int = 0) -> np.ndarray:
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return np.asarray(centre) + radius * u / np.linalg.norm(u, axis=1, keepdims=True)


def with_m(samples: SampleSet, m: np.ndarray) -> SampleSet:
    return SampleSet(samples.t_s, samples.g, m)


# --- the ellipsoid fit ------------------------------------------------------------------

@pytest.mark.parametrize("how", ROUNDINGS)
@pytest.mark.parametrize(("centre", "radius"), [
    ((900.0, -700.0, 400.0), 50.0),  # issue 19: failed on AVX2 ("no ellipsoid fits")
    ((0.0, 0.0, 0.0), 1.0),
    ((14.0, -21.0, 6.2), 52.84),
    ((-3.0e4, 2.0e4, 1.0e4), 45.0),  # offset 800× the radius
])
def test_the_exact_sphere_is_accepted(centre, radius, how):
    m = rounded(sphere(300, centre, radius, seed=2), how)
    b, M = fit_ellipsoid(m)
    scale = max(np.max(np.abs(centre)), radius)
    np.testing.assert_allclose(b, centre, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(M * radius**2, np.eye(3), rtol=0,
                               atol=1e-9 * (scale / radius) ** 2)
    np.testing.assert_allclose(semi_axes(M), radius, rtol=1e-9 * (scale / radius) ** 2)


@pytest.mark.parametrize("how", ROUNDINGS)
def test_the_exact_ellipsoid_is_accepted(how):
    L = np.array([[38.0, 4.0, -2.5], [1.5, 52.0, 3.0], [-3.0, 2.0, 45.0]])
    centre = np.array([140.0, -210.0, 62.0])
    u = sphere(500, (0.0, 0.0, 0.0), 1.0, seed=5)
    b, M = fit_ellipsoid(rounded(centre + u @ L.T, how))
    np.testing.assert_allclose(b, centre, rtol=0, atol=1e-9)
    np.testing.assert_allclose(M, np.linalg.inv(L @ L.T), rtol=1e-9)


@pytest.mark.parametrize("how", ROUNDINGS)
def test_planar_and_collinear_readings_are_degenerate(how):
    """A circle (quadrics through it: a 5-dimensional family) and a line (more) are
    refused with the message users see, whatever the rounding."""
    circle = single_axis_sweep(400, seed=0, truth=NOISE_FREE).samples.m
    t = np.linspace(-1.0, 1.0, 200)[:, None]
    line = np.array([10.0, -20.0, 5.0]) + t * np.array([30.0, 40.0, -12.0])
    for m in (circle, line):
        with pytest.raises(EllipsoidFitError, match="degenerate"):
            fit_ellipsoid(rounded(m, how))


def test_too_few_readings_are_degenerate():
    with pytest.raises(EllipsoidFitError, match="degenerate"):
        fit_ellipsoid(sphere(8, (1.0, 2.0, 3.0), 40.0))


def test_a_cylinder_is_not_an_ellipsoid():
    """Readings on a cylinder: one exact quadric, not closed; refused, not given a huge
    semi-axis by a rounding-positive eigenvalue."""
    rng = np.random.default_rng(3)
    phi, z = rng.uniform(0, 2 * np.pi, 300), rng.uniform(-40.0, 40.0, 300)
    m = np.column_stack([50.0 * np.cos(phi), 50.0 * np.sin(phi), z]) + [5.0, -3.0, 2.0]
    with pytest.raises(EllipsoidFitError):
        fit_ellipsoid(m)


def test_search_box_from_an_exact_sphere():
    centre = np.array([900.0, -700.0, 400.0])
    box = search_box(sphere(300, centre, 50.0, seed=2), field_uT=50.0)
    assert box.source == "data"
    np.testing.assert_allclose(box.centre[9:], centre, atol=1e-9 * 900)
    np.testing.assert_allclose(box.ub[9:] - box.centre[9:], 50.0, rtol=1e-9)


# --- calibrate() on noise-free data -----------------------------------------------------

@pytest.mark.parametrize("how", ROUNDINGS)
@pytest.mark.parametrize("method", ["lm", "auto"])
def test_full_attitude_noise_free(method, how):
    d = full_attitude(400, seed=5, truth=NOISE_FREE)
    res = calibrate(with_m(d.samples, rounded(d.samples.m, how)), method,
                    field_uT=d.field_uT, dip_deg=d.dip_deg)
    k_err, b_err = parameter_errors(res.K, res.b, NOISE_FREE.K, NOISE_FREE.b)
    assert k_err < 1e-9 and b_err < 1e-9 * 50
    assert res.model == "full" and res.notes == [] and res.warnings == []
    assert res.observability.identifiable and res.observability.rank == 12


@pytest.mark.parametrize("method", ["lm", "auto"])
def test_a_perfect_sensor_on_a_sphere(method):
    """K = I, an offset: the raw readings lie on a sphere of radius F."""
    truth = SensorErrors(K=np.eye(3), b=np.array([300.0, -200.0, 150.0]), mag_noise_uT=0.0,
                         accel_noise_ms2=0.0)
    d = full_attitude(300, seed=6, truth=truth)
    res = calibrate(d.samples, method, field_uT=d.field_uT, dip_deg=d.dip_deg)
    k_err, b_err = parameter_errors(res.K, res.b, truth.K, truth.b)
    assert k_err < 1e-9 and b_err < 1e-9 * 300
    assert res.notes == []


@pytest.mark.parametrize("how", ROUNDINGS)
@pytest.mark.parametrize("make", [single_axis_sweep, drilling_spin])
def test_auto_on_noise_free_one_axis_data(make, how):
    d = make(400, seed=0, truth=NOISE_FREE)
    res = calibrate(with_m(d.samples, rounded(d.samples.m, how)), "auto",
                    field_uT=d.field_uT, dip_deg=d.dip_deg)
    assert res.model == "planar"
    assert res.metrics["field_error_rms_uT"] < 1e-4  # the axial field is a prior, not a fit
    assert not res.observability.identifiable
    # exactly rank-deficient: an infinite condition (JSON null), not 1e17 or inf by BLAS
    assert res.observability.condition == np.inf
    assert res.observability.to_dict()["condition"] is None
    assert "sensor z" in " ".join(res.observability.unobservable)


@pytest.mark.parametrize("make", [single_axis_sweep, drilling_spin])
def test_lm_on_noise_free_one_axis_data_fits_the_planar_model(make):
    """Issue 20: every method fits the identifiable sub-model on one-axis data, lm too,
    and noise-free data are a legitimate input (issue 19): it succeeds at the truth."""
    d = make(400, seed=0, truth=NOISE_FREE)
    res = calibrate(d.samples, "lm", field_uT=d.field_uT, dip_deg=d.dip_deg)
    auto = calibrate(d.samples, "auto", field_uT=d.field_uT, dip_deg=d.dip_deg)
    assert res.model == "planar" and res.observability.identified == "heading-plane"
    assert not res.observability.identifiable
    assert res.metrics["field_error_rms_uT"] < 1e-4
    np.testing.assert_allclose(res.K, auto.K, atol=1e-6)
    np.testing.assert_allclose(res.b, auto.b, atol=1e-4)


# --- the objective's penalty root ---------------------------------------------------------

@pytest.mark.parametrize("how", ROUNDINGS)
def test_objective_vanishes_at_the_truth_whatever_the_rounding(how):
    d = full_attitude(400, seed=5, truth=NOISE_FREE)
    obj = PaperObjective(d.samples.g, rounded(d.samples.m, how), d.field_uT, d.dip_deg)
    theta = pack(NOISE_FREE.K, NOISE_FREE.b)
    scale = len(d.samples.m) * d.field_uT**2
    assert obj(theta)[0] < 1e-9 * scale
    assert obj._penalty_root.shape[0] == 12


def test_objective_penalty_root_on_fewer_samples_than_features():
    g = [[0.0, 0.0, 9.81], [3.1, -1.2, 9.2], [-9.0, 2.5, 2.8]]
    m = [[45.0, -30.0, 50.0], [-12.0, 20.0, 41.0], [30.5, 11.0, -22.0]]
    obj = PaperObjective(g, m, 52.84, 53.83)
    theta = pack(np.eye(3), np.zeros(3))
    np.testing.assert_allclose(obj(theta), obj.plain(theta), rtol=1e-12)


# --- observability and sign conventions -----------------------------------------------

def test_condition_is_infinite_on_an_exactly_singular_problem():
    d = single_axis_sweep(400, seed=0, truth=NOISE_FREE)
    res = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    for how in ROUNDINGS:
        res.m = rounded(d.samples.m, how)
        obs = assess(res, pack(NOISE_FREE.K, NOISE_FREE.b), noise_uT=0.05)
        assert obs.condition == np.inf and obs.rank < 12


def test_null_dimension_counts_against_a_relative_tolerance():
    assert null_dimension(np.array([1.0, 1e-3, 1e-14]), (1000, 3)) == 1
    assert null_dimension(np.array([1.0, 1e-3, 1e-10]), (1000, 3)) == 0
    assert null_dimension(np.array([0.0, 0.0]), (10, 2)) == 2
    assert null_dimension(np.array([2.0]), (10, 3)) == 2  # missing values are zero


def test_sign_convention_is_decided_by_a_margin_not_by_rounding():
    """(1, 1, 0)/√2 and (−1, 1, 0)/√2 with either component a rounding error larger: the
    first of the tied components decides, the same on every CPU."""
    h = np.sqrt(0.5)
    for a, b in ((h, h), (np.nextafter(h, 0), h), (h, np.nextafter(h, 0))):
        np.testing.assert_array_equal(canonical_sign(np.array([-a, -b, 0.0])), [a, b, 0.0])
        np.testing.assert_array_equal(canonical_sign(np.array([-a, b, 0.0])), [a, -b, 0.0])
        assert dominant_index(np.array([0.0, -a, b])) == 1
    np.testing.assert_array_equal(canonical_sign(np.array([0.1, -0.9, 0.3])), [-0.1, 0.9, -0.3])


def test_plane_basis_of_a_45_degree_axis_does_not_depend_on_rounding():
    h = np.sqrt(0.5)
    bases = [plane_basis(np.array([a, b, 0.0]))
             for a, b in ((h, h), (np.nextafter(h, 0), h), (h, np.nextafter(h, 0)))]
    for other in bases[1:]:
        np.testing.assert_allclose(other, bases[0], atol=1e-15)


@pytest.mark.parametrize("make", [single_axis_sweep, drilling_spin])
def test_the_lost_parameters_are_named_the_same_whatever_the_rounding(make):
    """On noise-free one-axis data the weak singular values are all at rounding level, so
    the SVD's basis of them is any rotation; the messages must not follow it."""
    d = make(400, seed=0, truth=NOISE_FREE)
    res = FieldResiduals(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    seen = []
    for how in ROUNDINGS:
        res.m = rounded(d.samples.m, how)
        obs = assess(res, pack(NOISE_FREE.K, NOISE_FREE.b), noise_uT=0.05)
        seen.append([s for s in obs.unobservable if s.startswith("not determined")])
    assert seen[0] and seen[1] == seen[0] and seen[2] == seen[0]
    assert "K33 + bz" in " ".join(seen[0]) or "bz + K33" in " ".join(seen[0])
