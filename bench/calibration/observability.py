"""Can the data identify the 12-parameter model?  Decided from the Jacobian at the
solution, and explained in plain language.

Each parameter direction's standard uncertainty is σ/s_i, where s_i are the singular
values of the Jacobian with its columns scaled by a tolerance per parameter (0.01 for the
elements of K, 0.5 µT for b) and σ is the residual noise.  A direction is identified when
its uncertainty is below one tolerance; the rank counts those.  The geometry of the raw
readings tells *why* a direction is lost (e.g. rotation about one axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bench.calibration.numerics import canonical_sign, dominant_index, rank_tolerance
from bench.calibration.params import PARAM_NAMES
from bench.calibration.residuals import FieldResiduals
from bench.calibration.single_axis import detect, raw_plane

Array = NDArray[np.float64]
K_TOLERANCE = 0.01
B_TOLERANCE_UT = 0.5
NOISE_FLOOR_UT = 0.01
POOR_FIT_FACTOR = 5.0  # residuals this many times the noise: the solution is not a fit
AXIS_NAMES = ("x", "y", "z")


@dataclass
class Observability:
    identifiable: bool
    rank: int
    condition: float
    unobservable: list[str] = field(default_factory=list)
    rotation_axis: Array | None = None  # sensor-axis unit vector when data are planar
    # what the result identifies: "full" (all 12 parameters), "heading-plane" (the planar
    # sub-model on one-axis data: heading in the rotation plane, up to its reference) or
    # "none"; by default it follows ``identifiable`` (the caller knows the model)
    identified: str = ""

    def __post_init__(self) -> None:
        if not self.identified:
            self.identified = "full" if self.identifiable else "none"

    def to_dict(self) -> dict:
        # JSON has no infinity: an exactly singular problem reports condition null.
        condition = self.condition if np.isfinite(self.condition) else None
        return {"identifiable": self.identifiable, "rank": self.rank,
                "condition": condition, "unobservable": list(self.unobservable),
                "identified": self.identified}


def rotation_axis(m: Array, g: Array | None = None) -> Array | None:
    """The axis the sensor turned about, if the data come from a single-axis rotation.

    With ``g`` given it is the physical axis, from gravity (``single_axis.detect``); a
    cross-coupled sensor tilts the raw readings' plane away from it.  Without ``g`` only
    the raw plane is known, and its normal is returned.  Sign: largest component positive.
    """
    if g is not None:
        single = detect(m, g)
        return None if single is None else single.axis
    plane = raw_plane(m)
    if plane is None:
        return None
    return canonical_sign(plane.normal)  # largest component positive, ties by a margin


def describe_axis(axis: Array) -> str:
    i = dominant_index(axis)
    if abs(axis[i]) > np.cos(np.radians(10)):
        return f"sensor {AXIS_NAMES[i]}"
    return "axis (" + ", ".join(f"{a:+.2f}" for a in axis) + ")"


def assess(residuals: FieldResiduals, theta: Array, noise_uT: float | None = None,
           judge_fit: bool = True) -> Observability:
    """Observability of the full model at ``theta``.

    ``noise_uT`` is the data's own noise (from the best fit the data allow); without it
    the residuals at ``theta`` stand in, which overstates the noise when ``theta`` is a
    poor solution.  ``judge_fit`` says whether ``theta`` claims to fit all 12 parameters
    (not so for the planar sub-model, whose axial part is held at the prior).
    """
    R, rr = residuals.triangular(theta)  # J = QR: J's singular values, without J itself
    scale = np.array([K_TOLERANCE] * 9 + [B_TOLERANCE_UT] * 3)
    s, Vt = _svd(R * scale)
    residual_rms = float(np.sqrt(rr / (2 * len(residuals))))
    sigma = max(noise_uT if noise_uT is not None else residual_rms, NOISE_FLOOR_UT)
    uncertainty = sigma / np.maximum(s, 1e-300)
    good = uncertainty <= 1.0
    rank = int(good.sum())
    # exactly singular (a smallest singular value at rounding level, 1e-17 or 0 by BLAS):
    # infinite, not 1e17 or inf by CPU; the tolerance is the rank rule of numerics
    singular = s[-1] <= rank_tolerance((2 * len(residuals), len(s)), float(s[0]))
    condition = float("inf") if singular else float(s[0] / s[-1])
    axis = rotation_axis(residuals.m, residuals.g_unit)
    messages: list[str] = []
    if judge_fit and residual_rms > POOR_FIT_FACTOR * sigma:
        messages.append(f"the solution does not fit the data (residual rms {residual_rms:.3g} µT "
                        f"against noise {sigma:.3g} µT): the search has not converged")
    if rank < 12:
        if axis is not None:
            messages.append(f"data rotate about one axis ({describe_axis(axis)}): "
                            "axial offset and scale are unobservable")
        else:
            messages.append("the attitudes do not cover enough orientations; add tilts "
                            "(a multi-position plan) to identify every parameter")
        for v in _canonical_basis(Vt[~good]):
            messages.append("not determined: " + _combination(v))
    return Observability(rank == 12, rank, condition, messages, axis)


def _svd(A: Array) -> tuple[Array, Array]:
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    return s, Vt


def _canonical_basis(rows: Array) -> list[Array]:
    """An orthonormal basis of the span of ``rows`` that does not depend on the basis the
    SVD returned: where weak singular values are equal in exact arithmetic (noise-free
    data: all at rounding level) the SVD's vectors are any rotation of each other, and a
    rounding error chose which parameters each message named.  Pivoted on the parameters
    instead: the one most in the span first (ties by ``dominant_index``), its projection,
    then the same in what is left."""
    P = rows.T @ rows  # the projector onto the span: the same whatever basis spans it
    basis = []
    for _ in range(len(rows)):
        d = np.clip(np.diag(P), 0.0, None)
        j = dominant_index(d)
        if d[j] <= 0:
            break
        v = P[:, j] / np.sqrt(d[j])
        basis.append(v)
        P = P - np.outer(v, v)
    return basis


def _combination(v: Array) -> str:
    """The parameters a weak direction is made of, largest first (magnitudes equal to
    1e-6 in index order: K12 and K21 of a symmetric direction must not swap by CPU)."""
    mags = np.round(np.abs(v) / np.max(np.abs(v)), 6)
    order = np.argsort(-mags, kind="stable")
    parts = [PARAM_NAMES[j] for j in order if mags[j] >= 0.25]
    return " + ".join(parts[:4])
