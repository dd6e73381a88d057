"""Generated calibration data sets with known truth, for the demo, tests and benchmarks.

``full_attitude`` spreads attitudes over the whole sphere (what a dual-axis table plan
achieves); ``single_axis_sweep`` is the paper's turntable test: the sub stands vertical on
the table and turns once about the azimuth axis (its own z axis), optionally with a magnet
moved about in the room.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bench.reference.samples import SampleSet
from bench.reference.stations import station_name
from sim_drivers.physics import (
    STANDARD_GRAVITY,
    SensorErrors,
    ThermalDrift,
    body_to_earth,
    dipole_field,
    earth_field_ned,
    gravity_ned,
    random_rotations,
    to_body,
)

Array = NDArray[np.float64]
LAB_FIELD_UT = 52.84  # IGRF-14 at 35°N 113°E, 2025.5
LAB_DIP_DEG = 53.83


@dataclass
class SyntheticSet:
    """Samples plus everything the generator knows: truth, noise-free vectors."""

    samples: SampleSet
    truth: SensorErrors
    field_uT: float
    dip_deg: float
    B_true: Array  # noise-free field in sensor axes, N×3 (µT)
    G_true: Array  # noise-free gravity in sensor axes, N×3 (m/s²)
    rotation_axis: Array | None = None  # physical axis (sensor axes) for single-axis data
    disturbed: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    drift: ThermalDrift | None = None  # the true thermal drift, if the set has one


def _measure(C_be: Array, truth: SensorErrors, field_uT: float, dip_deg: float,
             rng: np.random.Generator, disturbance_uT: Array | None = None
             ) -> tuple[Array, Array, Array, Array]:
    B = to_body(C_be, earth_field_ned(field_uT, dip_deg))
    G = to_body(C_be, gravity_ned(STANDARD_GRAVITY))
    B_seen = B if disturbance_uT is None else B + disturbance_uT
    m = truth.raw_from_field(B_seen) + rng.normal(0.0, truth.mag_noise_uT, B.shape)
    g = G + rng.normal(0.0, truth.accel_noise_ms2, G.shape)
    return B, G, m, g


@dataclass(frozen=True)
class StationSamples:
    """One verification station: its name, the table's tilt and outer angle (deg) and the
    readings recorded there (gravity m/s², raw magnetometer µT, n × 3)."""

    name: str
    tilt_deg: float
    outer_deg: float
    g: Array
    m: Array


def verification_stations(truth: SensorErrors, tilts: tuple[float, ...],
                          outers: tuple[float, ...], field_uT: float, dip_deg: float,
                          declination_deg: float, n: int = 20, seed: int = 0,
                          bearing_deg: float = 0.0,
                          distort: Callable[[Array], Array] = lambda m: m
                          ) -> list[StationSamples]:
    """The stations of a verification pass (every tilt × outer angle, the sub vertical at
    inner 0 and roll 0), ``n`` noisy readings each; ``distort`` maps the raw readings (a
    nonlinearity the model cannot fit)."""
    rng = np.random.default_rng(seed)
    out = []
    for tilt in tilts:
        for outer in outers:
            C = body_to_earth(np.full(n, tilt), np.full(n, outer) + bearing_deg, np.zeros(n))
            B = to_body(C, earth_field_ned(field_uT, dip_deg, declination_deg))
            G = to_body(C, gravity_ned(STANDARD_GRAVITY))
            m = distort(truth.raw_from_field(B) + rng.normal(0.0, truth.mag_noise_uT, B.shape))
            g = G + rng.normal(0.0, truth.accel_noise_ms2, G.shape)
            out.append(StationSamples(station_name(tilt, outer), tilt, outer, g, m))
    return out


def full_attitude(n: int = 1200, seed: int = 0, truth: SensorErrors | None = None,
                  field_uT: float = LAB_FIELD_UT, dip_deg: float = LAB_DIP_DEG,
                  rate_hz: float = 20.0) -> SyntheticSet:
    """n samples at attitudes spread uniformly over SO(3)."""
    rng = np.random.default_rng(seed)
    truth = truth or SensorErrors()
    C = random_rotations(n, rng)
    B, G, m, g = _measure(C, truth, field_uT, dip_deg, rng)
    t = np.arange(n) / rate_hz
    return SyntheticSet(SampleSet(t, g, m), truth, field_uT, dip_deg, B, G,
                        disturbed=np.zeros(n, bool))


def single_axis_sweep(n: int = 1200, seed: int = 0, truth: SensorErrors | None = None,
                      field_uT: float = LAB_FIELD_UT, dip_deg: float = LAB_DIP_DEG,
                      rate_deg_s: float = 6.0, magnet_moves: int = 0,
                      magnet_fraction: float = 0.15, inclination_deg: float = 0.0
                      ) -> SyntheticSet:
    """One revolution about the azimuth axis, sampled n times (the paper's 6°/s test).

    The sub stands vertical (z down) and turns about its own z axis.  With
    ``magnet_moves > 0`` a magnet in the room is brought near during that many stretches
    covering ``magnet_fraction`` of the sweep in all: disturbed samples, not calibratable.
    """
    rng = np.random.default_rng(seed)
    truth = truth or SensorErrors()
    azimuth = np.linspace(0.0, 360.0, n, endpoint=False)
    C = body_to_earth(np.full(n, inclination_deg), azimuth, np.zeros(n))
    disturbance = np.zeros((n, 3))
    disturbed = np.zeros(n, bool)
    if magnet_moves:
        span = max(1, int(n * magnet_fraction / magnet_moves))
        starts = rng.choice(np.arange(0, n - span, span), size=magnet_moves, replace=False)
        for s in starts:
            idx = np.arange(s, s + span)
            moment = rng.normal(0.0, 1.0, 3)
            moment *= 0.5 / np.linalg.norm(moment)  # 0.5 A·m², a small ferrite magnet
            pos = rng.normal(0.0, 1.0, 3)
            pos *= 0.25 / np.linalg.norm(pos)  # 25 cm away, in the room frame
            r_body = np.einsum("nji,j->ni", C[idx], -pos)
            moment_body = np.einsum("nji,j->ni", C[idx], moment)
            disturbance[idx] = np.array([dipole_field(mb, rb[None])[0]
                                         for mb, rb in zip(moment_body, r_body, strict=True)])
            disturbed[idx] = True
    B, G, m, g = _measure(C, truth, field_uT, dip_deg, rng, disturbance)
    t = azimuth / rate_deg_s
    samples = SampleSet(t, g, m, outer_deg=azimuth, inner_deg=np.full(n, inclination_deg))
    # The table turns about the vertical: in sensor axes that is gravity's direction.
    axis = G[0] / np.linalg.norm(G[0])
    return SyntheticSet(samples, truth, field_uT, dip_deg, B, G,
                        rotation_axis=axis, disturbed=disturbed)


def drilling_spin(n: int = 1200, seed: int = 0, truth: SensorErrors | None = None,
                  field_uT: float = LAB_FIELD_UT, dip_deg: float = LAB_DIP_DEG,
                  inclination_deg: float = 30.0, azimuth_deg: float = 40.0,
                  rate_rad_s: float = 20.0, rate_hz: float = 20.0) -> SyntheticSet:
    """The paper's simulated drilling: the tool turns about its own axis (sensor z) at a
    fixed inclination and azimuth, 20 rad/s sampled at 20 Hz (60 s for 1200 samples).

    Gravity circles the z axis in sensor axes (unless the tool is vertical), so the
    toolface — the heading in the sensor x–y plane — is what such data determine.
    """
    rng = np.random.default_rng(seed)
    truth = truth or SensorErrors()
    t = np.arange(n) / rate_hz
    toolface = np.degrees(rate_rad_s * t) % 360.0
    C = body_to_earth(np.full(n, inclination_deg), np.full(n, azimuth_deg), toolface)
    B, G, m, g = _measure(C, truth, field_uT, dip_deg, rng)
    return SyntheticSet(SampleSet(t, g, m), truth, field_uT, dip_deg, B, G,
                        rotation_axis=np.array([0.0, 0.0, 1.0]), disturbed=np.zeros(n, bool))


def dual_axis_sweeps(n_per_tilt: int = 300, seed: int = 0, truth: SensorErrors | None = None,
                     field_uT: float = LAB_FIELD_UT, dip_deg: float = LAB_DIP_DEG,
                     tilts_deg: tuple[float, ...] = (20.0, 60.0, 100.0, 140.0),
                     roll_deg: float = 0.0, rate_deg_s: float = 6.0) -> SyntheticSet:
    """Outer-axis revolutions at several inner tilts, all at one clamp roll.

    Without a roll re-clamp gravity stays in one plane of sensor axes (x–z for roll 0):
    full attitude for the magnitude, yet K and its mirror fit equally (``handedness.py``).
    """
    rng = np.random.default_rng(seed)
    truth = truth or SensorErrors()
    outer = np.tile(np.linspace(0.0, 360.0, n_per_tilt, endpoint=False), len(tilts_deg))
    inner = np.repeat(np.asarray(tilts_deg, float), n_per_tilt)
    C = body_to_earth(inner, outer, np.full(outer.shape, roll_deg))
    B, G, m, g = _measure(C, truth, field_uT, dip_deg, rng)
    t = np.arange(len(outer)) * (360.0 / n_per_tilt) / rate_deg_s
    samples = SampleSet(t, g, m, outer_deg=outer, inner_deg=inner)
    return SyntheticSet(samples, truth, field_uT, dip_deg, B, G,
                        disturbed=np.zeros(len(outer), bool))


def thermal_drift(n: int = 1200, seed: int = 0, truth: SensorErrors | None = None,
                  drift: ThermalDrift | None = None, field_uT: float = LAB_FIELD_UT,
                  dip_deg: float = LAB_DIP_DEG, start_c: float = 22.0, set_c: float = 40.0,
                  tau_s: float = 30.0, temp_noise_c: float = 0.02, rate_hz: float = 20.0
                  ) -> SyntheticSet:
    """Full-attitude data while the sensor warms up: T(t) = set + (start − set)·e^(−t/τ),
    and each raw axis drifts in offset and scale (``ThermalDrift``).

    The default warm-up spans 18 °C (a chamber run): enough to determine the drift.  With
    ``set_c − start_c`` of 1–2 °C it is this bench's usual run, where the drift can only
    be detected.  ``B_true`` is the field; ``drift`` and ``samples.temp_c`` are the truth
    a test needs to apply the true thermal model (``ThermalDrift.field``).
    """
    rng = np.random.default_rng(seed)
    truth = truth or SensorErrors()
    drift = drift or ThermalDrift(ref_c=0.5 * (start_c + set_c))
    C = random_rotations(n, rng)
    t = np.arange(n) / rate_hz
    temp = set_c + (start_c - set_c) * np.exp(-t / tau_s)
    B = to_body(C, earth_field_ned(field_uT, dip_deg))
    G = to_body(C, gravity_ned(STANDARD_GRAVITY))
    LB = B @ np.linalg.inv(truth.K).T
    m = drift.drift_readings(LB, truth.b, temp) + rng.normal(0.0, truth.mag_noise_uT, B.shape)
    g = G + rng.normal(0.0, truth.accel_noise_ms2, G.shape)
    temp_read = temp + rng.normal(0.0, temp_noise_c, n)
    return SyntheticSet(SampleSet(t, g, m, temp_c=temp_read), truth, field_uT, dip_deg, B, G,
                        disturbed=np.zeros(n, bool), drift=drift)
