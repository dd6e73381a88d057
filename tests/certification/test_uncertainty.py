"""The verification stations' uncertainty budget (``bench.certification.uncertainty``) and the
station
arithmetic it shares with the verification pass (``bench.reference.stations``).

Every data set is simulated and seeded: a full-attitude calibration (400 samples) of the
simulator's default sub, then 12 stations (tilts 30/60/90°, outer 0/90/180/270°, 20 samples
each) recorded in a field with declination, as the bench's table would give them.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate
from bench.calibration.lm import calibrate_lm
from bench.calibration.params import pack
from bench.certification import uncertainty as unc
from bench.errors import UserInputError
from bench.geomag import ReferenceField
from bench.reference import survey
from bench.reference.stations import CHECKS, expected_attitude, station_errors
from sim_drivers.datasets import full_attitude, single_axis_sweep, verification_stations
from sim_drivers.physics import (
    STANDARD_GRAVITY,
    SensorErrors,
    body_to_earth,
    earth_field_ned,
    gravity_ned,
    to_body,
)

F_UT, DIP_DEG, DECL_DEG = 52.84, 53.83, -5.44
WMM_REFERENCE = ReferenceField(F_UT, DIP_DEG, DECL_DEG, "WMM2025 (pygeomag) at the lab, test")
SURVEY = unc.ReferenceUncertainty.survey(10.0, 0.01, 0.02, source="test survey")
TILTS, OUTERS = (30.0, 60.0, 90.0), (0.0, 90.0, 180.0, 270.0)
F, DIP, INC, AZ = range(4)  # the QUANTITIES axis
NONLINEAR = 2e-6  # µT⁻²: a cubic raw-axis nonlinearity the 12-parameter model cannot fit


def attitudes(tilt, outer, bearing=0.0):
    """Body → NED (true north) on the table: the sub vertical at inner 0, roll 0."""
    return body_to_earth(tilt, np.asarray(outer) + bearing, np.zeros(np.shape(tilt)))


def record_stations(truth: SensorErrors, n: int = 20, seed: int = 5, bearing: float = 0.0,
                    distort=lambda m: m) -> list[unc.Station]:
    return [unc.Station(s.name, s.tilt_deg, s.outer_deg, s.g, s.m)
            for s in verification_stations(truth, TILTS, OUTERS, F_UT, DIP_DEG, DECL_DEG, n,
                                           seed, bearing, distort)]


class Lab:
    """A calibration and its stations."""

    def __init__(self, distort=lambda m: m) -> None:
        self.set = full_attitude(400, seed=3, field_uT=F_UT, dip_deg=DIP_DEG)
        samples = self.set.samples
        samples.m = distort(samples.m)
        self.result = calibrate(samples, "auto", field_uT=F_UT, dip_deg=DIP_DEG)
        self.data = unc.CalibrationData.from_result(samples, self.result)
        self.theta = pack(self.result.K, self.result.b)
        self.stations = record_stations(self.set.truth, distort=distort)

    def budget(self, reference_u=None, **kw) -> unc.Budget:
        return unc.uncertainty_budget(self.data, self.theta, self.stations, WMM_REFERENCE,
                                      reference_u, **kw)

    def monte_carlo(self, reference_u=None, **kw) -> unc.MonteCarlo:
        return unc.monte_carlo(self.data, self.theta, self.stations, WMM_REFERENCE,
                               reference_u, **kw)


@pytest.fixture(scope="module")
def lab() -> Lab:
    return Lab()


@pytest.fixture(scope="module")
def nonlinear_lab() -> Lab:
    truth_b = SensorErrors().b
    return Lab(distort=lambda m: m + NONLINEAR * (m - truth_b) ** 3)


# --- the station arithmetic ----------------------------------------------------------------

def test_station_errors_vanish_for_the_true_field_at_every_attitude():
    tilt = np.array([30.0, -45.0, 90.0, -120.0, 10.0])
    outer = np.array([0.0, 100.0, 200.0, 300.0, 359.0])
    bearing = 12.5
    C = attitudes(tilt, outer, bearing)
    B = to_body(C, earth_field_ned(F_UT, DIP_DEG, DECL_DEG))
    G = to_body(C, gravity_ned(STANDARD_GRAVITY))
    errors = station_errors(G, B, tilt, outer, F_UT, DIP_DEG, DECL_DEG, bearing).stacked()
    assert errors.shape == (5, 4)
    np.testing.assert_allclose(errors, 0.0, atol=1e-9)
    inc, az = expected_attitude(tilt, outer, bearing, DECL_DEG)
    np.testing.assert_allclose(inc, np.abs(tilt))
    np.testing.assert_allclose(survey.angle_diff_deg(az, survey.azimuth_deg(G, B)), 0.0,
                               atol=1e-9)


def test_station_errors_measure_a_known_scale_and_an_encoder_offset():
    C = attitudes(np.array([60.0]), np.array([90.0]))
    B = to_body(C, earth_field_ned(F_UT, DIP_DEG, DECL_DEG)) * 1.001
    G = to_body(C, gravity_ned(STANDARD_GRAVITY))
    e = station_errors(G, B, 60.0 + 0.05, 90.0 + 0.5, F_UT, DIP_DEG, DECL_DEG)
    np.testing.assert_allclose(e.total_field_nT, F_UT, rtol=1e-9)  # 1e-3 of F, in nT
    np.testing.assert_allclose(e.dip_deg, 0.0, atol=1e-9)
    np.testing.assert_allclose(e.inclination_deg, -0.05, atol=1e-9)
    np.testing.assert_allclose(e.azimuth_deg, -0.5, atol=1e-9)
    assert [name for name, _ in CHECKS] == ["total field error", "dip error",
                                            "inclination error", "azimuth error"]


def test_station_errors_broadcast_over_draws_as_one_station_at_a_time():
    rng = np.random.default_rng(1)
    g, B = rng.normal(size=(7, 5, 3)) * 5, rng.normal(size=(7, 5, 3)) * 30
    tilt, outer = rng.uniform(-90, 90, (7, 5)), rng.uniform(0, 360, 5)
    declination = rng.uniform(-10, 10, (7, 1))
    whole = station_errors(g, B, tilt, outer, F_UT, DIP_DEG, declination, 3.0).stacked()
    for d in range(7):
        for s in range(5):
            one = station_errors(g[d, s], B[d, s], tilt[d, s], outer[s], F_UT, DIP_DEG,
                                 declination[d, 0], 3.0).stacked()
            # vectorised vs one station: SIMD and scalar paths agree to rounding, not bits
            np.testing.assert_allclose(whole[d, s], one, rtol=1e-12, atol=1e-9)


# --- the budget ----------------------------------------------------------------------------

def test_every_component_is_present_and_positive_where_the_quantity_depends_on_it(
        nonlinear_lab):
    budget = nonlinear_lab.budget()
    assert budget.components.shape == (12, len(unc.QUANTITIES), len(unc.COMPONENTS))
    assert unc.COMPONENTS == ("fit", "noise", "residual", "encoder", "reference")
    assert budget.lack_of_fit_uT > 0.02  # the nonlinearity shows as lack of fit
    magnetic = [F, DIP, AZ]
    for name in ("fit", "noise", "residual", "reference"):
        assert np.all(budget.component(name)[:, magnetic] > 0), name
    assert np.all(budget.component("noise")[:, INC] > 0)
    assert np.all(budget.component("encoder")[:, [INC, AZ]] > 0)
    # what a quantity does not depend on is exactly zero: inclination uses gravity and the
    # tilt encoder only; total field and dip use no encoder
    for name in ("fit", "residual", "reference"):
        assert np.all(budget.component(name)[:, INC] == 0), name
    assert np.all(budget.component("encoder")[:, [F, DIP]] == 0)
    np.testing.assert_allclose(budget.u_c**2, np.sum(budget.components**2, axis=-1))
    np.testing.assert_allclose(budget.U, 2.0 * budget.u_c)


def test_the_lack_of_fit_of_a_clean_sensor_is_small_against_its_noise(lab):
    budget = lab.budget()
    assert budget.noise_uT == pytest.approx(0.05, rel=0.1)  # the simulator's 0.05 µT
    assert budget.lack_of_fit_uT < 0.5 * budget.fit.residual_uT
    # the component counts it per reading (it does not average down), the noise does
    assert np.all(budget.component("residual")[:, F] < 40.0)


def test_the_values_are_the_verification_errors_of_the_station_means(lab):
    budget = lab.budget()
    K, b = lab.result.K, lab.result.b
    for s, station in enumerate(lab.stations):
        B = (station.m.mean(axis=0) - b) @ K.T
        e = station_errors(station.g.mean(axis=0), B, station.tilt_deg, station.outer_deg,
                           F_UT, DIP_DEG, DECL_DEG).stacked()
        np.testing.assert_allclose(budget.values[s], e, rtol=1e-9, atol=1e-12)


def test_the_wmm_reference_dominates(lab):
    budget = lab.budget()
    top = budget.maximum()
    assert top["total_field"].U_unrounded >= 276.0 and top["total_field"].U == 280.0
    assert top["dip"].U == 0.40  # 0.4043 rounded
    assert top["total_field"].unit == "nT" and top["dip"].unit == "deg"
    reference = budget.component("reference")
    others = np.delete(budget.components, unc.COMPONENTS.index("reference"), axis=-1)
    for q in (F, DIP, AZ):
        assert np.all(reference[:, q] > 3.0 * others[:, q].max(axis=-1))
    np.testing.assert_allclose(reference[:, F], 138.0)
    np.testing.assert_allclose(reference[:, DIP], 0.20)
    np.testing.assert_allclose(reference[:, AZ], 0.3127, atol=5e-4)


def test_a_survey_with_a_small_uncertainty_shrinks_u_by_exactly_its_share(lab):
    wmm, surveyed = lab.budget(), lab.budget(SURVEY)
    ref = unc.COMPONENTS.index("reference")
    np.testing.assert_array_equal(np.delete(wmm.components, ref, -1),
                                  np.delete(surveyed.components, ref, -1))
    shares = np.array([(138.0**2 - 10.0**2), (0.20**2 - 0.01**2), 0.0,
                       (wmm.reference.declination_deg**2 - 0.02**2)])
    np.testing.assert_allclose(wmm.U**2 - surveyed.U**2,
                               np.broadcast_to(4.0 * shares, wmm.U.shape), rtol=1e-9, atol=1e-12)
    top = surveyed.maximum()
    assert top["total_field"].U < 0.4 * wmm.maximum()["total_field"].U  # < 120 nT
    assert top["dip"].U < 0.1 and top["azimuth"].U < 0.2
    assert top["total_field"].U < 300.0 and top["dip"].U < 0.25  # conformity decidable


def test_a_survey_may_state_expanded_uncertainties():
    expanded = unc.ReferenceUncertainty.survey(20.0, 0.02, 0.04, coverage_factor=2.0)
    assert (expanded.total_nT, expanded.dip_deg, expanded.declination_deg) == \
        pytest.approx((10.0, 0.01, 0.02))
    assert "k = 2" in expanded.source
    with pytest.raises(UserInputError, match="finite"):
        unc.ReferenceUncertainty(float("nan"), 0.1, 0.1, "bad")


def test_the_wmm2025_error_model_and_the_default_for_each_reference():
    lab_u = unc.WMM2025_AT_LAB
    assert (lab_u.total_nT, lab_u.dip_deg) == (138.0, 0.20)
    assert lab_u.declination_deg == pytest.approx(0.3127, abs=5e-4)  # √(0.26² + (5417/H)²)
    assert unc.default_reference_uncertainty(WMM_REFERENCE) == \
        unc.wmm2025_uncertainty(F_UT, DIP_DEG)
    surveyed = ReferenceField(F_UT, DIP_DEG, 0.0, "site survey (52.840 µT, dip 53.83°)")
    with pytest.raises(UserInputError, match="survey's stated uncertainty"):
        unc.default_reference_uncertainty(surveyed)


def test_to_dict_carries_every_station_and_the_maxima(lab):
    out = lab.budget().to_dict()
    assert out["coverage_factor"] == 2.0 and len(out["stations"]) == 12
    first = out["stations"][0]["quantities"]["dip"]
    assert set(first["components"]) == set(unc.COMPONENTS)
    assert first["measurement"] == "dip error" and first["U_text"] == "0.40"
    assert out["maximum"]["total_field"]["U_text"] == "280"
    assert "two significant digits" in out["rounding"]
    mapping = lab.budget().as_mapping()
    assert len(mapping) == 48 and mapping[("inc 30 az 0", "total field")] == 280.0
    assert mapping[("inc 30 az 0", "dip")] == 0.40


@pytest.mark.parametrize(("u", "rounded", "text"), [
    (0.0123, 0.012, "0.012"), (276.4, 280.0, "280"), (0.396, 0.40, "0.40"),
    (0.125, 0.13, "0.13"), (0.0996, 0.10, "0.10"), (1234.0, 1200.0, "1200"),
    (9.96, 10.0, "10"), (0.31267, 0.31, "0.31"), (0.0, 0.0, "0"),
])
def test_gum_rounding_to_two_significant_digits(u, rounded, text):
    assert unc.round_uncertainty(u) == rounded
    assert unc.format_uncertainty(u) == text


def test_a_result_is_rounded_to_its_uncertainty_and_bad_uncertainties_refused():
    assert unc.round_to_uncertainty(12.3456, 0.396) == 12.35
    assert unc.round_to_uncertainty(-14.4469, 281.4) == -10.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            unc.round_uncertainty(bad)


# --- refusals ------------------------------------------------------------------------------

def test_a_single_axis_data_set_gives_no_budget():
    sweep = single_axis_sweep(400, seed=2)
    g, m = sweep.samples.g, sweep.samples.m
    data = unc.CalibrationData(g, m, sweep.field_uT, sweep.dip_deg)
    theta = calibrate_lm(g, m, sweep.field_uT, sweep.dip_deg).theta
    with pytest.raises(unc.NotCertifiable, match="one axis") as exc:
        unc.fit_covariance(data, theta)
    assert "of the 12 parameters" in str(exc.value) and "full-attitude" in str(exc.value)
    with pytest.raises(unc.NotCertifiable):
        unc.uncertainty_budget(data, theta, record_stations(sweep.truth), WMM_REFERENCE)
    auto = calibrate(sweep.samples, "auto", field_uT=sweep.field_uT, dip_deg=sweep.dip_deg)
    assert auto.model == "planar"
    with pytest.raises(unc.NotCertifiable, match="single-axis"):
        unc.CalibrationData.from_result(sweep.samples, auto)


def test_a_station_of_one_sample_has_no_scatter():
    with pytest.raises(UserInputError, match="at least 2"):
        unc.Station("inc 30 az 0", 30.0, 0.0, np.ones((1, 3)), np.ones((1, 3)))


# --- the fit's covariance and the Monte Carlo ----------------------------------------------

def test_the_fit_covariance_is_symmetric_positive_and_not_the_iid_formula(lab):
    cov = unc.fit_covariance(lab.data, lab.theta)
    assert cov.cov.shape == (12, 12) and np.allclose(cov.cov, cov.cov.T)
    assert np.all(np.linalg.eigvalsh(cov.cov) > 0)
    assert cov.dof == 2 * 400 - 12 and cov.samples == 400
    # a sample's two residuals share its noise (correlation ≈ sin dip): s²(JᵀJ)⁻¹, which
    # takes them as independent, understates the offsets' variance
    rho = cov.residual_pair_cov[0, 1] / np.sqrt(np.prod(np.diag(cov.residual_pair_cov)))
    assert rho == pytest.approx(np.sin(np.radians(DIP_DEG)), abs=0.05)
    assert np.all(np.diag(cov.cov)[9:] > 1.2 * np.diag(cov.cov_iid)[9:])


@pytest.mark.parametrize("reference_u", [None, SURVEY], ids=["wmm", "survey"])
@pytest.mark.slow  # 2000 draws: fewer would not resolve 15 %
def test_the_monte_carlo_agrees_with_the_propagated_u_within_15_percent(lab, reference_u):
    """2000 draws, each an LM refit of the 400 samples: ~4 s here."""
    budget = lab.budget(reference_u)
    mc = lab.monte_carlo(reference_u, draws=2000, seed=11)
    assert mc.draws == 2000 and mc.errors.shape == (2000, 12, 4) and mc.failed_fits == 0
    ratio = budget.U.max(axis=0) / mc.maximum()
    assert np.all(np.abs(ratio - 1.0) <= 0.15), dict(zip(unc.QUANTITIES, ratio, strict=True))
    per_station = budget.U / mc.half_width
    assert np.all(np.abs(per_station - 1.0) <= 0.15), per_station
    # centred on the verification's own estimate (the arithmetic is the same)
    assert np.all(np.abs(np.median(mc.errors, axis=0) - budget.values) < 0.1 * budget.U)


def test_the_monte_carlo_is_reproducible_from_its_seed(lab):
    a = lab.monte_carlo(SURVEY, draws=100, seed=4)
    b = lab.monte_carlo(SURVEY, draws=100, seed=4)
    c = lab.monte_carlo(SURVEY, draws=100, seed=5)
    np.testing.assert_array_equal(a.errors, b.errors)
    assert not np.array_equal(a.errors, c.errors)
    with pytest.raises(UserInputError, match="draws"):
        lab.monte_carlo(SURVEY, draws=10)


# --- decisions that do not hang on rounding (issue 19) ------------------------------------

def test_the_maximum_names_the_first_of_tied_stations_whatever_the_rounding(lab):
    """Stations whose U is equal in exact arithmetic tie for the certificate's maximum: the
    first is named, whichever of them another SIMD path makes a few ulp larger."""
    import dataclasses

    budget = lab.budget()
    components = np.broadcast_to(budget.components[:1], budget.components.shape).copy()
    components[-1] *= 1.0 + 8.0 * np.finfo(float).eps
    tied = dataclasses.replace(budget, components=components)
    for quantity, top in tied.maximum().items():
        assert top.station == budget.stations[0], quantity
    components[-1] *= 1.0 + 1e-6  # a real difference still wins
    ahead = dataclasses.replace(budget, components=components)
    assert {top.station for top in ahead.maximum().values()} == {budget.stations[-1]}


def test_the_square_root_of_a_singular_covariance_has_no_rounding_noise():
    """A covariance singular in exact arithmetic (no spread along one axis) has a root that
    is zero along that axis, not √ε·σ of noise from an eigenvalue of ±ε·λ_max."""
    R = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    C = R @ np.diag([4.0, 1e-2, 0.0]) @ R.T
    root = unc._sqrtm(C[None])[0]
    np.testing.assert_allclose(root @ root, C, atol=1e-14)
    assert np.max(np.abs(root @ R[:, 2])) < 1e-14  # √ε·2 would be 3e-8
