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

from bench.calibration.params import PARAM_NAMES
from bench.calibration.residuals import FieldResiduals

Array = NDArray[np.float64]
K_TOLERANCE = 0.01
B_TOLERANCE_UT = 0.5
NOISE_FLOOR_UT = 0.01
PLANAR_RATIO = 0.05  # smallest/largest spread of the readings below which they lie in a plane
AXIS_NAMES = ("x", "y", "z")


@dataclass
class Observability:
    identifiable: bool
    rank: int
    condition: float
    unobservable: list[str] = field(default_factory=list)
    rotation_axis: Array | None = None  # sensor-axis unit vector when data are planar

    def to_dict(self) -> dict:
        return {"identifiable": self.identifiable, "rank": self.rank,
                "condition": self.condition, "unobservable": list(self.unobservable)}


def rotation_axis(m: Array) -> Array | None:
    """The normal of the plane the readings lie in, if they do (single-axis rotation)."""
    centred = m - m.mean(axis=0)
    w, V = np.linalg.eigh(centred.T @ centred / len(m))
    spread = np.sqrt(np.maximum(w, 0.0))
    if spread[2] <= 0 or spread[0] / spread[2] >= PLANAR_RATIO:
        return None
    axis = V[:, 0]
    return axis if axis[np.argmax(np.abs(axis))] > 0 else -axis


def describe_axis(axis: Array) -> str:
    i = int(np.argmax(np.abs(axis)))
    if abs(axis[i]) > np.cos(np.radians(10)):
        return f"sensor {AXIS_NAMES[i]}"
    return "axis (" + ", ".join(f"{a:+.2f}" for a in axis) + ")"


def assess(residuals: FieldResiduals, theta: Array) -> Observability:
    J = residuals.jacobian(theta)
    scale = np.array([K_TOLERANCE] * 9 + [B_TOLERANCE_UT] * 3)
    s, Vt = _svd(J * scale)
    r = residuals(theta)
    sigma = max(float(np.sqrt(np.mean(r**2))), NOISE_FLOOR_UT)
    uncertainty = sigma / np.maximum(s, 1e-300)
    good = uncertainty <= 1.0
    rank = int(good.sum())
    condition = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    axis = rotation_axis(residuals.m)
    messages: list[str] = []
    if rank < 12:
        if axis is not None:
            messages.append(f"data rotate about one axis ({describe_axis(axis)}): "
                            "axial offset and scale are unobservable")
        else:
            messages.append("the attitudes do not cover enough orientations; add tilts "
                            "(a multi-position plan) to identify every parameter")
        for i in np.flatnonzero(~good):
            messages.append("not determined: " + _combination(Vt[i]))
    return Observability(rank == 12, rank, condition, messages, axis)


def _svd(A: Array) -> tuple[Array, Array]:
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    return s, Vt


def _combination(v: Array) -> str:
    """The parameters a weak direction is made of, largest first."""
    order = np.argsort(-np.abs(v))
    parts = [PARAM_NAMES[j] for j in order if abs(v[j]) >= 0.25 * abs(v[order[0]])]
    return " + ".join(parts[:4])
