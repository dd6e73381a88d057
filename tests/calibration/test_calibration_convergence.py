"""The paper's optimisers on the bench's own data (issue 20): one model decision for every
method, a search that reaches the floor, and no silent miss.

Cases: random coupled sensors in four shapes (``sim_drivers/coupled.py``), scored against
the noise floor of the same data.  The 30-sensor sweeps (``slow``) are in
``test_optimizer_shapes_data.py``, ``test_optimizer_shapes_paper.py`` and the demo's
comparison in ``test_demo_comparison.py``: a file to an xdist worker, so they run side by side.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import linalg, stats

from bench.app import cli
from bench.calibration import calibrate, convergence
from bench.calibration.ellipsoid import fit_ellipsoid
from bench.calibration.evaluation import plane_heading_error_deg
from bench.calibration.lm import calibrate_lm
from bench.calibration.objective import PaperObjective
from bench.calibration.optimizers import ISOOptions, iso
from bench.calibration.optimizers.base import evaluations_to_reach
from bench.calibration.params import apply, paper_bounds, unpack
from bench.calibration.search import (
    EllipseObjective,
    full_space,
    planar_space,
    polar_parts,
)
from bench.calibration.single_axis import detect
from bench.reference.samples import save_csv
from sim_drivers.coupled import ONE_AXIS, SHAPES, case, coupled_sensor, shape_error
from sim_drivers.datasets import full_attitude, single_axis_sweep

OPTIMISERS = ("pso", "so", "iso")


def run(data, method, **kw):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg, **kw)


def warned(result) -> bool:
    return any("do not use" in w for w in result.warnings)


# --- the generator ------------------------------------------------------------------------

def test_the_coupled_sensors_are_drawn_as_the_issue_says():
    for sensor in range(20):
        truth = coupled_sensor(sensor)
        L = np.linalg.inv(truth.K)
        assert np.all((np.diag(L) >= 0.8) & (np.diag(L) <= 1.25))
        assert np.all(np.abs(L[~np.eye(3, dtype=bool)]) <= 0.25)
        assert np.all(np.abs(truth.b) <= 30.0) and truth.mag_noise_uT == 0.05
    assert not np.allclose(coupled_sensor(0).K, coupled_sensor(1).K)


def test_the_shapes_have_the_issue_s_sizes():
    sizes = {name: len(case(name, 0).samples) for name in SHAPES}
    assert sizes == {"sweep": 1200, "spin": 1200, "stations": 38 * 20, "full": 1200}
    for name in ONE_AXIS:  # one revolution of a one-axis rotation: the planar decision
        d = case(name, 0)
        assert detect(d.samples.m, d.samples.g) is not None
    for name in ("stations", "full"):
        d = case(name, 0)
        assert detect(d.samples.m, d.samples.g) is None


# --- the search spaces --------------------------------------------------------------------

@pytest.fixture(scope="module")
def full():
    return case("full", 3)


@pytest.mark.parametrize("method", OPTIMISERS)
@pytest.mark.parametrize("search", ["data", "paper"])
def test_every_search_space_is_the_paper_s_objective(full, method, search):
    """Whatever the coordinates, the optimisers minimise eq. 4 + eq. 7's penalty of the
    parameters the coordinates map to."""
    g, m = full.samples.g, full.samples.m
    space = full_space(g, m, full.field_uT, full.dip_deg, method, search)
    z = space.lb + np.random.default_rng(1).random((20, 12)) * (space.ub - space.lb)
    plain = PaperObjective(g, m, full.field_uT, full.dip_deg)
    np.testing.assert_allclose(space.objective(z), plain(space.to_model(z)), rtol=1e-10)
    assert space.kind == ("paper" if search == "paper" else
                          "whitened" if method == "pso" else "polar")


@pytest.mark.parametrize("method", OPTIMISERS)
@pytest.mark.parametrize("search", ["data", "paper"])
def test_every_planar_space_is_eq_4_in_the_plane(method, search):
    d = case("sweep", 2)
    single = detect(d.samples.m, d.samples.g)
    U, centre = single.plane.basis, single.plane.centre
    p = (d.samples.m - centre) @ U.T
    space = planar_space(p, 40.0, U @ centre, method, search)
    z = space.lb + np.random.default_rng(2).random((10, 5)) * (space.ub - space.lb)
    direct = EllipseObjective(p, 40.0)
    expected = direct(np.vstack([space.to_model(row) for row in z]))
    np.testing.assert_allclose(space.objective(z), expected, rtol=1e-9)


def test_the_polar_rotation_is_proper_and_reaches_half_turns():
    rng = np.random.default_rng(0)
    z = np.zeros((6, 12))
    z[:, :3] = rng.uniform(-1, 1, (6, 3))
    z[0, :3] = [1.0, 0.0, 0.0]  # a corner of the cube's face: 180° about x
    A, P = polar_parts(z)
    np.testing.assert_allclose(P, np.broadcast_to(np.eye(3), P.shape))
    np.testing.assert_allclose(A @ np.swapaxes(A, 1, 2), np.broadcast_to(np.eye(3), A.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(A), 1.0)
    np.testing.assert_allclose(A[0], np.diag([1.0, -1.0, -1.0]), atol=1e-12)


@pytest.mark.parametrize("shape", ["stations", "full"])
def test_the_polar_box_holds_the_classical_optimum(shape):
    """The box for the stretch and the offset is narrow (the ellipsoid fit's misfit × 10)
    but holds the least-squares solution, with room to spare."""
    for sensor in range(5):
        d = case(shape, sensor)
        g, m = d.samples.g, d.samples.m
        space = full_space(g, m, d.field_uT, d.dip_deg, "so")
        centre, M = fit_ellipsoid(m)
        W = d.field_uT * np.real(linalg.sqrtm(M))
        K, b = unpack(calibrate_lm(g, m, d.field_uT, d.dip_deg).theta)
        A = K @ np.linalg.inv(W)
        _, s, Vt = np.linalg.svd(A)
        S = Vt.T @ np.diag(s) @ Vt - np.eye(3)
        stretch = np.array([S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]])
        offset = W @ (b - centre)
        assert np.all(np.abs(stretch) < 0.5 * space.ub[3:9])
        assert np.all(np.abs(offset) < 0.5 * space.ub[9:])


def test_search_paper_is_the_paper_as_printed():
    """``search="paper"``: eq. 12's box in plain coordinates, ISO with eq. 17 as printed."""
    d = full_attitude(300, seed=4)
    res = run(d, "iso", seed=3, iterations=30, search="paper")
    objective = PaperObjective(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    lb, ub = paper_bounds()
    direct = iso(objective, lb, ub, iterations=30, seed=3,
                 options=ISOOptions(vertical="paper"))
    assert res.history.tolist() == direct.history.tolist()


def test_evaluations_to_reach_counts_the_start_and_the_iterations():
    history = np.array([100.0, 50.0, 12.0, 10.5, 10.0])
    assert evaluations_to_reach(history, 40 + 5 * 20, startup=40) == 40 + 4 * 20
    assert evaluations_to_reach(history, 40 + 5 * 20, startup=40, factor=5.0) == 40 + 2 * 20


# --- the model decision -------------------------------------------------------------------

@pytest.mark.parametrize("method", [*OPTIMISERS, "lm"])
def test_every_method_fits_the_planar_model_on_one_axis_data(method):
    d = case("spin", 4)
    res = run(d, method, seed=4)
    assert res.model == "planar" and res.to_json()["model"] == "planar"
    assert res.observability.identifiable is False
    assert res.observability.identified == "heading-plane"
    assert res.to_json()["observability"]["identified"] == "heading-plane"
    assert not warned(res)
    assert shape_error(d, res.K, res.b) <= 2.0 * shape_error(d, d.truth.K, d.truth.b)


def test_robust_lm_on_one_axis_data_fits_the_planar_model_robustly():
    """``--robust`` on a sweep with a magnet moved about: the planar ellipse with the
    robust loss, at least as close to the truth on the undisturbed samples as least
    squares."""
    d = single_axis_sweep(1200, seed=6, magnet_moves=4)
    plain, robust = run(d, "lm"), run(d, "lm", robust_loss="soft_l1")
    assert robust.model == "planar" and robust.observability.identified == "heading-plane"
    keep = ~d.disturbed
    errors = []
    for res in (plain, robust):
        B = apply(res.K, res.b, d.samples.m)[keep]
        err = plane_heading_error_deg(d.B_true[keep], B, d.rotation_axis)
        errors.append(float(np.std(err)))
    assert errors[1] <= errors[0]


def test_full_attitude_is_identified_in_full():
    res = run(full_attitude(600, seed=2), "pso", seed=1)
    assert res.model == "full" and res.observability.identified == "full"
    assert not warned(res)


# --- converged, or it says so -------------------------------------------------------------

def test_the_f_test():
    verdict = convergence.f_test(110.0, 100.0, residuals=100, params=5)
    assert verdict.f_ratio == pytest.approx((10.0 / 5) / (100.0 / 95))
    assert verdict.limit == pytest.approx(stats.f.ppf(0.99, 5, 95))
    assert verdict.fits
    assert not convergence.f_test(200.0, 100.0, residuals=100, params=5).fits


def test_the_truth_is_within_the_noise_and_a_perturbed_solution_is_not(full):
    g, m = full.samples.g, full.samples.m
    reference = calibrate_lm(g, m, full.field_uT, full.dip_deg).theta
    truth = np.concatenate([full.truth.K.ravel(), full.truth.b])
    at_truth = convergence.check(g, m, truth, reference, "full", None, full.field_uT,
                                 full.dip_deg)
    assert at_truth.fits and at_truth.converged
    off = truth.copy()
    off[9] += 0.5  # half a µT of offset: 0.9° of azimuth on the horizontal field
    verdict = convergence.check(g, m, off, reference, "full", None, full.field_uT,
                                full.dip_deg)
    assert not verdict.fits and not verdict.converged
    assert verdict.objective > verdict.objective_ref


@pytest.mark.parametrize(("shape", "method"), [("full", "iso"), ("stations", "so"),
                                               ("sweep", "pso"), ("spin", "iso")])
def test_a_search_cut_short_carries_the_warning(shape, method):
    d = case(shape, 7)
    res = run(d, method, seed=7, iterations=3)
    assert warned(res), res.warnings
    assert res.observability.identifiable is False
    assert res.observability.identified == "none"
    assert any(w.startswith("the solution does not fit the data") for w in res.warnings)


def test_a_magnet_moved_about_is_no_false_alarm():
    """With disturbed stretches in the data the least-absolute optimum (eq. 4) and the
    least-squares one differ by more than the noise: a converged search, no worse than the
    classical fit on its own objective, carries no warning."""
    d = single_axis_sweep(1200, seed=3, magnet_moves=4)
    res = run(d, "iso", seed=3)
    assert res.model == "planar" and not warned(res), res.warnings
    assert res.observability.identified == "heading-plane"


# --- the command line ---------------------------------------------------------------------

def test_calibrate_search_flag_and_the_identified_line(tmp_path, capsys):
    d = case("sweep", 5)
    path = tmp_path / "sweep.csv"
    save_csv(d.samples, path)
    out_json = tmp_path / "out.json"
    ref = ["--field", repr(d.field_uT), "--dip", repr(d.dip_deg)]
    assert cli.main(["calibrate", str(path), "--method", "lm", *ref, "--json",
                     str(out_json)]) == 0
    out = capsys.readouterr().out
    assert ("heading identified in the rotation plane (sub-model); full model not "
            "identifiable:") in out
    doc = json.loads(out_json.read_text())
    assert doc["model"] == "planar" and doc["observability"]["identified"] == "heading-plane"
    assert doc["observability"]["identifiable"] is False
    rc = cli.main(["calibrate", str(path), "--method", "iso", *ref, "--search", "paper",
                   "--iterations", "5", "--seed", "1", "--json", str(out_json)])
    assert rc == 0
    doc = json.loads(out_json.read_text())
    assert doc["model"] == "planar" and doc["observability"]["identified"] == "none"
    assert any("do not use" in w for w in doc["warnings"])


def test_the_judge_s_objective_is_the_paper_s(full):
    """``convergence`` computes the paper's objective block by block from B = K(m − b):
    the value ``PaperObjective`` gives."""
    from bench.calibration.residuals import FieldResiduals

    g, m = full.samples.g, full.samples.m
    theta = np.concatenate([full.truth.K.ravel() * 1.01, full.truth.b + 0.3])
    residuals = FieldResiduals(g, m, full.field_uT, full.dip_deg)
    assert convergence.paper_objective(residuals, theta) == pytest.approx(
        PaperObjective(g, m, full.field_uT, full.dip_deg)(theta)[0], rel=1e-9)
