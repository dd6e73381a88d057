"""``calibrate(samples, method=…)``: one entry point and one result type for every solver.

Methods: ``pso``, ``so``, ``iso`` (the paper's optimisers on its objective), ``lm`` (the
classical fit) and ``auto`` (what a lab certifies with, see ``auto.py``).

Whatever the method, the same steps run around it, each of which used to let a wrong
calibration through with exit 0 (issue 9):

1. gross outliers are removed first (``screening.py``);
2. the optimisers search a box derived from the data and report parameters that end at
   its bounds (``bounds.py``);
3. temperature is modelled or at least checked (``thermal.py``);
4. the handedness rule is applied (``handedness.py``);
5. observability is assessed and everything found is in the result: ``outliers``,
   ``bound_hits``, ``thermal``, ``notes`` and ``warnings``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from bench.calibration import convergence, handedness, screening
from bench.calibration import lm as classical
from bench.calibration import thermal as temperature
from bench.calibration.auto import AutoFit, solve
from bench.calibration.metrics import field_metrics
from bench.calibration.observability import Observability, assess
from bench.calibration.optimizers import OPTIMIZERS
from bench.calibration.optimizers.base import IterationCallback, OptimizerResult
from bench.calibration.params import pack, unpack
from bench.calibration.reduced import _fit_ellipse, fit_planar
from bench.calibration.residuals import FieldResiduals
from bench.calibration.screening import Outliers
from bench.calibration.search import (
    ISO_OPTIONS,
    SEARCHES,
    SearchSpace,
    full_space,
    planar_space,
)
from bench.calibration.thermal import Thermal
from bench.errors import UserInputError
from bench.reference.samples import MIN_SAMPLES, SampleSet

Array = NDArray[np.float64]
METHODS = ("pso", "so", "iso", "lm", "auto")
THERMAL_MODES = temperature.MODES
SEARCH_BOXES = SEARCHES
NOT_A_FIT = "the solution does not fit the data"  # observability's verdict on a failed search


@dataclass
class CalibrationResult:
    method: str
    model: str  # "full" (12 parameters) or "planar" (in-plane sub-model)
    K: Array
    b: Array
    field_ref_uT: float
    dip_ref_deg: float
    metrics: dict[str, float]
    observability: Observability
    runtime_s: float
    evaluations: int
    seed: int | None
    history: Array | None = None
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    outliers: Outliers = field(default_factory=Outliers)
    bound_hits: list[str] = field(default_factory=list)
    thermal: Thermal = field(default_factory=lambda: Thermal("off"))

    def to_json(self) -> dict:
        """The ``--json`` contract of ``magbench calibrate``."""
        return {
            "method": self.method,
            "model": self.model,
            "K": self.K.tolist(),
            "b": self.b.tolist(),
            "field_ref_uT": self.field_ref_uT,
            "dip_ref_deg": self.dip_ref_deg,
            "metrics": self.metrics,
            "observability": self.observability.to_dict(),
            "runtime_s": self.runtime_s,
            "evaluations": self.evaluations,
            "seed": self.seed,
            "notes": list(self.notes),
            "warnings": list(self.warnings),
            "outliers": self.outliers.to_dict(),
            "bound_hits": list(self.bound_hits),
            "thermal": self.thermal.to_dict(),
        }


@dataclass
class _Solution:
    theta: Array
    evaluations: int
    runtime_s: float
    model: str = "full"
    history: Array | None = None
    bound_hits: list[str] = field(default_factory=list)


def calibrate(samples: SampleSet, method: str = "auto", *, field_uT: float, dip_deg: float,
              seed: int | None = None, population: int = 20, iterations: int = 600,
              robust_loss: str | None = None, thermal: str = "auto",
              search: str = "data", progress: IterationCallback | None = None
              ) -> CalibrationResult:
    """Solve for K and b with the chosen method.

    ``thermal`` is ``auto``, ``off`` or ``linear`` (see ``thermal.py``); ``search`` how
    the optimisers search (``search.py``): ``data`` (coordinates and box from the data) or
    ``paper`` (eq. 12's box, ±2 and ±50 µT, in plain coordinates, ISO's literal eq. 17).
    ``progress(done, iterations)`` hears a population search's iterations (about 100 calls
    a search; auto's only if it falls back to ISO); the result does not depend on it.
    """
    _check_arguments(samples, method, population, iterations, thermal, search)
    start = time.perf_counter()
    kept, outliers = screening.screen(samples, field_uT, dip_deg)
    if len(kept) < MIN_SAMPLES:
        raise UserInputError(
            f"only {len(kept)} samples remain after removing {outliers.count} outliers; a "
            f"calibration needs at least {MIN_SAMPLES} — check the sensor and record again")
    notes = [n for n in [outliers.note()] if n]
    warnings = [w for w in [screening.warning(outliers, len(samples))] if w]
    g, m = kept.g, kept.m
    # auto's solution; for the other methods, the data's own noise level and disturbed
    # stretches, which the checks below need
    auto = solve(kept, field_uT, dip_deg, seed, population, iterations,
                 notes if method == "auto" else None, global_search=method == "auto",
                 progress=progress if method == "auto" else None)
    if method in OPTIMIZERS:
        sol = _optimise(kept, method, field_uT, dip_deg, seed, population, iterations, search,
                        auto, progress)
    elif method == "lm":
        sol = _classical(kept, field_uT, dip_deg, robust_loss, auto, notes)
    else:
        sol = _Solution(auto.theta, auto.evaluations, 0.0, auto.model, auto.history)
    _check_invertible(method, sol.theta)
    if thermal == "linear" and sol.model == "planar":
        raise UserInputError("--thermal linear needs full-attitude data: the single-axis "
                             "sub-model has no thermal terms; use --thermal auto")
    residuals = FieldResiduals(g, m, field_uT, dip_deg)
    channels = auto.channels if method == "auto" else list(residuals.raw(sol.theta))
    step = temperature.step(thermal, method in ("lm", "auto") and sol.model == "full", g, m,
                            kept.temp_c, sol.theta, channels, ~auto.disturbed, auto.noise_uT,
                            field_uT, dip_deg)
    notes += step.notes
    warnings += step.warnings
    K, b = unpack(step.theta)
    if sol.model == "planar":
        hand = handedness.planar(K, auto.handedness_from_data)
    else:
        K, hand = handedness.resolve(K, residuals.g_unit)
    m_ref = step.thermal.raw_at_reference(m, kept.temp_c, b)
    observability = _observability(g, m_ref, K, b, field_uT, dip_deg, auto, sol.model, hand)
    if method in OPTIMIZERS:
        _judge_convergence(observability, g, m, pack(K, b), auto, sol.model, field_uT,
                           dip_deg)
    if any(msg.startswith(NOT_A_FIT) for msg in observability.unobservable):
        observability.identifiable = False  # no fit identifies anything
    observability.identified = _identified(observability, sol.model)
    notes += hand.notes()
    warnings += hand.warnings()
    warnings += [f"{msg}; do not use this calibration (try --method auto)"
                 for msg in observability.unobservable if msg.startswith(NOT_A_FIT)]
    if sol.bound_hits:
        warnings.append(f"{', '.join(sol.bound_hits)} ended within 1 % of the search box's "
                        "bound: the solution may lie outside it")
    if sol.model == "planar":
        notes.append("fitted the identifiable sub-model: the map from the raw ellipse to the "
                     "heading plane (normal to the rotation axis gravity gives); heading "
                     "reference, axial offset and axial scale held at prior values")
    runtime = time.perf_counter() - start if method == "auto" else sol.runtime_s
    return CalibrationResult(
        method, sol.model, K, b, float(field_uT), float(dip_deg),
        field_metrics(g, m_ref, K, b, field_uT, dip_deg), observability, runtime,
        sol.evaluations + step.evaluations, seed, sol.history, notes, warnings, outliers,
        sol.bound_hits, step.thermal)


def _check_arguments(samples: SampleSet, method: str, population: int, iterations: int,
                     thermal: str, search: str) -> None:
    if method not in METHODS:
        raise UserInputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if population < 4 or iterations < 1:
        raise UserInputError("--population must be at least 4 and --iterations at least 1")
    if thermal not in THERMAL_MODES:
        raise UserInputError(f"--thermal {thermal}: choose one of {', '.join(THERMAL_MODES)}")
    if search not in SEARCH_BOXES:
        raise UserInputError(f"--search {search}: choose one of {', '.join(SEARCH_BOXES)}")
    if thermal == "linear":
        if samples.temp_c is None:
            raise UserInputError("--thermal linear needs a temp_c column in the samples")
        if method in OPTIMIZERS:
            raise UserInputError(f"--thermal linear is fitted by lm and auto, not {method}; "
                                 "choose one of them or --thermal auto")


def _optimise(samples: SampleSet, method: str, field_uT: float, dip_deg: float,
              seed: int | None, population: int, iterations: int, search: str,
              auto: AutoFit, progress: IterationCallback | None = None) -> _Solution:
    """A population optimiser on the paper's objective, on the model ``auto`` chose: the
    full model, or on one-axis data the planar sub-model (eq. 4 on the in-plane field;
    eq. 7 fixes the axial field's prior and, on a spin, the in-plane mirror, and says
    nothing else the data determine).  Where and how it searches: ``search.py``."""
    g, m = samples.g, samples.m

    def run(space: SearchSpace) -> OptimizerResult:
        options = {"options": ISO_OPTIONS[search]} if method == "iso" else {}
        return OPTIMIZERS[method](space.objective, space.lb, space.ub, population=population,
                                  iterations=iterations, seed=seed, callback=progress,
                                  every=progress_every(iterations), **options)

    if auto.model == "planar" and auto.single is not None:
        found: list[tuple[OptimizerResult, SearchSpace]] = []
        plane = auto.single.plane

        def ellipse(p: Array, radius: float, sqrt_w: Array) -> tuple[Array, int]:
            space = planar_space(p, radius, plane.basis @ plane.centre, method, search)
            opt = run(space)
            found.append((opt, space))
            return space.to_model(opt.x), opt.evaluations

        fit = fit_planar(g, m, auto.single, field_uT, dip_deg, ellipse=ellipse)
        opt, space = found[0]
        return _Solution(fit.theta, fit.evaluations, opt.runtime_s, "planar", opt.history,
                         space.hits(opt.x))
    space = full_space(g, m, field_uT, dip_deg, method, search)
    opt = run(space)
    return _Solution(space.to_model(opt.x), opt.evaluations, opt.runtime_s,
                     history=opt.history, bound_hits=space.hits(opt.x))


def _classical(samples: SampleSet, field_uT: float, dip_deg: float, robust_loss: str | None,
               auto: AutoFit, notes: list[str]) -> _Solution:
    """``lm``: the classical fit of the model ``auto`` chose, on every sample kept."""
    g, m = samples.g, samples.m
    t0 = time.perf_counter()
    if auto.model == "planar" and auto.single is not None:
        ellipse = None if robust_loss is None else robust_ellipse(robust_loss)
        fit = fit_planar(g, m, auto.single, field_uT, dip_deg, ellipse=ellipse)
        return _Solution(fit.theta, fit.evaluations, time.perf_counter() - t0, "planar")
    lm_fit = classical.calibrate_lm(g, m, field_uT, dip_deg, loss=robust_loss or "linear")
    if lm_fit.start != "ellipsoid":
        notes.append("the ellipsoid fit failed; started from the mean reading")
    return _Solution(lm_fit.theta, lm_fit.evaluations, time.perf_counter() - t0)


def robust_ellipse(loss: str):
    """The planar ellipse fitted with a robust loss: least squares first, then ``loss``
    with the scale its residuals give (as ``lm.calibrate_lm`` does for the full model)."""

    def fit(p: Array, radius: float, sqrt_w: Array) -> tuple[Array, int]:
        start, evaluations = _fit_ellipse(p, radius, sqrt_w)

        def residual(q: Array) -> Array:
            S = np.array([[q[0], q[1]], [q[1], q[2]]])
            return (np.linalg.norm((p - q[3:]) @ S.T, axis=1) - radius) * sqrt_w

        res = least_squares(residual, start, loss=loss, method="trf", x_scale="jac",
                            f_scale=classical.robust_scale(residual(start)), max_nfev=2000)
        return res.x, evaluations + int(res.nfev)

    return fit


def _judge_convergence(obs: Observability, g: Array, m: Array, theta: Array, auto: AutoFit,
                       model: str, field_uT: float, dip_deg: float) -> None:
    """An optimiser's result against the classical optimum of the same model,
    ``auto``'s fit (``convergence.py``): neither within the noise of its residuals nor
    as good on the paper's objective, the result is no calibration."""
    if any(msg.startswith(NOT_A_FIT) for msg in obs.unobservable):
        return  # said already, more plainly
    axis = auto.single.axis if auto.single is not None else None
    verdict = convergence.check(g, m, theta, auto.theta, model, axis, field_uT, dip_deg,
                                clean=~auto.disturbed)
    if not verdict.converged:
        obs.unobservable.append(verdict.message())
        obs.identifiable = False


def _identified(obs: Observability, model: str) -> str:
    """What the data identified: ``full`` (all 12), ``heading-plane`` (the planar
    sub-model, fitted) or ``none``."""
    if obs.identifiable:
        return "full"
    failed = any(msg.startswith(NOT_A_FIT) for msg in obs.unobservable)
    return "heading-plane" if model == "planar" and not failed else "none"


def progress_every(iterations: int) -> int:
    """Iterations between progress calls: about 100 a search, whatever its length."""
    return max(1, iterations // 100)


def _check_invertible(method: str, theta: Array) -> None:
    K, _ = unpack(theta)
    if not np.all(np.isfinite(theta)) or abs(np.linalg.det(K)) < 1e-9:
        raise UserInputError(
            f"{method}: the solution K cannot be inverted; the data do not determine the "
            "model — record more attitudes or try --method auto")


def _observability(g: Array, m: Array, K: Array, b: Array, field_uT: float, dip_deg: float,
                   auto: AutoFit, model: str, hand: handedness.Handedness) -> Observability:
    residuals = FieldResiduals(g, m, field_uT, dip_deg)
    obs = assess(residuals, pack(K, b), noise_uT=auto.noise_uT, judge_fit=model == "full")
    extra = hand.unobservable()
    obs.unobservable.extend(extra)
    if extra:
        obs.identifiable = False
    return obs


__all__ = ["METHODS", "SEARCH_BOXES", "THERMAL_MODES", "CalibrationResult", "calibrate"]
