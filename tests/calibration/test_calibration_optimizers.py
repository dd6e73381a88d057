"""The paper's population optimisers: PSO, SO and ISO, and their building blocks."""

from __future__ import annotations

import numpy as np
import pytest

from bench.calibration.objective import PaperObjective
from bench.calibration.optimizers import OPTIMIZERS, ISOOptions, PSOOptions, iso
from bench.calibration.optimizers.base import expert_indices, practice_step
from bench.calibration.optimizers.iso import tent_opposition_init, tent_orbit
from bench.calibration.optimizers.so import learn_from_experts
from bench.calibration.params import pack, paper_bounds
from bench.calibration.search import ISO_OPTIONS, full_space
from sim_drivers.datasets import full_attitude
from sim_drivers.physics import SensorErrors

CENTRE = np.array([0.3, -0.7, 1.1, -1.4, 0.05, 0.9])
LB6, UB6 = -2.0 * np.ones(6), 2.0 * np.ones(6)


def sphere(pop):
    """A shifted sphere: minimum 0 at CENTRE, inside bounds centred on 0."""
    return np.sum((np.atleast_2d(pop) - CENTRE) ** 2, axis=1)


class Recorder:
    """Wraps an objective: counts every candidate and checks each lies within the bounds."""

    def __init__(self, f, lb, ub):
        self.f, self.lb, self.ub = f, lb, ub
        self.rows = 0
        self.calls = 0
        self.out_of_bounds = 0

    def __call__(self, pop):
        pop = np.atleast_2d(pop)
        self.rows += len(pop)
        self.calls += 1
        self.out_of_bounds += int(np.sum(np.any((pop < self.lb) | (pop > self.ub), axis=1)))
        return self.f(pop)


def run(name, f=sphere, lb=LB6, ub=UB6, population=12, iterations=40, seed=0, **kw):
    return OPTIMIZERS[name](f, lb, ub, population=population, iterations=iterations,
                            seed=seed, **kw)


# --- convergence ------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "tol"), [("pso", 1e-5), ("so", 1e-2), ("iso", 1e-2)])
def test_converges_on_a_shifted_sphere(name, tol):
    res = run(name, population=20, iterations=200, seed=3)
    assert np.max(np.abs(res.x - CENTRE)) < tol
    assert res.fun == pytest.approx(float(sphere(res.x)[0]), rel=1e-12, abs=1e-300)
    assert res.method == name and res.seed == 3


@pytest.fixture(scope="module")
def small_calibration():
    truth = SensorErrors(mag_noise_uT=0.0, accel_noise_ms2=0.0)
    d = full_attitude(60, seed=1, truth=truth)
    return PaperObjective(d.samples.g, d.samples.m, d.field_uT, d.dip_deg), pack(truth.K,
                                                                                 truth.b)


@pytest.mark.parametrize(("name", "iterations", "k_tol", "b_tol_uT"),
                         [("pso", 800, 1e-4, 1e-3), ("so", 1500, 0.01, 0.05),
                          ("iso", 1500, 0.05, 0.2)])
def test_finds_a_noise_free_calibration_in_the_paper_bounds(small_calibration, name,
                                                             iterations, k_tol, b_tol_uT):
    objective, truth = small_calibration
    lb, ub = paper_bounds()
    res = run(name, objective, lb, ub, population=20, iterations=iterations, seed=2)
    assert np.max(np.abs(res.x[:9] - truth[:9])) < k_tol
    assert np.max(np.abs(res.x[9:] - truth[9:])) < b_tol_uT
    start = objective(lb + np.random.default_rng(0).random((20, 12)) * (ub - lb)).min()
    assert res.fun < 1e-3 * start


# --- determinism ------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["pso", "so", "iso"])
def test_same_seed_is_bit_identical(name):
    a, b = run(name, seed=7), run(name, seed=7)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.history, b.history)
    assert a.fun == b.fun and a.evaluations == b.evaluations


# Seed 7, 20 × 30 on 200 full-attitude samples (seed 1): the objective and θ = (vec K, b)
# each search ended at, as computed before the loops were rewritten for speed (issue 20,
# item 6), which left them bit-identical on this machine.  Another CPU's BLAS kernels
# and SIMD sin/cos round the last bits differently; 30 iterations from the start meet no
# greedy comparison within rounding of a tie, so those bits stay bits: rtol 1e-9.
PINNED = {
    ("pso", "data"): (254926.62769840154, [
        0.7928953320459041, 0.09446363406154733, 0.06934556576097967, -0.03244465385372355,
        1.147219045171293, -0.008577113417114413, 0.0557252291254193, -0.08075563776734032,
        0.9838970649152216, 4.249495979248433, -17.743574522449126, 9.1749222130742,
    ]),
    ("pso", "paper"): (96360.34216323955, [
        0.9629714821564604, 0.011793142270021192, 0.024832250314025944, -0.0337525474568003,
        1.0526025449416583, 0.11047968457283597, 0.02004606238642026, -0.19127248341795366,
        0.9385978454819914, 15.063167327464647, -20.411631497206805, 4.336685826552146,
    ]),
    ("so", "data"): (2004.897909924767, [
        0.9700691643485586, -0.014206209928491184, 0.006327728661299237, -0.01045083411241519,
        1.0335982884676864, -0.016126038566796494, 0.008770560486805667, -0.01380000927729775,
        0.9786896238025709, 13.99141297248565, -21.006810661590904, 6.1990023465171085,
    ]),
    ("so", "paper"): (312145.8158600269, [
        0.9710468473674463, 0.13780321435041804, -0.013992780582114228, 0.1595088445193004,
        0.7993682300243701, 0.09353798459504438, -0.085367233127302, 0.08148971087815295,
        0.8799269244851947, 5.50094013931032, -9.48467747768593, 5.0235211325217195,
    ]),
    ("iso", "data"): (15644.399285974738, [
        0.9710533367603208, 0.007111020534997202, 0.00741327865355688, -0.019878454535990703,
        1.0314854055509068, -0.011073136160394095, 0.010762784910715762, -0.026080716320401286,
        0.9757076638059894, 13.863350985667841, -20.552021994360274, 6.417971254330124,
    ]),
    ("iso", "paper"): (635411.2169296495, [
        0.7694646833602786, -0.6087808701559624, -0.23836603074808238, -0.20405045591167958,
        0.8138361963939486, -0.7080214830617537, 0.23587845385316686, 0.619734283316397,
        0.4259052595162758, 17.459723915048023, -21.950171334179913, 3.3006650504218484,
    ]),
}


@pytest.mark.parametrize(("name", "search"), sorted(PINNED))
def test_a_seeded_search_gives_the_pinned_result(name, search):
    d = full_attitude(200, seed=1)
    space = full_space(d.samples.g, d.samples.m, d.field_uT, d.dip_deg, name, search)
    options = {"options": ISO_OPTIONS[search]} if name == "iso" else {}
    res = run(name, space.objective, space.lb, space.ub, population=20, iterations=30,
              seed=7, **options)
    fun, theta = PINNED[(name, search)]
    assert res.fun == pytest.approx(fun, rel=1e-9)
    np.testing.assert_allclose(space.to_model(res.x), theta, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["pso", "so", "iso"])
def test_different_seeds_give_different_trajectories(name):
    a, b = run(name, seed=1), run(name, seed=2)
    assert not np.array_equal(a.history, b.history)
    assert not np.array_equal(a.x, b.x)


def test_seed_does_not_leak_into_global_state():
    np.random.seed(123)
    expected = np.random.random()
    np.random.seed(123)
    run("iso", seed=5)
    run("pso", seed=5)
    assert np.random.random() == expected


# --- history, evaluations, bounds -------------------------------------------------------

@pytest.mark.parametrize("name", ["pso", "so", "iso"])
def test_history_is_non_increasing_with_one_entry_per_iteration(name):
    res = run(name, iterations=37)
    assert res.history.shape == (37,)
    assert np.all(np.diff(res.history) <= 0)
    assert res.history[-1] == res.fun


@pytest.mark.parametrize(("name", "expected"), [
    ("pso", lambda n, t: n * (t + 1)),
    ("so", lambda n, t: n * (2 * t + 1)),
    ("iso", lambda n, t: 2 * n + n * t),
])
def test_evaluation_count(name, expected):
    n, t = 9, 23
    rec = Recorder(sphere, LB6, UB6)
    res = run(name, rec, population=n, iterations=t)
    assert res.evaluations == expected(n, t)
    assert rec.rows == res.evaluations


def test_iso_evaluation_count_without_opposition():
    n, t = 9, 23
    rec = Recorder(sphere, LB6, UB6)
    res = iso(rec, LB6, UB6, population=n, iterations=t, seed=0,
              options=ISOOptions(opposition=False))
    assert res.evaluations == rec.rows == n + n * t


@pytest.mark.parametrize("name", ["pso", "so", "iso"])
def test_every_candidate_stays_within_bounds(name):
    # Asymmetric bounds with the optimum outside them: the search presses on the edge.
    lb = np.array([-1.0, -3.0, 0.5, -2.0, 1.0, -0.5])
    ub = np.array([2.0, -1.0, 3.0, 1.0, 4.0, 0.5])
    lb0, ub0 = lb.copy(), ub.copy()
    shifted = lambda p: sphere(p) + np.sum(np.atleast_2d(p), axis=1)  # noqa: E731
    rec = Recorder(shifted, lb, ub)
    res = run(name, rec, lb, ub, iterations=60)
    assert rec.out_of_bounds == 0
    assert np.all(res.x >= lb) and np.all(res.x <= ub)
    np.testing.assert_array_equal(lb, lb0)
    np.testing.assert_array_equal(ub, ub0)


@pytest.mark.parametrize("name", ["pso", "so", "iso"])
def test_objective_is_called_once_per_batch(name):
    """The optimisers hand whole populations to the objective (the vectorised path)."""
    n, t = 8, 15
    rec = Recorder(sphere, LB6, UB6)
    run(name, rec, population=n, iterations=t)
    assert rec.calls == {"pso": t + 1, "so": 2 * t + 1, "iso": t + 1}[name]


def test_pso_options_change_the_run():
    a = run("pso", seed=4)
    b = run("pso", seed=4, options=PSOOptions(c1=1.0, c2=1.0, w_start=0.7, w_end=0.7))
    assert not np.array_equal(a.history, b.history)


# --- SO building blocks -----------------------------------------------------------------

def test_expert_is_strictly_better_or_the_best_itself():
    rng = np.random.default_rng(0)
    for _ in range(200):
        fitness = rng.normal(size=15)
        picked = expert_indices(fitness, rng.random(15))
        best = int(np.argmin(fitness))
        for i, j in enumerate(picked):
            if i == best:
                assert j == best
            else:
                assert fitness[j] < fitness[i]


def test_expert_with_ties_is_never_equal_or_worse_unless_best():
    fitness = np.array([3.0, 1.0, 3.0, 2.0, 1.0, 5.0, 2.0])
    rng = np.random.default_rng(1)
    for _ in range(200):
        picked = expert_indices(fitness, rng.random(len(fitness)))
        for i, j in enumerate(picked):
            if fitness[i] == fitness.min():
                assert fitness[j] == fitness.min()
            else:
                assert fitness[j] < fitness[i]


def test_expert_draw_covers_every_better_member():
    fitness = np.array([4.0, 0.0, 3.0, 1.0, 2.0])  # member 0 is the worst
    u = np.linspace(0.0, np.nextafter(1.0, 0.0), 400)
    picks = {int(expert_indices(fitness, np.full(5, v))[0]) for v in u}
    assert picks == {1, 2, 3, 4}


def test_practice_step_formula():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(6, 4))
    r = rng.random((6, 4))
    lb, ub = -np.ones(4), 3.0 * np.ones(4)
    branch = np.array([True, False, True, False, False, True])
    t = 7
    out = practice_step(x, t, lb, ub, r, branch)
    for i in range(6):
        if branch[i]:
            expected = x[i] + (1.0 - 2.0 * r[i]) / t * x[i]
        else:
            expected = x[i] + (lb + r[i] * (ub - lb)) / t
        np.testing.assert_allclose(out[i], expected, rtol=1e-14)


def test_learning_from_experts_moves_the_best_towards_zero_at_most():
    """For the best member E = x, so x' = x + r(x − I·x) = (1 + r(1 − I))·x with I ∈ {1, 2}:
    each coordinate keeps its sign and shrinks by a factor in (0, 1]."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(10, 5)) + 3.0
    fx = np.arange(10.0)
    for _ in range(20):
        ratio = learn_from_experts(x, fx, rng)[0] / x[0]
        assert np.all(ratio > 0.0) and np.all(ratio <= 1.0)


def test_learning_from_experts_moves_towards_the_expert():
    """x' = x + r(E − I·x), I ∈ {1, 2}: with x = 2 and experts at 0 or 2 every coordinate
    lands in [−2, 2]; the second member, whose only expert is the best at 0, moves to
    2 − 2rI < 2 in every coordinate."""
    rng = np.random.default_rng(4)
    x = np.vstack([np.zeros(3), np.full((5, 3), 2.0)])
    fx = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    for _ in range(20):
        cand = learn_from_experts(x, fx, rng)
        np.testing.assert_array_equal(cand[0], 0.0)
        assert np.all(cand[1:] >= -2.0) and np.all(cand[1:] <= 2.0)
        assert np.all(cand[1] < 2.0)


# --- ISO building blocks ----------------------------------------------------------------

def tent(z, alpha):
    return np.where(z < alpha, z / alpha, (1.0 - z) / (1.0 - alpha))


def test_tent_orbit_stays_inside_the_open_unit_interval():
    z = tent_orbit(5000, 12, 0.7, np.random.default_rng(0))
    assert z.shape == (5000, 12)
    assert np.all(z > 0.0) and np.all(z < 1.0)
    late = z[-1000:]
    assert np.all(late.std(axis=0) > 0.1)  # still chaotic, not collapsed to a point
    assert len(np.unique(late)) > 0.99 * late.size


def test_tent_orbit_follows_the_tent_map():
    alpha = 0.7
    z = tent_orbit(400, 5, alpha, np.random.default_rng(1))
    follows = np.isclose(z[1:], tent(z[:-1], alpha), rtol=0, atol=1e-9)
    assert follows.mean() > 0.99  # only the guard's rare restarts break the orbit


def test_tent_orbit_with_alpha_one_half_does_not_collapse():
    """Binary floating point makes z ← 2z (mod reflection) reach 0 in ~50 steps; the guard
    must restart those coordinates instead of returning zeros."""
    z = tent_orbit(1000, 6, 0.5, np.random.default_rng(2))
    assert np.all(z > 0.0) and np.all(z < 1.0)
    assert np.all(z[-200:].std(axis=0) > 0.1)
    # the unguarded map really would collapse: confirm the premise of the guard
    w = np.random.default_rng(2).random(6)
    for _ in range(100):
        w = tent(w, 0.5)
    assert np.all((w == 0.0) | (w == 1.0))


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.2, 1.5])
def test_tent_orbit_rejects_alpha_outside_the_unit_interval(alpha):
    with pytest.raises(ValueError):
        tent_orbit(5, 2, alpha, np.random.default_rng(0))


def test_tent_opposition_init_keeps_the_best_half():
    n, options = 10, ISOOptions()
    lb, ub = LB6, UB6 + np.arange(6)  # not symmetric, so opposites differ from negatives
    rec = Recorder(sphere, lb, ub)
    x, fx, evaluations = tent_opposition_init(rec, lb, ub, n, np.random.default_rng(5),
                                              options)
    assert evaluations == rec.rows == 2 * n
    z = tent_orbit(n, 6, options.tent_alpha, np.random.default_rng(5), options.tent_burn_in)
    chaotic = lb + z * (ub - lb)
    both = np.vstack([chaotic, lb + ub - chaotic])
    f_both = sphere(both)
    np.testing.assert_allclose(np.sort(fx), np.sort(f_both)[:n], rtol=1e-15)
    np.testing.assert_allclose(fx, sphere(x), rtol=1e-15)
    for row in x:
        assert np.any(np.all(both == row, axis=1))


def test_tent_opposition_init_without_opposition():
    rec = Recorder(sphere, LB6, UB6)
    x, fx, evaluations = tent_opposition_init(rec, LB6, UB6, 7, np.random.default_rng(6),
                                              ISOOptions(opposition=False))
    assert evaluations == rec.rows == 7
    assert x.shape == (7, 6)
    np.testing.assert_allclose(fx, sphere(x))


@pytest.mark.parametrize("options", [
    ISOOptions(vertical="paper"),
    ISOOptions(intensity_cap=None),
    ISOOptions(p_vertical=0.0),
    ISOOptions(p_horizontal=0.0, p_vertical=1.0),
    ISOOptions(tent_alpha=0.5, opposition=False),
], ids=["paper-vertical", "no-cap", "no-vertical", "vertical-only", "alpha-half"])
def test_iso_variants_run_and_stay_finite(options):
    rec = Recorder(sphere, LB6, UB6)
    res = iso(rec, LB6, UB6, population=12, iterations=80, seed=3, options=options)
    assert np.all(np.isfinite(res.x)) and np.isfinite(res.fun)
    assert np.all(np.isfinite(res.history)) and np.all(np.diff(res.history) <= 0)
    assert rec.out_of_bounds == 0
    assert res.fun < 0.1 * res.history[0] + 1e-12


def test_iso_variants_differ_from_the_default():
    base = run("iso", seed=3, iterations=60)
    for options in (ISOOptions(vertical="paper"), ISOOptions(p_vertical=0.0)):
        other = run("iso", seed=3, iterations=60, options=options)
        assert not np.array_equal(base.history, other.history)


def test_iso_on_the_paper_objective_improves_on_its_start(small_calibration):
    objective, _ = small_calibration
    lb, ub = paper_bounds()
    res = iso(objective, lb, ub, population=10, iterations=30, seed=0)
    assert res.history[-1] < res.history[0]
    assert np.all(res.x >= lb) and np.all(res.x <= ub)


@pytest.mark.parametrize("intensity", ["linked", "member", "dimension"])
def test_learning_from_experts_is_the_published_step(intensity):
    """x' = x + r ⊙ (E − I ⊙ x), with the draws in their documented order (the step is
    written in place for speed; this is the formula it must equal)."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(9, 5))
    fx = rng.normal(size=9)
    got = learn_from_experts(x.copy(), fx, np.random.default_rng(11), intensity)
    again = np.random.default_rng(11)
    experts = x[expert_indices(fx, again.random(9))]
    scalar = again.random(9) < 0.5
    member_r, dim_r = again.random((9, 1)), again.random((9, 5))
    per_dim, per_member = again.integers(1, 3, (9, 5)), again.integers(1, 3, (9, 1))
    r = np.where(scalar[:, None], member_r, dim_r)
    one = {"linked": scalar[:, None], "member": True, "dimension": False}[intensity]
    factor = np.where(one, per_member, per_dim)
    np.testing.assert_array_equal(got, x + r * (experts - factor * x))
