"""``calibrate(samples, method=…)``: one entry point and one result type for every solver.

Methods: ``pso``, ``so``, ``iso`` (the paper's optimisers on its objective), ``lm`` (the
classical fit) and ``auto`` (what a lab certifies with: observability check, then the
classical fit or the reduced single-axis model, robust re-weighting when residuals show
disturbed stretches, and a global ISO search only if the local solver fails).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bench.calibration import lm as classical
from bench.calibration.disturbance import axial_residual, flag_disturbed
from bench.calibration.metrics import disturbed_stretches, field_metrics
from bench.calibration.objective import PaperObjective
from bench.calibration.observability import Observability, assess, rotation_axis
from bench.calibration.optimizers import OPTIMIZERS
from bench.calibration.params import pack, paper_bounds, unpack
from bench.calibration.reduced import fit_planar, plane_basis
from bench.calibration.residuals import FieldResiduals
from bench.errors import UserInputError
from bench.samples import SampleSet

Array = NDArray[np.float64]
METHODS = ("pso", "so", "iso", "lm", "auto")
GROSS_FIELD_ERROR_UT = 5.0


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
        }


def calibrate(samples: SampleSet, method: str = "auto", *, field_uT: float, dip_deg: float,
              seed: int | None = None, population: int = 20, iterations: int = 600,
              robust_loss: str | None = None) -> CalibrationResult:
    """Solve for K and b with the chosen method."""
    if method not in METHODS:
        raise UserInputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if population < 4 or iterations < 1:
        raise UserInputError("--population must be at least 4 and --iterations at least 1")
    g, m = samples.g, samples.m
    residuals = FieldResiduals(g, m, field_uT, dip_deg)
    start = time.perf_counter()
    notes: list[str] = []
    history = None
    model = "full"
    if method in OPTIMIZERS:
        objective = PaperObjective(g, m, field_uT, dip_deg)
        lb, ub = paper_bounds()
        opt = OPTIMIZERS[method](objective, lb, ub, population=population,
                                 iterations=iterations, seed=seed)
        theta, evaluations, history = opt.x, opt.evaluations, opt.history
        runtime = opt.runtime_s
    elif method == "lm":
        fit = classical.calibrate_lm(g, m, field_uT, dip_deg, loss=robust_loss or "linear")
        theta, evaluations = fit.theta, fit.evaluations
        if fit.start != "ellipsoid":
            notes.append("the ellipsoid fit failed; started from the mean reading")
        runtime = time.perf_counter() - start
    else:
        theta, evaluations, model, history = _auto(samples, residuals, field_uT, dip_deg,
                                                   seed, population, iterations, notes)
        runtime = time.perf_counter() - start
    K, b = unpack(theta)
    if not np.all(np.isfinite(theta)) or abs(np.linalg.det(K)) < 1e-9:
        raise UserInputError(
            f"{method}: the solution K cannot be inverted; the data do not determine the "
            "model — record more attitudes or try --method auto")
    observability = assess(residuals, theta, noise_uT=data_noise(samples, residuals))
    if model == "planar":
        notes.append("fitted the identifiable sub-model: in-plane offset and 2×2 shape; "
                     "axial offset and scale held at prior values")
    return CalibrationResult(method, model, K, b, float(field_uT), float(dip_deg),
                             field_metrics(g, m, K, b, field_uT, dip_deg), observability,
                             runtime, evaluations, seed, history, notes)


def _auto(samples: SampleSet, residuals: FieldResiduals, field_uT: float, dip_deg: float,
          seed: int | None, population: int, iterations: int, notes: list[str]
          ) -> tuple[Array, int, str, Array | None]:
    g, m = samples.g, samples.m
    axis = rotation_axis(m)
    if axis is not None:
        basis = plane_basis(axis)
        axial = axial_residual(m, basis)

        def planar(weights: Array | None) -> tuple[Array, int, list[Array]]:
            theta, n, r = fit_planar(g, m, axis, field_uT, dip_deg, weights=weights)
            return theta, n, [r, axial]

        theta, evaluations = _reweighted(planar, samples, notes)
        return theta, evaluations, "planar", None

    theta0, start = classical.start_point(g, m, field_uT, dip_deg)
    fit = classical.fit_lm(residuals, theta0, start=start)
    evaluations = fit.evaluations
    history = None
    if not _local_fit_ok(fit, residuals):
        objective = PaperObjective(g, m, field_uT, dip_deg)
        lb, ub = paper_bounds()
        opt = OPTIMIZERS["iso"](objective, lb, ub, population=population,
                                iterations=iterations, seed=seed)
        polished = classical.fit_lm(residuals, opt.x, start="iso")
        evaluations += opt.evaluations + polished.evaluations
        history = opt.history
        notes.append("the local solver failed; used an ISO global search, polished by LM")
        fit = polished

    def full(weights: Array | None) -> tuple[Array, int, list[Array]]:
        weighted = FieldResiduals(g, m, field_uT, dip_deg, weights=weights)
        refit = fit if weights is None else classical.fit_lm(weighted, fit.theta)
        return refit.theta, refit.evaluations, list(residuals.raw(refit.theta))

    theta, more = _reweighted(full, samples, notes)
    evaluations += more
    return theta, evaluations, "full", history


def data_noise(samples: SampleSet, residuals: FieldResiduals) -> float:
    """The data's own noise (µT): robust spread of the residuals of the best fit the data
    allow (the classical fit, or the in-plane fit for single-axis data)."""
    g, m = samples.g, samples.m
    axis = rotation_axis(m)
    if axis is not None:
        _, _, r = fit_planar(g, m, axis, residuals.field_uT, residuals.dip_deg)
    else:
        theta0, start = classical.start_point(g, m, residuals.field_uT, residuals.dip_deg)
        r, _ = residuals.raw(classical.fit_lm(residuals, theta0, start=start).theta)
    return 1.4826 * float(np.median(np.abs(r - np.median(r))))


def _reweighted(fit: Callable[[Array | None], tuple[Array, int, list[Array]]],
                samples: SampleSet, notes: list[str], passes: int = 3) -> tuple[Array, int]:
    """Fit, flag disturbed stretches in the residuals, refit without them; repeat until
    the flags settle (a disturbed first fit hides part of the disturbance)."""
    theta, evaluations, channels = fit(None)
    flagged = np.zeros(len(samples), bool)
    for _ in range(passes):
        new = flag_disturbed(channels)
        if new is None or not np.any(new & ~flagged):
            break
        flagged |= new
        theta, n, channels = fit((~flagged).astype(float))
        evaluations += n
    if flagged.any():
        _note_disturbed(samples, flagged, notes)
    return theta, evaluations


def _local_fit_ok(fit: classical.LMFit, residuals: FieldResiduals) -> bool:
    if not fit.success or fit.start != "ellipsoid":
        return False
    mag, _ = residuals.raw(fit.theta)
    return bool(np.median(np.abs(mag)) < GROSS_FIELD_ERROR_UT)


def _note_disturbed(samples: SampleSet, flagged: NDArray[np.bool_], notes: list[str]) -> None:
    runs = disturbed_stretches(samples.t_s, flagged)
    where = ", ".join(f"{a:.1f}–{b:.1f} s" for a, b, _ in runs[:6])
    more = f" and {len(runs) - 6} more" if len(runs) > 6 else ""
    notes.append(f"robust re-weighting: {int(flagged.sum())} samples in {len(runs)} disturbed "
                 f"stretch(es) left out of the fit ({where}{more})")


__all__ = ["METHODS", "CalibrationResult", "calibrate", "pack"]
