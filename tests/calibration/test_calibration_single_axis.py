"""Single-axis data from cross-coupled sensors (issue 9, item 1).

The heading plane is fixed by gravity (the physical rotation axis), not by the tilted
plane of the raw readings.  Checks: the paper's Table 2 K and 20 seeded random K
(|off-diagonal| ≤ 0.6, det > 0, cond ≤ 10) on a turntable sweep (sub vertical and
horizontal) and on a drilling spin: heading / toolface within 2× the noise floor of the
truth on the same data, with the constant heading reference removed (it is not
identifiable from one axis).
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.evaluation import plane_heading_error_deg
from bench.calibration.params import apply
from bench.calibration.reduced import fit_planar, plane_basis
from bench.calibration.single_axis import detect, gravity_axis, raw_plane
from reports.paper import SENSOR_B as PAPER_B
from reports.paper import SENSOR_K as PAPER_K
from sim_drivers.datasets import drilling_spin, full_attitude, single_axis_sweep
from sim_drivers.physics import SensorErrors

FLOOR_FACTOR = 2.0


def random_truth(rng: np.random.Generator) -> SensorErrors:
    """A random cross-coupled sensor: |off-diagonal| ≤ 0.6, det > 0, cond ≤ 10."""
    while True:
        K = rng.uniform(-0.6, 0.6, (3, 3))
        np.fill_diagonal(K, rng.uniform(0.7, 1.5, 3))
        if np.linalg.det(K) > 0 and np.linalg.cond(K) <= 10:
            return SensorErrors(K=K, b=rng.uniform(-50.0, 50.0, 3))


RANDOM_TRUTHS = [random_truth(np.random.default_rng(1000 + i)) for i in range(20)]


def centred_heading_rms(data, K, b) -> float:
    """RMS heading error in the plane normal to the true axis, its constant removed."""
    err = plane_heading_error_deg(data.B_true, apply(K, b, data.samples.m), data.rotation_axis)
    mean = np.degrees(np.angle(np.mean(np.exp(1j * np.radians(err)))))
    return float(np.sqrt(np.mean(((err - mean + 180.0) % 360.0 - 180.0) ** 2)))


def shapes(truth: SensorErrors, seed: int):
    return {
        "sweep, sub vertical": single_axis_sweep(1200, seed=seed, truth=truth),
        "sweep, sub horizontal": single_axis_sweep(1200, seed=seed, truth=truth,
                                                   inclination_deg=90.0),
        "drilling spin": drilling_spin(1200, seed=seed, truth=truth),
    }


def check_at_floor(data) -> tuple[float, float]:
    res = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.model == "planar"
    assert res.observability.identifiable is False
    assert np.linalg.det(res.K) > 0 and res.warnings == []
    got = centred_heading_rms(data, res.K, res.b)
    floor = centred_heading_rms(data, data.truth.K, data.truth.b)
    return got, floor


# --- the paper's K ------------------------------------------------------------------------

@pytest.mark.parametrize("shape", ["sweep, sub vertical", "sweep, sub horizontal",
                                   "drilling spin"])
def test_paper_K_heading_at_the_noise_floor(shape):
    data = shapes(SensorErrors(K=PAPER_K, b=PAPER_B), seed=4)[shape]
    got, floor = check_at_floor(data)
    assert 0.0 < floor < 0.5
    assert got <= FLOOR_FACTOR * floor, (shape, got, floor)
    # the old fit (axis from the tilted raw plane) was tens of degrees off: not so here
    assert centred_heading_rms(data, np.eye(3), np.zeros(3)) > 10 * floor


# --- 20 random cross-coupled sensors -----------------------------------------------------

@pytest.mark.parametrize("index", range(len(RANDOM_TRUTHS)))
def test_random_K_heading_at_the_noise_floor(index):
    for shape, data in shapes(RANDOM_TRUTHS[index], seed=index).items():
        got, floor = check_at_floor(data)
        assert got <= FLOOR_FACTOR * floor, (index, shape, got, floor)


def test_random_truths_are_what_the_check_asks_for():
    for t in RANDOM_TRUTHS:
        off = t.K[~np.eye(3, dtype=bool)]
        assert np.max(np.abs(off)) <= 0.6
        assert np.linalg.det(t.K) > 0 and np.linalg.cond(t.K) <= 10
    assert max(np.max(np.abs(t.K[~np.eye(3, dtype=bool)])) for t in RANDOM_TRUTHS) > 0.5


# --- the axis comes from gravity ---------------------------------------------------------

def test_axis_is_gravity_not_the_raw_plane_normal():
    data = single_axis_sweep(1200, seed=1, truth=SensorErrors(K=PAPER_K, b=PAPER_B))
    single = detect(data.samples.m, data.samples.g)
    assert single is not None and not single.gravity_turns
    assert single.axis @ data.rotation_axis > np.cos(np.radians(0.5))
    # the raw readings' plane is tilted by the cross-coupling: far more than the axis error
    tilt = np.degrees(np.arccos(abs(single.plane.normal @ data.rotation_axis)))
    assert tilt > 10.0


def test_spin_axis_from_the_gravity_circle():
    data = drilling_spin(1200, seed=2, truth=SensorErrors(K=PAPER_K, b=PAPER_B))
    g_unit = data.samples.g / np.linalg.norm(data.samples.g, axis=1, keepdims=True)
    axis, turns = gravity_axis(g_unit)
    assert turns and axis @ np.array([0.0, 0.0, 1.0]) > np.cos(np.radians(0.5))
    assert detect(data.samples.m, data.samples.g) is not None


def test_full_attitude_is_not_single_axis():
    data = full_attitude(600, seed=1)
    assert detect(data.samples.m, data.samples.g) is None
    assert gravity_axis(data.samples.g / 9.80665) is None


def test_raw_plane_needs_planar_readings():
    assert raw_plane(full_attitude(300, seed=0).samples.m) is None
    plane = raw_plane(single_axis_sweep(300, seed=0).samples.m)
    assert plane is not None
    np.testing.assert_allclose(np.cross(*plane.basis), plane.normal, atol=1e-12)


def test_plane_basis_is_right_handed_and_normal_to_the_axis():
    for axis in ([0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [0, 1.0, 0], [0.01, -0.013, 0.9998],
                 [0.3, 0.2, 0.9], [-0.7, 0.1, 0.1]):
        a = np.asarray(axis) / np.linalg.norm(axis)
        Q = plane_basis(np.asarray(axis))
        np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(Q) == pytest.approx(1.0)
        np.testing.assert_allclose(Q[2], a, atol=1e-12)
    # near a sensor axis, e1 and e2 are the other sensor axes (the paper's atan2(Bx, By))
    np.testing.assert_allclose(plane_basis(np.array([0.0, 0.0, 1.0])), np.eye(3), atol=1e-12)


# --- the reduced fit itself ---------------------------------------------------------------

def test_noise_free_fit_leaves_only_a_constant_heading_reference():
    truth = SensorErrors(K=PAPER_K, b=PAPER_B, mag_noise_uT=0.0, accel_noise_ms2=0.0)
    data = single_axis_sweep(600, seed=0, truth=truth, inclination_deg=90.0)
    single = detect(data.samples.m, data.samples.g)
    fit = fit_planar(data.samples.g, data.samples.m, single, data.field_uT, data.dip_deg)
    assert fit.evaluations > 0
    assert np.max(np.abs(fit.residual)) < 1e-8
    K, b = fit.theta[:9].reshape(3, 3), fit.theta[9:]
    assert centred_heading_rms(data, K, b) < 1e-6
    # the axial field is the expected F·sin(dip) along gravity (a sweep about gravity)
    B = apply(K, b, data.samples.m)
    g_unit = data.samples.g / np.linalg.norm(data.samples.g, axis=1, keepdims=True)
    dot = np.sum(B * g_unit, axis=1)
    np.testing.assert_allclose(dot, data.field_uT * np.sin(np.radians(data.dip_deg)),
                               atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(B, axis=1), data.field_uT, atol=1e-6)


def test_spin_handedness_comes_from_the_data():
    """A left-handed sensor (mx, my swapped) on a spin: the data say so — det K < 0,
    a warning, and the toolface still right."""
    data = drilling_spin(1200, seed=3, truth=SensorErrors(K=PAPER_K, b=PAPER_B))
    swap = [1, 0, 2]
    data.samples.m = data.samples.m[:, swap]
    swapped_K = data.truth.K[:, swap]
    res = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert res.model == "planar"
    assert np.linalg.det(res.K) < 0
    assert any("left-handed" in w for w in res.warnings)
    assert not any(s.startswith("handedness") for s in res.observability.unobservable)
    got = centred_heading_rms(data, res.K, res.b)
    floor = centred_heading_rms(data, swapped_K, data.truth.b[swap])
    assert got <= FLOOR_FACTOR * floor


def test_sweep_handedness_is_assumed_and_said():
    data = single_axis_sweep(1200, seed=3)
    res = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    assert np.linalg.det(res.K) > 0
    assert any(s.startswith("handedness") for s in res.observability.unobservable)
