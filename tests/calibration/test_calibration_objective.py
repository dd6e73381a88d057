"""The paper's objective (eq. 4 + the dot-product penalty) and the parameter vector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.calibration.objective import PaperObjective
from bench.calibration.params import N_PARAMS, PARAM_NAMES, apply, pack, paper_bounds, unpack
from sim_drivers.datasets import full_attitude
from sim_drivers.physics import SensorErrors

FIELD_UT = 52.84
DIP_DEG = 53.83

# Five samples written out: gravity (m/s²) and raw magnetometer (µT).
G5 = [
    [0.0, 0.0, 9.81],
    [3.1, -1.2, 9.2],
    [-9.0, 2.5, 2.8],
    [0.4, 9.7, -1.1],
    [-2.2, -3.3, -8.9],
]
M5 = [
    [45.0, -30.0, 50.0],
    [-12.0, 20.0, 41.0],
    [30.5, 11.0, -22.0],
    [3.0, -55.0, 7.5],
    [-40.0, 8.0, 19.0],
]
K1 = [[1.02, 0.03, -0.01],
      [0.02, 0.97, 0.04],
      [-0.05, 0.01, 1.05]]
B1 = [11.0, -19.0, 4.0]


def hand_objective(g, m, K, b, field, dip_deg, weights=None, mu=1.0):
    """Eq. 4 plus the penalty, term by term with plain Python floats."""
    n = len(m)
    w = [1.0] * n if weights is None else list(weights)
    w_sum = sum(w)
    c = field * math.sin(math.radians(dip_deg))
    magnitude = 0.0
    dot_sq = 0.0
    for k in range(n):
        d = [m[k][j] - b[j] for j in range(3)]
        B = [sum(K[i][j] * d[j] for j in range(3)) for i in range(3)]
        norm_g = math.sqrt(sum(v * v for v in g[k]))
        g_unit = [v / norm_g for v in g[k]]
        magnitude += w[k] * abs(sum(v * v for v in B) - field**2)
        dot = sum(g_unit[i] * B[i] for i in range(3)) - c
        dot_sq += w[k] / w_sum * dot * dot
    return magnitude + mu * 2.0 * field * w_sum * math.sqrt(dot_sq)


@pytest.fixture(scope="module")
def data():
    return full_attitude(300, seed=11)


@pytest.fixture(scope="module")
def objective(data):
    return PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)


def random_population(rng, n, around=None):
    lb, ub = paper_bounds()
    if around is None:
        return lb + rng.random((n, N_PARAMS)) * (ub - lb)
    spread = np.r_[[0.05] * 9, [3.0] * 3]
    return around + rng.normal(size=(n, N_PARAMS)) * spread


# --- fast path against the direct computation -------------------------------------------

def test_fast_equals_plain_on_random_population(objective):
    rng = np.random.default_rng(1)
    pop = random_population(rng, 64)
    fast, plain = objective(pop), objective.plain(pop)
    assert fast.shape == (64,)
    np.testing.assert_allclose(fast, plain, rtol=1e-10, atol=0)


def test_fast_equals_plain_near_the_solution(objective, data):
    """Near the truth the terms nearly cancel: the regime where a wrong sign shows."""
    rng = np.random.default_rng(2)
    truth = pack(data.truth.K, data.truth.b)
    pop = random_population(rng, 32, around=truth)
    np.testing.assert_allclose(objective(pop), objective.plain(pop), rtol=1e-10, atol=0)


def test_fast_equals_plain_on_a_vector(objective):
    theta = pack(K1, B1)
    fast = objective(theta)
    assert fast.shape == (1,)
    np.testing.assert_allclose(fast, objective.plain(theta), rtol=1e-10, atol=0)


def test_fast_equals_plain_with_weights_and_penalty_weight(data):
    rng = np.random.default_rng(3)
    w = rng.uniform(0.1, 3.0, len(data.samples.m))
    obj = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg,
                         penalty_weight=2.5, weights=w)
    pop = random_population(rng, 16)
    np.testing.assert_allclose(obj(pop), obj.plain(pop), rtol=1e-10, atol=0)


# --- against a hand computation ---------------------------------------------------------

def test_matches_hand_computation_on_five_samples():
    obj = PaperObjective(G5, M5, FIELD_UT, DIP_DEG)
    expected = hand_objective(G5, M5, K1, B1, FIELD_UT, DIP_DEG)
    theta = pack(K1, B1)
    assert obj(theta)[0] == pytest.approx(expected, rel=1e-12)
    assert obj.plain(theta)[0] == pytest.approx(expected, rel=1e-12)


def test_matches_hand_computation_with_weights_and_mu():
    w = [0.5, 2.0, 1.0, 0.0, 3.0]
    obj = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, penalty_weight=0.3, weights=w)
    expected = hand_objective(G5, M5, K1, B1, FIELD_UT, DIP_DEG, weights=w, mu=0.3)
    assert obj(pack(K1, B1))[0] == pytest.approx(expected, rel=1e-12)


def test_penalty_weight_zero_leaves_only_eq4():
    obj = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, penalty_weight=0.0)
    expected = hand_objective(G5, M5, K1, B1, FIELD_UT, DIP_DEG, mu=0.0)
    theta = pack(K1, B1)
    assert obj(theta)[0] == pytest.approx(expected, rel=1e-12)
    assert obj.plain(theta)[0] == pytest.approx(expected, rel=1e-12)
    with_penalty = PaperObjective(G5, M5, FIELD_UT, DIP_DEG)(theta)[0]
    assert with_penalty > obj(theta)[0] + 1.0


def test_penalty_is_two_f_n_times_rms_of_the_dot_residual():
    theta = pack(K1, B1)
    full = PaperObjective(G5, M5, FIELD_UT, DIP_DEG)(theta)[0]
    eq4 = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, penalty_weight=0.0)(theta)[0]
    g = np.asarray(G5) / np.linalg.norm(G5, axis=1, keepdims=True)
    B = apply(K1, B1, M5)
    dot = np.sum(g * B, axis=1) - FIELD_UT * np.sin(np.radians(DIP_DEG))
    assert full - eq4 == pytest.approx(2 * FIELD_UT * 5 * np.sqrt(np.mean(dot**2)), rel=1e-10)


def test_magnitude_term_ignores_a_rotation_of_k_but_the_penalty_does_not():
    """‖K(m − b)‖ ignores a rotation of K; the dot-product penalty must not."""
    obj0 = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, penalty_weight=0.0)
    obj1 = PaperObjective(G5, M5, FIELD_UT, DIP_DEG)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    a, b = pack(K1, B1), pack(R @ np.asarray(K1), B1)
    assert obj0(a)[0] == pytest.approx(obj0(b)[0], rel=1e-12)
    rot_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    assert obj1(pack(rot_y @ np.asarray(K1), B1))[0] != pytest.approx(obj1(a)[0], rel=1e-3)


# --- at the truth, weights, counter ------------------------------------------------------

def test_zero_at_the_truth_on_noise_free_data():
    truth = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
    d = full_attitude(400, seed=5, truth=truth)
    obj = PaperObjective(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    theta = pack(truth.K, truth.b)
    scale = len(d.samples.m) * d.field_uT**2
    assert obj(theta)[0] < 1e-9 * scale
    assert obj.plain(theta)[0] < 1e-9 * scale
    # and clearly not zero a little away from it
    off = theta.copy()
    off[9] += 0.5
    assert obj(off)[0] > 1e-3 * scale


def test_minimum_on_noisy_data_is_near_the_truth(objective, data):
    truth = pack(data.truth.K, data.truth.b)
    f_truth = objective(truth)[0]
    rng = np.random.default_rng(4)
    assert np.all(objective(random_population(rng, 50, around=truth)) > f_truth)


def test_integer_weights_equal_repeated_samples():
    counts = np.array([1, 3, 2, 1, 4])
    weighted = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, weights=counts.astype(float))
    repeated = PaperObjective(np.repeat(G5, counts, axis=0), np.repeat(M5, counts, axis=0),
                              FIELD_UT, DIP_DEG)
    pop = random_population(np.random.default_rng(6), 8)
    np.testing.assert_allclose(weighted(pop), repeated(pop), rtol=1e-10)


def test_zero_weight_drops_a_sample():
    w = np.array([1.0, 1.0, 0.0, 1.0, 1.0])
    keep = w > 0
    weighted = PaperObjective(G5, M5, FIELD_UT, DIP_DEG, weights=w)
    dropped = PaperObjective(np.asarray(G5)[keep], np.asarray(M5)[keep], FIELD_UT, DIP_DEG)
    pop = random_population(np.random.default_rng(7), 8)
    np.testing.assert_allclose(weighted(pop), dropped(pop), rtol=1e-10)


def test_default_weights_equal_unit_weights(data):
    g, m = data.samples.g, data.samples.m
    a = PaperObjective(g, m, data.field_uT, data.dip_deg)
    b = PaperObjective(g, m, data.field_uT, data.dip_deg, weights=np.ones(len(m)))
    pop = random_population(np.random.default_rng(8), 8)
    np.testing.assert_allclose(a(pop), b(pop), rtol=1e-13)


def test_evaluation_counter_counts_candidates(data):
    obj = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    assert obj.evaluations == 0
    obj(random_population(np.random.default_rng(9), 7))
    assert obj.evaluations == 7
    obj(pack(K1, B1))
    assert obj.evaluations == 8
    obj(np.empty((0, N_PARAMS)))
    assert obj.evaluations == 8


def test_does_not_modify_the_population(objective):
    pop = random_population(np.random.default_rng(10), 5)
    before = pop.copy()
    objective(pop)
    objective.plain(pop)
    np.testing.assert_array_equal(pop, before)


# --- parameter vector -------------------------------------------------------------------

def test_pack_is_row_major_k_then_b():
    K = np.arange(9.0).reshape(3, 3)
    theta = pack(K, [10.0, 11.0, 12.0])
    np.testing.assert_array_equal(theta, np.arange(13.0)[[*range(9), 10, 11, 12]])
    assert theta[1] == K[0, 1] and theta[3] == K[1, 0]
    assert PARAM_NAMES[1] == "K12" and PARAM_NAMES[3] == "K21" and PARAM_NAMES[9] == "bx"


def test_pack_unpack_round_trip():
    rng = np.random.default_rng(12)
    K, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    K2, b2 = unpack(pack(K, b))
    np.testing.assert_array_equal(K2, K)
    np.testing.assert_array_equal(b2, b)
    theta = rng.normal(size=N_PARAMS)
    np.testing.assert_array_equal(pack(*unpack(theta)), theta)


def test_unpack_population():
    rng = np.random.default_rng(13)
    pop = rng.normal(size=(6, N_PARAMS))
    K, b = unpack(pop)
    assert K.shape == (6, 3, 3) and b.shape == (6, 3)
    for p in range(6):
        np.testing.assert_array_equal(pack(K[p], b[p]), pop[p])
    K3, b3 = unpack(rng.normal(size=(2, 4, N_PARAMS)))
    assert K3.shape == (2, 4, 3, 3) and b3.shape == (2, 4, 3)


def test_paper_bounds():
    lb, ub = paper_bounds()
    assert lb.shape == ub.shape == (N_PARAMS,)
    np.testing.assert_array_equal(ub[:9], 2.0)
    np.testing.assert_array_equal(lb[:9], -2.0)
    np.testing.assert_array_equal(ub[9:], 50.0)
    np.testing.assert_array_equal(lb[9:], -50.0)


def test_apply_is_k_times_m_minus_b():
    m = np.asarray(M5)
    expected = np.array([np.asarray(K1) @ (row - np.asarray(B1)) for row in m])
    np.testing.assert_allclose(apply(K1, B1, m), expected, rtol=1e-14)
