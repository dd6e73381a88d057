"""``calibrate()``: its input checks, its result, and the ``--json`` contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.calibration import METHODS, CalibrationResult, calibrate
from bench.calibration.bounds import search_box
from bench.calibration.metrics import field_metrics
from bench.errors import UserInputError
from sim_drivers.datasets import full_attitude, single_axis_sweep

JSON_KEYS = {"method", "K", "b", "field_ref_uT", "dip_ref_deg", "metrics", "observability",
             "runtime_s", "evaluations", "seed"}
METRIC_KEYS = {"field_error_rms_uT", "field_error_max_uT", "dip_error_rms_deg"}
OBSERVABILITY_KEYS = {"identifiable", "rank", "condition", "unobservable"}


@pytest.fixture(scope="module")
def data():
    return full_attitude(400, seed=9)


def run(data, method, **kw):
    return calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg, **kw)


def test_methods():
    assert set(METHODS) == {"pso", "so", "iso", "lm", "auto"}


@pytest.mark.parametrize("method", ["ISO", "ga", "", "least-squares"])
def test_unknown_method_is_a_user_error(data, method):
    with pytest.raises(UserInputError, match="unknown method") as exc:
        run(data, method)
    for name in METHODS:
        assert name in str(exc.value)


@pytest.mark.parametrize("population", [3, 0, -5])
def test_population_below_four_is_a_user_error(data, population):
    with pytest.raises(UserInputError, match="population"):
        run(data, "iso", population=population, iterations=5)


def test_iterations_below_one_is_a_user_error(data):
    with pytest.raises(UserInputError, match="iterations"):
        run(data, "pso", population=6, iterations=0)


def test_population_of_four_is_accepted(data):
    res = run(data, "so", population=4, iterations=3, seed=0)
    assert res.evaluations == 4 * (2 * 3 + 1)


@pytest.mark.parametrize(("method", "evaluations"), [
    ("pso", lambda n, t: n * (t + 1)),
    ("so", lambda n, t: n * (2 * t + 1)),
    ("iso", lambda n, t: 2 * n + n * t),
])
def test_optimiser_methods_report_their_search(data, method, evaluations):
    n, t = 6, 25
    res = run(data, method, population=n, iterations=t, seed=11)
    assert isinstance(res, CalibrationResult)
    assert res.method == method and res.model == "full" and res.seed == 11
    assert res.evaluations == evaluations(n, t)
    assert res.history is not None and res.history.shape == (t,)
    assert np.all(np.diff(res.history) <= 0)
    assert res.K.shape == (3, 3) and res.b.shape == (3,)
    box = search_box(data.samples.m, data.field_uT)  # the box derived from the data
    theta = np.concatenate([res.K.ravel(), res.b])
    assert np.all(theta >= box.lb) and np.all(theta <= box.ub)
    again = run(data, method, population=n, iterations=t, seed=11)
    np.testing.assert_array_equal(again.K, res.K)
    np.testing.assert_array_equal(again.b, res.b)


def test_metrics_describe_the_returned_solution(data):
    res = run(data, "lm")
    expected = field_metrics(data.samples.g, data.samples.m, res.K, res.b, data.field_uT,
                             data.dip_deg)
    assert res.metrics == pytest.approx(expected)
    assert res.field_ref_uT == data.field_uT and res.dip_ref_deg == data.dip_deg


def test_to_json_contract(data):
    res = run(data, "iso", population=6, iterations=10, seed=3)
    out = res.to_json()
    assert set(out) >= JSON_KEYS
    assert out["method"] == "iso"
    assert len(out["K"]) == 3 and all(len(row) == 3 for row in out["K"])
    assert all(isinstance(v, float) for row in out["K"] for v in row)
    assert len(out["b"]) == 3 and all(isinstance(v, float) for v in out["b"])
    np.testing.assert_array_equal(np.array(out["K"]), res.K)
    np.testing.assert_array_equal(np.array(out["b"]), res.b)
    assert out["field_ref_uT"] == pytest.approx(data.field_uT)
    assert out["dip_ref_deg"] == pytest.approx(data.dip_deg)
    assert set(out["metrics"]) >= METRIC_KEYS
    assert set(out["observability"]) >= OBSERVABILITY_KEYS
    assert isinstance(out["observability"]["identifiable"], bool)
    assert isinstance(out["observability"]["rank"], int)
    assert isinstance(out["observability"]["unobservable"], list)
    assert out["runtime_s"] >= 0.0
    assert out["evaluations"] == 2 * 6 + 6 * 10
    assert out["seed"] == 3
    # it really is JSON: no numpy scalars, no NaN/inf
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text)["K"] == out["K"]


@pytest.mark.parametrize("method", ["lm", "auto"])
def test_to_json_of_the_classical_methods(data, method):
    out = run(data, method).to_json()
    assert set(out) >= JSON_KEYS
    assert out["method"] == method
    assert out["observability"]["identifiable"] is True
    assert out["observability"]["rank"] == 12
    assert out["seed"] is None
    json.dumps(out, allow_nan=False)


def test_to_json_of_a_planar_result():
    sweep = single_axis_sweep(600, seed=1)
    out = run(sweep, "auto").to_json()
    assert out["model"] == "planar"
    assert out["observability"]["identifiable"] is False
    assert out["observability"]["rank"] < 12
    json.dumps(out, allow_nan=False)


def test_a_converged_planar_fit_is_not_reported_as_unconverged():
    sweep = single_axis_sweep(600, seed=1)
    res = run(sweep, "auto")
    assert not any("not converged" in s for s in res.observability.unobservable)


def test_robust_loss_is_passed_to_lm(data):
    plain, robust = run(data, "lm"), run(data, "lm", robust_loss="cauchy")
    assert not np.array_equal(plain.K, robust.K)
    np.testing.assert_allclose(plain.K, robust.K, atol=1e-3)
