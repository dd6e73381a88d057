"""The uncertainty budget of a verification of the instrument's own corrected output.

When the sub applies the coefficients itself (``source=tool``), the stations' readings are
its corrected output B, not raw readings: the coefficients' estimation error is part of
what the check measures, not an uncertainty of the measurement.  The budget is the same
(``uncertainty_budget``) with two changes: the stations' readings are mapped back to the
raw readings they stand for (m = K⁻¹B + b, with the K, b the sub holds), so the station
arithmetic gives B again; and the ``fit`` term is replaced by the rounding of the loaded
coefficients (binary32 storage: each value within 2⁻²⁴ of it, relative; binary64: 2⁻⁵³),
taken as uniform.  The sub's own 1 nT output quantisation is in the stations' scatter.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from bench.calibration.params import pack
from bench.certification.uncertainty import (
    Budget,
    CalibrationData,
    ReferenceUncertainty,
    Station,
    fit_covariance,
    uncertainty_budget,
)
from bench.geomag import ReferenceField
from bench.run.calibrations import AppliedCalibration

BINARY32_REL = 2.0**-24  # a binary64 value rounded to binary32 moves by at most this
BINARY64_REL = 2.0**-53


def rounding_covariance(theta: np.ndarray, binary32: bool) -> np.ndarray:
    """The covariance of the coefficients' storage rounding (independent, uniform)."""
    rel = BINARY32_REL if binary32 else BINARY64_REL
    u = np.abs(np.asarray(theta, float)) * rel / math.sqrt(3.0)
    return np.diag(u**2)


def raw_equivalent(stations: list[Station], K: np.ndarray, b: np.ndarray) -> list[Station]:
    """The stations with the sub's corrected output mapped back to raw readings."""
    K_inv = np.linalg.inv(K)
    return [dataclasses.replace(s, m=s.m @ K_inv.T + b) for s in stations]


def tool_budget(data: CalibrationData, applied: AppliedCalibration, stations: list[Station],
                reference: ReferenceField, reference_u: ReferenceUncertainty, *,
                encoder_deg: float, bearing_deg: float) -> Budget:
    """The budget of the stations of a verification with ``source=tool``."""
    K, b = np.asarray(applied.K, float), np.asarray(applied.b, float)
    theta = pack(K, b)
    fit = dataclasses.replace(fit_covariance(data, theta),
                              cov=rounding_covariance(theta, applied.binary32))
    budget = uncertainty_budget(data, theta, raw_equivalent(stations, K, b), reference,
                                reference_u, encoder_deg=encoder_deg, bearing_deg=bearing_deg,
                                fit=fit)
    storage = "binary32" if applied.binary32 else "binary64"
    note = (f"verified on the instrument's corrected output: the fit term is the rounding of "
            f"the loaded coefficients ({storage} storage)")
    return dataclasses.replace(budget, notes=(*budget.notes, note))
