"""Is the data set a rotation about one axis, and about which one?

Two planes must not be confused (issue 9, item 1):

* the **raw plane**: the raw readings of a single-axis rotation lie on an ellipse in a
  plane of *raw* space.  Its normal is Kᵀa, not a: a cross-coupled sensor tilts it away
  from the true axis (by tens of degrees with the paper's Table 2 K);
* the **heading plane**: the plane normal to the physical rotation axis a, in which the
  true field turns.  Gravity fixes it: on a turntable sweep gravity is constant in sensor
  axes and *is* the axis; on a drilling spin it circles the axis.  The accelerometers are
  far better calibrated than the magnetometer, so a comes from gravity.

The raw plane is still needed: it is where the raw ellipse lives, and the reduced fit
(``reduced.py``) maps that ellipse onto the heading plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bench.calibration.numerics import canonical_sign
from bench.reference.robust import robust_scale

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
PLANAR_RATIO = 0.05  # thickness/width of the raw readings below which they lie in a plane
GRAVITY_FIXED_RAD = 0.05  # ĝ within ≈ 3° of its median: a sweep about gravity itself
GRAVITY_CIRCLE_RAD = 0.05  # ĝ·a may wander this much (≈ 3°) on a spin about a
OFF_AXIS_FRACTION = 0.005  # share of samples allowed outside those tolerances
MIN_GRAVITY_SPREAD = 0.02  # ĝ must spread this much in both in-plane directions to circle
DETECT_SAMPLES = 50_000


@dataclass(frozen=True)
class RawPlane:
    """The plane of the raw readings: centre, orthonormal in-plane rows and normal."""

    centre: Array  # (3,)
    basis: Array  # (2, 3): rows u1, u2
    normal: Array  # (3,) = u1 × u2
    thickness: float  # robust spread of the readings across the plane (µT)
    width: float  # their spread along the plane's long direction (µT)

    def oriented(self, towards: Array) -> RawPlane:
        """The same plane with its normal on the side of ``towards`` (u2 flipped if not)."""
        if float(self.normal @ towards) >= 0:
            return self
        return RawPlane(self.centre, self.basis * np.array([[1.0], [-1.0]]), -self.normal,
                        self.thickness, self.width)


@dataclass(frozen=True)
class SingleAxis:
    """A single-axis rotation: the physical axis (sensor axes) and how gravity saw it."""

    axis: Array  # unit vector, largest component positive
    gravity_turns: bool  # True: ĝ circles the axis (spin); False: ĝ lies along it (sweep)
    plane: RawPlane


def raw_plane(m: Array, weights: Array | None = None) -> RawPlane | None:
    """Robust plane through the raw readings, or None if they do not lie in one.

    Refitted on the readings close to the plane (a magnet's stretch lifts readings off
    it) with the thickness measured by the MAD; ``weights`` > 0 select the samples used.
    """
    use = np.ones(len(m), bool) if weights is None else np.asarray(weights) > 0
    inliers = use.copy()
    for _ in range(3):
        if inliers.sum() < 10:
            return None
        centre = np.median(m[inliers], axis=0)
        centred = m[inliers] - centre
        w, V = np.linalg.eigh(centred.T @ centred / inliers.sum())
        offset = (m - centre) @ V[:, 0]
        thickness = robust_scale(offset[inliers], 0.0)
        inliers = use & (np.abs(offset) <= 5.0 * max(thickness, 1e-9))
    width = float(np.sqrt(max(w[2], 0.0)))
    if width <= 0 or thickness / width >= PLANAR_RATIO:
        return None
    u1, u2 = V[:, 2], V[:, 1]
    normal = np.cross(u1, u2)
    centre = np.mean(m[inliers], axis=0)
    return RawPlane(centre, np.vstack([u1, u2]), normal, thickness, width)


def gravity_axis(g_unit: Array) -> tuple[Array, bool] | None:
    """The rotation axis as gravity shows it: (axis, gravity_turns), or None when gravity
    moved in a way no single-axis rotation explains."""
    med = np.median(g_unit, axis=0)
    med /= np.linalg.norm(med)
    off = np.linalg.norm(g_unit - med, axis=1) > GRAVITY_FIXED_RAD
    if off.mean() <= OFF_AXIS_FRACTION:
        return _positive(med), False
    centred = g_unit - g_unit.mean(axis=0)
    w, V = np.linalg.eigh(centred.T @ centred / len(g_unit))
    if np.sqrt(max(w[1], 0.0)) < MIN_GRAVITY_SPREAD:
        return None  # gravity took a few fixed directions (several tilts), not a circle
    axis = V[:, 0]
    along = g_unit @ axis
    if (np.abs(along - np.median(along)) > GRAVITY_CIRCLE_RAD).mean() > OFF_AXIS_FRACTION:
        return None
    return _positive(axis), True


def detect(m: Array, g: Array) -> SingleAxis | None:
    """Single-axis rotation if the raw readings are planar *and* gravity moved as a
    rotation about one axis does; the axis is gravity's.

    The shape of the data shows in any evenly spread part of them: beyond
    ``DETECT_SAMPLES`` every k-th sample is used (a 600 000-sample set is decided on
    50 000 in a tenth of the time).
    """
    step = max(1, -(-len(m) // DETECT_SAMPLES))
    m, g = m[::step], g[::step]
    plane = raw_plane(m)
    if plane is None:
        return None
    found = gravity_axis(g / np.linalg.norm(g, axis=1, keepdims=True))
    if found is None:
        return None
    axis, turns = found
    return SingleAxis(axis, turns, plane.oriented(axis))


def _positive(v: Array) -> Array:
    # largest component positive, ties within numerics.TIE_MARGIN to the first: an axis
    # such as (1, 1, 0)/√2 must not take its sign from which component rounding made larger
    return canonical_sign(v / np.linalg.norm(v))
