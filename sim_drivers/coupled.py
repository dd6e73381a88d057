"""Random cross-coupled sensors and the four data shapes of issue 20, with known truth.

A researcher reproducing the paper draws sensors, not one: the raw map ``m = L·B + b`` with
L's diagonal in 0.8–1.25, its off-diagonal in ±0.25 and b in ±30 µT (σ = 0.05 µT), then
records them as a lab would:

* ``sweep``: the tool horizontal on the table, one revolution about the vertical at
  6°/s, 20 Hz (1200 samples);
* ``spin``: the paper's simulated drilling with the tool vertical, 20 rad/s at 20 Hz for
  60 s (1200 samples);
* ``stations``: 38 static stations × 20 samples (inclinations 30–120° at nine azimuths,
  toolface turned from station to station, and the tool pointing up and down);
* ``full``: 1200 attitudes spread over the sphere.

Each is scored against its noise floor (what the true K and b give on the same data):
the heading in the rotation plane with its constant part removed on the sweep, the
toolface (the same, about the tool axis) on the spin — one axis does not determine the
heading reference —, the azimuth on stations and full attitude.  The tests and
``benchmarks/optimizer_shapes.py`` share this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.calibration.evaluation import (
    azimuth_error_deg,
    plane_heading_error_deg,
    rms,
    without_constant_deg,
)
from bench.calibration.params import apply
from bench.reference.samples import SampleSet
from sim_drivers.datasets import (
    LAB_DIP_DEG,
    LAB_FIELD_UT,
    SyntheticSet,
    drilling_spin,
    full_attitude,
    single_axis_sweep,
)
from sim_drivers.physics import (
    STANDARD_GRAVITY,
    SensorErrors,
    body_to_earth,
    earth_field_ned,
    gravity_ned,
    to_body,
)

SHAPES = ("sweep", "spin", "stations", "full")
ONE_AXIS = ("sweep", "spin")
NOISE_UT = 0.05
STATION_SAMPLES = 20
STATION_INCLINATIONS = (30.0, 60.0, 90.0, 120.0)
STATION_AZIMUTHS = tuple(40.0 * k for k in range(9))


def coupled_sensor(seed: int) -> SensorErrors:
    """A random coupled sensor: L diagonal U(0.8, 1.25), off-diagonal U(−0.25, 0.25),
    b U(−30, 30) µT; K = L⁻¹, σ = 0.05 µT."""
    rng = np.random.default_rng([20, seed])
    L = rng.uniform(-0.25, 0.25, (3, 3))
    L[np.diag_indices(3)] = rng.uniform(0.8, 1.25, 3)
    return SensorErrors(K=np.linalg.inv(L), b=rng.uniform(-30.0, 30.0, 3),
                        mag_noise_uT=NOISE_UT)


def stations(truth: SensorErrors, seed: int = 0, field_uT: float = LAB_FIELD_UT,
             dip_deg: float = LAB_DIP_DEG, per_station: int = STATION_SAMPLES
             ) -> SyntheticSet:
    """38 static stations × ``per_station`` noisy samples each."""
    rng = np.random.default_rng(seed)
    plan = [(inc, az, 45.0 * i) for i, (inc, az) in enumerate(
        (inc, az) for inc in STATION_INCLINATIONS for az in STATION_AZIMUTHS)]
    plan += [(0.0, 0.0, 0.0), (180.0, 0.0, 90.0)]
    inc, az, tf = (np.repeat(np.array(v, float), per_station) for v in zip(*plan, strict=True))
    C = body_to_earth(inc, az, tf)
    B = to_body(C, earth_field_ned(field_uT, dip_deg))
    G = to_body(C, gravity_ned(STANDARD_GRAVITY))
    m = truth.raw_from_field(B) + rng.normal(0.0, truth.mag_noise_uT, B.shape)
    g = G + rng.normal(0.0, truth.accel_noise_ms2, G.shape)
    t = np.arange(len(m)) / 20.0
    return SyntheticSet(SampleSet(t, g, m), truth, field_uT, dip_deg, B, G,
                        disturbed=np.zeros(len(m), bool))


def shape(name: str, truth: SensorErrors, seed: int = 0) -> SyntheticSet:
    """One of ``SHAPES`` recorded with ``truth``."""
    if name == "sweep":
        return single_axis_sweep(1200, seed, truth=truth, inclination_deg=90.0)
    if name == "spin":
        return drilling_spin(1200, seed, truth=truth, inclination_deg=0.0)
    if name == "stations":
        return stations(truth, seed)
    if name == "full":
        return full_attitude(1200, seed, truth=truth)
    raise ValueError(f"shape is one of {', '.join(SHAPES)}, not {name!r}")


def case(name: str, sensor: int) -> SyntheticSet:
    """Sensor number ``sensor`` recorded in shape ``name`` (noise seeded by both)."""
    return shape(name, coupled_sensor(sensor), seed=1000 * sensor + SHAPES.index(name))


def shape_error(data: SyntheticSet, K: np.ndarray, b: np.ndarray) -> float:
    """RMS angle error (degrees) of K, b on ``data``, as described above."""
    B_est = apply(K, b, data.samples.m)
    if data.rotation_axis is None:
        return rms(azimuth_error_deg(data.samples.g, data.B_true, B_est))
    err = plane_heading_error_deg(data.B_true, B_est, data.rotation_axis)
    return rms(without_constant_deg(err))


def shape_floor(data: SyntheticSet) -> float:
    """``shape_error`` of the true K and b: the noise floor."""
    return shape_error(data, data.truth.K, data.truth.b)


@dataclass(frozen=True)
class Score:
    """One calibration of one case, against its floor."""

    shape: str
    sensor: int
    method: str
    model: str
    ratio: float  # shape_error / shape_floor
    warned: bool  # carries the "do not use" warning
    identifiable: bool
    identified: str
    evaluations: int
    to_within_10pct: int | None  # evaluations until the best objective ≤ 1.1 × its final
    runtime_s: float

    @property
    def silent_miss(self) -> bool:
        """Worse than 2 × the floor without the warning."""
        return self.ratio > 2.0 and not self.warned


def score(shape_name: str, sensor: int, method: str, search: str = "data",
          population: int = 20, iterations: int = 600) -> Score:
    """Calibrate case (``shape_name``, ``sensor``) with ``method`` and score it (seed =
    the sensor's number)."""
    from bench.calibration import calibrate
    from bench.calibration.optimizers.base import evaluations_to_reach

    data = case(shape_name, sensor)
    res = calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                    seed=sensor, population=population, iterations=iterations, search=search)
    startup = population * (2 if method == "iso" else 1)  # ISO: opposition doubles it
    reach = None if res.history is None else evaluations_to_reach(
        res.history, res.evaluations, startup)
    return Score(shape_name, sensor, method, res.model,
                 shape_error(data, res.K, res.b) / shape_floor(data),
                 any("do not use" in w for w in res.warnings),
                 res.observability.identifiable, res.observability.identified,
                 res.evaluations, reach, res.runtime_s)
