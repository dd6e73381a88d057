"""Physics of the simulated bench: attitudes, Earth's vectors in sensor axes, sensor errors.

Earth frame is NED (x north, y east, z down); the field is given in the magnetic-north
frame unless a declination is applied.  A tool attitude is (inclination θ, azimuth ψ,
gravity toolface φ) and the body-to-Earth rotation is ``Rz(ψ)·Ry(θ)·Rz(φ)``: at φ = 0 the
sensor x axis points to the high side, which is what ``bench.reference.survey`` assumes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
STANDARD_GRAVITY = 9.80665


def rot_x(rad: ArrayLike) -> Array:
    a = np.asarray(rad, float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                     np.stack([z, s, c], -1)], -2)


def rot_y(rad: ArrayLike) -> Array:
    a = np.asarray(rad, float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1),
                     np.stack([-s, z, c], -1)], -2)


def rot_z(rad: ArrayLike) -> Array:
    a = np.asarray(rad, float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def body_to_earth(inclination_deg: ArrayLike, azimuth_deg: ArrayLike,
                  toolface_deg: ArrayLike) -> Array:
    """Rotation matrices (…×3×3) taking sensor-axis vectors to NED."""
    inc, az, tf = (np.radians(np.asarray(v, float)) for v in
                   np.broadcast_arrays(inclination_deg, azimuth_deg, toolface_deg))
    return rot_z(az) @ rot_y(inc) @ rot_z(tf)


def earth_field_ned(total_uT: float, dip_deg: float, declination_deg: float = 0.0) -> Array:
    """Earth's field in NED (µT); with declination 0 the frame is magnetic north."""
    i, d = np.radians(dip_deg), np.radians(declination_deg)
    h = total_uT * np.cos(i)
    return np.array([h * np.cos(d), h * np.sin(d), total_uT * np.sin(i)])


def gravity_ned(g: float = STANDARD_GRAVITY) -> Array:
    return np.array([0.0, 0.0, g])


def to_body(C_be: Array, v_ned: ArrayLike) -> Array:
    """Express an Earth-frame vector in sensor axes for each rotation in ``C_be``."""
    return np.einsum("...ji,j->...i", C_be, np.asarray(v_ned, float))


def random_rotations(n: int, rng: np.random.Generator) -> Array:
    """Rotations drawn uniformly over SO(3) (unit quaternions from a 4-D normal)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _default_K() -> Array:
    # Scale errors of a few per cent and non-orthogonality of about a degree (symmetric,
    # as soft iron is), times a small misalignment to the accelerometer triad.
    shape = np.array([[1.031, 0.012, -0.008],
                      [0.012, 0.968, 0.015],
                      [-0.008, 0.015, 1.022]])
    misalign = rot_z(np.radians(0.08)) @ rot_y(np.radians(-0.15)) @ rot_x(np.radians(0.12))
    return misalign @ np.linalg.inv(shape)


@dataclass(frozen=True)
class SensorErrors:
    """The true error model of a magnetometer, ``B = K(m − b)`` (µT), plus its noise."""

    K: Array = field(default_factory=_default_K)
    b: Array = field(default_factory=lambda: np.array([14.0, -21.0, 6.2]))
    mag_noise_uT: float = 0.05
    accel_noise_ms2: float = 0.002

    def raw_from_field(self, B: ArrayLike) -> Array:
        """What the magnetometer reads for true field ``B``: ``m = K⁻¹B + b`` (noise-free)."""
        L = np.linalg.inv(self.K)
        return np.asarray(B, float) @ L.T + self.b

    def field_from_raw(self, m: ArrayLike) -> Array:
        return (np.asarray(m, float) - self.b) @ self.K.T


def dipole_field(moment_Am2: Array, r_m: Array) -> Array:
    """Field of a point dipole (µT) at offsets r (N×3, metres)."""
    mu0_4pi = 1e-7
    d = np.linalg.norm(r_m, axis=1, keepdims=True)
    r_hat = r_m / d
    B_T = mu0_4pi * (3 * r_hat * (r_hat @ moment_Am2)[:, None] - moment_Am2) / d**3
    return B_T * 1e6


@dataclass(frozen=True)
class ThermalDrift:
    """A linear drift with temperature of each raw magnetometer axis, about ``ref_c``:

        m(T) = diag(1 + s·ΔT)·K⁻¹B + b + o·ΔT,    ΔT = T − ref_c

    (``sensor_physics.Thermal`` has the same offset term but one scale coefficient for all
    axes; a calibration's thermal model has one per axis, so the generated data do too.)
    """

    ref_c: float = 30.0
    offset_tc_uT_per_c: tuple[float, float, float] = (0.05, -0.04, 0.03)
    scale_tc_per_c: tuple[float, float, float] = (-6e-4, 4e-4, 5e-4)

    def drift_readings(self, LB: ArrayLike, b: ArrayLike, temp_c: ArrayLike) -> Array:
        """m(T) from the field part K⁻¹B (N×3) and the offset b at ref_c."""
        dT = (np.asarray(temp_c, float) - self.ref_c)[:, None]
        return (1.0 + np.asarray(self.scale_tc_per_c) * dT) * np.asarray(LB, float) \
            + np.asarray(b, float) + np.asarray(self.offset_tc_uT_per_c) * dT

    def field(self, errors: SensorErrors, m: ArrayLike, temp_c: ArrayLike) -> Array:
        """The true inverse: B from raw readings at their temperatures."""
        dT = (np.asarray(temp_c, float) - self.ref_c)[:, None]
        LB = (np.asarray(m, float) - errors.b - np.asarray(self.offset_tc_uT_per_c) * dT) \
            / (1.0 + np.asarray(self.scale_tc_per_c) * dT)
        return LB @ errors.K.T
