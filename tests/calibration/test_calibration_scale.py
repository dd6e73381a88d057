"""The block-at-a-time paths that keep 600 000 samples fast and small give the same
answers as the whole-array ones they replace (sizes here are small; the switch-over
points are lowered so the large-data paths run)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration import calibrate, chunks
from bench.calibration import lm as classical
from bench.calibration.objective import PaperObjective
from bench.calibration.params import pack
from bench.calibration.residuals import FieldResiduals
from bench.calibration.thermal import ThermalResiduals
from bench.reference.samples import load_csv, save_csv
from sim_drivers.datasets import full_attitude, thermal_drift


@pytest.fixture(scope="module")
def data():
    return full_attitude(3000, seed=8)


def test_spans_cover_everything_once():
    covered = np.concatenate([np.arange(10_001)[sl] for sl in chunks.spans(10_001, 4096)])
    np.testing.assert_array_equal(covered, np.arange(10_001))
    assert list(chunks.spans(0)) == []


def test_blocked_objective_equals_the_direct_one(data, monkeypatch):
    monkeypatch.setattr(PaperObjective, "chunk", 700)  # several blocks, a ragged last one
    obj = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg,
                         weights=np.linspace(0.5, 1.5, len(data.samples)))
    pop = np.random.default_rng(1).uniform(-1.0, 1.0, (9, 12)) * np.r_[[1.0] * 9, [30.0] * 3]
    np.testing.assert_allclose(obj(pop), obj.plain(pop), rtol=1e-10)


def test_normal_equations_and_triangle_match_the_jacobian(data):
    res = FieldResiduals(data.samples.g, data.samples.m, data.field_uT, data.dip_deg,
                         weights=np.linspace(0.2, 1.0, len(data.samples)))
    theta = pack(data.truth.K * 1.01, data.truth.b + 0.3)
    J, r = res.jacobian(theta), res(theta)
    JtJ, Jtr, rr = res.normal_equations(theta)
    np.testing.assert_allclose(JtJ, J.T @ J, rtol=1e-10)
    np.testing.assert_allclose(Jtr, J.T @ r, rtol=1e-9, atol=1e-9)
    assert rr == pytest.approx(r @ r, rel=1e-12)
    assert res.sum_of_squares(theta) == pytest.approx(r @ r, rel=1e-12)
    R, rr2 = res.triangular(theta)
    np.testing.assert_allclose(np.linalg.svd(R, compute_uv=False),
                               np.linalg.svd(J, compute_uv=False), rtol=1e-10)
    assert rr2 == pytest.approx(rr, rel=1e-12)


def test_thermal_jacobian_is_the_derivative():
    d = thermal_drift(200, seed=2)
    res = ThermalResiduals(d.samples.g, d.samples.m, d.samples.temp_c, 30.0, d.field_uT,
                           d.dip_deg)
    p = np.concatenate([pack(d.truth.K, d.truth.b), [0.01, -0.02, 0.03, 1e-4, -2e-4, 3e-4]])
    J = res.jacobian(p)
    for i in range(18):
        h = 1e-6 * max(1.0, abs(p[i]))
        e = np.zeros(18)
        e[i] = h
        numeric = (res(p + e) - res(p - e)) / (2 * h)
        np.testing.assert_allclose(J[:, i], numeric, rtol=1e-5, atol=1e-6)


def test_normal_lm_matches_minpack(data):
    res = FieldResiduals(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    theta0, start = classical.start_point(data.samples.g, data.samples.m, data.field_uT,
                                          data.dip_deg)
    scipy_fit = classical.fit_lm(res, theta0, start=start)
    ours = classical.normal_lm(res, theta0, start=start)
    assert ours.success and ours.start == start
    np.testing.assert_allclose(ours.theta, scipy_fit.theta, rtol=0, atol=1e-7)


def test_large_data_path_gives_the_same_calibration(data, monkeypatch):
    small = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    monkeypatch.setattr(classical, "LARGE_N", 1000)
    monkeypatch.setattr(chunks, "CHUNK", 512)
    large = calibrate(data.samples, "auto", field_uT=data.field_uT, dip_deg=data.dip_deg)
    np.testing.assert_allclose(large.K, small.K, atol=1e-7)
    np.testing.assert_allclose(large.b, small.b, atol=1e-6)
    assert large.observability.rank == small.observability.rank == 12


def test_fast_and_exact_csv_readers_agree(tmp_path, data, monkeypatch):
    from bench.reference import samples as samples_module

    path = tmp_path / "s.csv"
    save_csv(data.samples, path)
    fast = load_csv(path)
    monkeypatch.setattr(samples_module, "_fast_values", lambda *a: None)
    exact = load_csv(path)
    for name in ("t_s", "g", "m"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(exact, name))


def test_csv_with_blank_and_quoted_lines_reads_the_same(tmp_path, data):
    path = tmp_path / "plain.csv"
    save_csv(data.samples, path)
    lines = path.read_text().splitlines()
    quoted = ",".join(f'"{c}"' if i % 3 == 0 else c for i, c in enumerate(lines[1].split(",")))
    other = tmp_path / "odd.csv"
    other.write_text("\n".join([lines[0], "", quoted, "   ", *lines[2:]]) + "\n")
    np.testing.assert_array_equal(load_csv(other).m, load_csv(path).m)
