"""The compiled kernels (``bench/calibration/_kernels.pxi``) against the numpy reference.

The kernels do the reference's element-wise arithmetic in the same IEEE operations, but
their sums run in their own order (left to right over a few terms; 8 interleaved partial
sums over the samples) where numpy's BLAS and einsum use theirs.  So an objective agrees
to rounding: ``RTOL`` relative where the objective is well away from 0 (a random member in
the box), and near the optimum to the rounding of its terms (``quadric_scale``).  Both
builds, portable and AVX2, run the same operations: their results are bit-identical.
"""

from __future__ import annotations

import importlib
import platform

import numpy as np
import pytest

from bench.calibration.chunks import CHUNK
from bench.calibration.kernels import _has_avx2, kernels
from bench.calibration.objective import PaperObjective
from bench.calibration.optimizers import ISOOptions, iso
from bench.calibration.optimizers.iso import (
    _compiled_loop,
    _draw,
    _numpy_loop,
    tent_opposition_init,
)
from bench.calibration.params import pack
from bench.calibration.search import ISO_OPTIONS, full_space, polar_parts
from sim_drivers.datasets import full_attitude
from sim_drivers.physics import SensorErrors

RTOL = 1e-12  # the reduction order: ~N/8 additions of positive terms, each to ε


def builds():
    """Every build this CPU runs (the portable one always, AVX2 where it has AVX2)."""
    names = ["portable"]
    if platform.machine().lower() in ("x86_64", "amd64") and _has_avx2():
        names.append("avx2")
    found = []
    for name in names:
        try:
            found.append(importlib.import_module(f"bench.calibration._kernels_{name}"))
        except ImportError as exc:  # the AVX2 build needs the instructions to load
            if name == "portable":
                raise AssertionError("the portable kernel is not built: make install") from exc
    return found


def population(space_or_box, n=20, seed=0):
    lb, ub = space_or_box
    return lb + np.random.default_rng(seed).random((n, len(lb))) * (ub - lb)


def quadric_scale(objective: PaperObjective, theta: np.ndarray) -> float:
    """Σ_k w_k Σ_j |c_j Φ_kj| for θ: what the magnitude term's rounding is relative to
    (where the residuals cancel, at the optimum, the sum itself says nothing of it)."""
    K, b = theta[:9].reshape(3, 3), theta[9:]
    coef = np.concatenate([(K.T @ K)[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]],
                           -2.0 * K.T @ (K @ b), [b @ K.T @ K @ b, objective.field_uT**2]])
    return float(objective.weights @ (np.abs(coef[:, None]) * np.abs(
        np.vstack([objective._phi_t, np.ones(objective.n)]))).sum(axis=0))


def test_the_kernel_is_built_and_chosen():
    """A search without it runs (in numpy) but at 3 × the time: a missed build must show."""
    assert kernels() is not None
    assert kernels() in builds()


@pytest.fixture(scope="module")
def data():
    return full_attitude(1200, seed=4)


@pytest.mark.parametrize("n", [1, 7, 1200, CHUNK + 13])
@pytest.mark.parametrize("penalty_weight", [1.0, 0.0])
def test_the_paper_objective_matches_numpy(n, penalty_weight):
    d = full_attitude(n, seed=n)
    weights = np.random.default_rng(n).uniform(0.5, 2.0, 2 * n)[::2]  # strided, as given
    obj = PaperObjective(d.samples.g, d.samples.m, d.field_uT, d.dip_deg,
                         penalty_weight=penalty_weight, weights=weights)
    lb = np.r_[np.full(9, -1.5), np.full(3, -40.0)]
    pop = population((lb, -lb), n=13, seed=n)
    np.testing.assert_allclose(obj(pop), obj.reference(pop), rtol=RTOL, atol=0)


def test_the_paper_objective_near_the_optimum_agrees_to_its_rounding(data):
    obj = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    theta = pack(data.truth.K, data.truth.b)
    pop = theta + np.random.default_rng(1).normal(0.0, 1e-6, (20, 12))
    scale = max(quadric_scale(obj, p) for p in pop)
    np.testing.assert_allclose(obj(pop), obj.reference(pop), rtol=0, atol=RTOL * scale)


@pytest.mark.parametrize("method", ["iso", "pso"])
@pytest.mark.parametrize("search", ["data", "paper"])
def test_the_search_objectives_match_numpy(data, method, search):
    """ISO's polar objective (data) and the paper objective (PSO's whitened search and
    both paper searches)."""
    space = full_space(data.samples.g, data.samples.m, data.field_uT, data.dip_deg, method,
                       search)
    pop = population((space.lb, space.ub))
    np.testing.assert_allclose(space.objective(pop), space.objective.reference(pop),
                               rtol=RTOL, atol=0)


def test_polar_parts_match_numpy():
    z = np.random.default_rng(2).uniform(-1.0, 1.0, (50, 12))
    z[0, :3] = 0.0  # no rotation: the ‖ω‖ floor
    A, P = np.empty((2, 50, 9))
    kernels().polar_parts(z, A, P)
    A_ref, P_ref = polar_parts(z)
    np.testing.assert_array_equal(P, P_ref.reshape(50, 9))  # element-wise: exact
    np.testing.assert_allclose(A, A_ref.reshape(50, 9), rtol=0, atol=4 * np.finfo(float).eps)


def test_both_builds_give_bit_identical_objectives(data):
    found = builds()
    if len(found) < 2:
        pytest.skip("one build only on this machine")
    space = full_space(data.samples.g, data.samples.m, data.field_uT, data.dip_deg, "iso",
                       "data")
    pop = population((space.lb, space.ub))
    polar, paper = space.objective, space.objective.objective
    results = []
    for kern in found:
        f_polar, f_paper, rms = np.empty((3, 20))
        coef = np.empty((20, 10))
        kern.polar_objective(pop, paper._phi_t, paper.weights, polar._penalty,
                             paper.dot_ref, paper.field_uT**2, polar._penalty_scale, coef,
                             rms, f_polar)
        kern.paper_objective(pop, paper._phi_t, paper.weights, paper._penalty_root,
                             paper._psi_mean, paper.dot_ref, paper.field_uT**2,
                             paper._penalty_scale, coef, f_paper)
        results.append((f_polar, f_paper))
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])


def run_iso(kern, objective, lb, ub, seed, options, iterations=60):
    """ISO's iterations with one build (or numpy's loop, kern None), from the same start
    and draws as ``iso()``."""
    rng = np.random.default_rng(seed)
    x, fx, _ = tent_opposition_init(objective, lb, ub, 20, rng, options)
    draws = _draw(rng, iterations, 20, lb, ub, options)
    if kern is None:
        history = _numpy_loop(objective, x, fx, draws, lb, ub, options, None, 10)
    else:
        history = _compiled_loop(kern, objective, x, fx, draws, lb, ub, options,
                                            None, 10)
    return x, fx, history


def test_both_builds_run_iso_bit_identically(data):
    found = builds()
    if len(found) < 2:
        pytest.skip("one build only on this machine")
    space = full_space(data.samples.g, data.samples.m, data.field_uT, data.dip_deg, "iso",
                       "data")
    runs = [run_iso(kern, space.objective, space.lb, space.ub, 3, ISO_OPTIONS["data"])
            for kern in found]
    for other in runs[1:]:
        for a, b in zip(other, runs[0], strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("search", ["data", "paper"])
def test_the_compiled_iso_loop_follows_the_numpy_loop(search):
    """Same draws, same decisions: the trajectories agree to rounding (the pinned-result
    test's 1e-9), not only the end."""
    d = full_attitude(200, seed=1)
    space = full_space(d.samples.g, d.samples.m, d.field_uT, d.dip_deg, "iso", search)
    ours = iso(space.objective, space.lb, space.ub, iterations=40, seed=7,
               options=ISO_OPTIONS[search])
    ref = iso(space.objective, space.lb, space.ub, iterations=40, seed=7,
              options=ISO_OPTIONS[search], reference=True)
    np.testing.assert_allclose(ours.history, ref.history, rtol=1e-9)
    np.testing.assert_allclose(ours.x, ref.x, rtol=1e-9, atol=1e-12)
    assert ours.evaluations == ref.evaluations


@pytest.mark.parametrize("options", [ISOOptions(), ISOOptions(vertical="paper"),
                                     ISOOptions(intensity_cap=None, p_horizontal=0.5)])
def test_the_compiled_iso_loop_is_exact_on_an_exact_objective(options):
    """On an objective whose values are exact (integers) the loop's only roundings are
    its own: the kernel's element-wise steps are numpy's, and its short sums (S_i, D_i)
    differ at most in the last bits, which a 40-iteration run on this objective does not
    turn into a different decision.  NaNs (a member off the objective's domain) follow
    numpy's rules: never accepted, and the history shows them as numpy would."""
    lb, ub = np.full(6, -5.0), np.full(6, 5.0)

    def staircase(pop):
        f = np.sum(np.floor(np.abs(pop - 1.3) * 8.0), axis=1)
        f[pop[:, 0] > 4.5] = np.nan
        return f

    a = run_iso(kernels(), staircase, lb, ub, 11, options, iterations=40)
    b = run_iso(None, staircase, lb, ub, 11, options, iterations=40)
    for ours, ref in zip(a, b, strict=True):
        np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12, equal_nan=True)


def test_a_callable_objective_still_works_with_the_compiled_loop():
    """Any objective (here a plain function) is called as before."""
    res = iso(lambda pop: np.sum((pop - 0.5) ** 2, axis=1), np.zeros(4), np.ones(4),
              iterations=30, seed=2)
    assert res.history.shape == (30,) and np.all(np.diff(res.history) <= 0)
    assert res.fun == pytest.approx(float(np.sum((res.x - 0.5) ** 2)), rel=1e-12)


def test_no_noise_truth_is_still_a_zero_objective():
    """Issue 19's check through the kernel: the truth on noise-free data is 0 to ε."""
    truth = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
    d = full_attitude(300, seed=5, truth=truth)
    obj = PaperObjective(d.samples.g, d.samples.m, d.field_uT, d.dip_deg)
    theta = pack(truth.K, truth.b)
    assert obj(theta)[0] <= RTOL * quadric_scale(obj, theta)
