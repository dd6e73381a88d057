"""``auto``: what a lab certifies with.

Observability first: single-axis data (gravity's axis, ``single_axis.py``) get the reduced
sub-model, anything else the classical fit; the residuals are then searched for disturbed
stretches (a magnet moved near the sensor), which are left out and the fit repeated; a
global ISO search runs only if the local solver fails.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bench.calibration import lm as classical
from bench.calibration.bounds import ShiftedObjective, search_box
from bench.calibration.disturbance import flag_disturbed
from bench.calibration.metrics import disturbed_stretches
from bench.calibration.objective import PaperObjective
from bench.calibration.optimizers import OPTIMIZERS
from bench.calibration.optimizers.base import IterationCallback
from bench.calibration.reduced import fit_planar
from bench.calibration.residuals import FieldResiduals
from bench.calibration.single_axis import SingleAxis, detect
from bench.reference.robust import robust_scale
from bench.reference.samples import SampleSet

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
GROSS_FIELD_ERROR_UT = 5.0
FitFn = Callable[[Array | None], tuple[Array, int, list[Array]]]


@dataclass
class AutoFit:
    theta: Array
    evaluations: int
    model: str  # "full" or "planar"
    noise_uT: float  # robust spread of the fit's residuals on the samples it kept
    channels: list[Array]  # residual channels of every sample at θ (µT)
    disturbed: Mask  # samples left out as disturbed stretches
    history: Array | None = None
    handedness_from_data: bool = True  # planar model: did the data fix the in-plane mirror?
    single: SingleAxis | None = None  # the one-axis rotation, for the planar model


def solve(samples: SampleSet, field_uT: float, dip_deg: float, seed: int | None = None,
          population: int = 20, iterations: int = 600, notes: list[str] | None = None,
          global_search: bool = True, progress: IterationCallback | None = None) -> AutoFit:
    """The lab's solution; also the data's own noise level for the observability check."""
    g, m = samples.g, samples.m
    notes = [] if notes is None else notes
    single = detect(m, g)
    if single is not None:
        def planar(weights: Array | None) -> tuple[Array, int, list[Array]]:
            fit = fit_planar(g, m, single, field_uT, dip_deg, weights=weights)
            return fit.theta, fit.evaluations, [fit.residual, fit.off_plane]

        theta, evaluations, channels, flagged = reweighted(planar, samples, notes)
        return AutoFit(theta, evaluations, "planar", noise(channels[0], flagged), channels,
                       flagged, handedness_from_data=single.gravity_turns, single=single)

    residuals = FieldResiduals(g, m, field_uT, dip_deg)
    theta0, start = classical.start_point(g, m, field_uT, dip_deg)
    fit = classical.fit_lm(residuals, theta0, start=start)
    evaluations = fit.evaluations
    history = None
    if global_search and not _local_fit_ok(fit, residuals):
        box = search_box(m, field_uT)
        objective = ShiftedObjective(PaperObjective(g, m, field_uT, dip_deg), box.centre)
        opt = OPTIMIZERS["iso"](objective, box.lb - box.centre, box.ub - box.centre,
                                population=population, iterations=iterations, seed=seed,
                                callback=progress, every=max(1, iterations // 100))
        polished = classical.fit_lm(residuals, opt.x + box.centre, start="iso")
        evaluations += opt.evaluations + polished.evaluations
        history = opt.history
        notes.append("the local solver failed; used an ISO global search, polished by LM")
        fit = polished

    def full(weights: Array | None) -> tuple[Array, int, list[Array]]:
        weighted = FieldResiduals(g, m, field_uT, dip_deg, weights=weights)
        refit = fit if weights is None else classical.fit_lm(weighted, fit.theta)
        return refit.theta, refit.evaluations, list(residuals.raw(refit.theta))

    theta, more, channels, flagged = reweighted(full, samples, notes)
    return AutoFit(theta, evaluations + more, "full", noise(channels[0], flagged), channels,
                   flagged, history)


def reweighted(fit: FitFn, samples: SampleSet, notes: list[str], passes: int = 3
               ) -> tuple[Array, int, list[Array], Mask]:
    """Fit, flag disturbed stretches in the residuals, refit without them; repeat until
    the flags settle (a disturbed first fit hides part of the disturbance).

    Returns θ, the evaluations spent, the residual channels at θ and the flags.
    """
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
    return theta, evaluations, channels, flagged


def noise(r: Array, flagged: Mask) -> float:
    """Robust spread (1.4826 × MAD, µT) of a residual channel on the samples kept."""
    kept = r[~flagged]
    return robust_scale(kept)


def _local_fit_ok(fit: classical.LMFit, residuals: FieldResiduals) -> bool:
    if not fit.success or fit.start != "ellipsoid":
        return False
    mag, _ = residuals.raw(fit.theta)
    return bool(np.median(np.abs(mag)) < GROSS_FIELD_ERROR_UT)


def _note_disturbed(samples: SampleSet, flagged: Mask, notes: list[str]) -> None:
    runs = disturbed_stretches(samples.t_s, flagged)
    where = ", ".join(f"{a:.1f}–{b:.1f} s" for a, b, _ in runs[:6])
    more = f" and {len(runs) - 6} more" if len(runs) > 6 else ""
    notes.append(f"robust re-weighting: {int(flagged.sum())} samples in {len(runs)} disturbed "
                 f"stretch(es) left out of the fit ({where}{more})")
