"""Magnetometer calibration: the paper's model, objective and optimisers, the classical
baseline, and the observability check."""

from bench.calibration.api import METHODS, CalibrationResult, calibrate

__all__ = ["METHODS", "CalibrationResult", "calibrate"]
