"""Side-by-side comparison of the calibration methods on data with a known truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bench.calibration import CalibrationResult, calibrate
from bench.calibration.evaluation import (
    azimuth_error_deg,
    parameter_errors,
    plane_heading_error_deg,
    rms,
)
from bench.calibration.objective import PaperObjective
from bench.calibration.params import apply, pack
from bench.reference.samples import SampleSet


class Truth(Protocol):
    K: np.ndarray
    b: np.ndarray


class KnownTruth(Protocol):
    """A data set whose generator knows the truth (``sim_drivers.datasets.KnownTruth``)."""

    samples: SampleSet
    truth: Truth
    field_uT: float
    dip_deg: float
    B_true: np.ndarray  # noise-free field in sensor axes, N×3 (µT)
    rotation_axis: np.ndarray | None  # physical axis for single-axis data
    disturbed: np.ndarray  # samples a magnet disturbed (empty: none)


@dataclass
class ComparisonRow:
    dataset: str
    method: str
    model: str
    runtime_s: float
    objective: float
    field_rms_uT: float
    angle_error_deg: float  # azimuth (full attitude) or plane heading (single axis), RMS
    k_error: float
    b_error_uT: float
    identifiable: bool
    warned: bool = False  # the result carries a warning (unfit to certify)


def angle_error(data: KnownTruth, K: np.ndarray, b: np.ndarray) -> float:
    """RMS azimuth or plane-heading error against the truth, on undisturbed samples."""
    keep = ~data.disturbed if data.disturbed.size else np.ones(len(data.samples), bool)
    B_est = apply(K, b, data.samples.m)[keep]
    B_true = data.B_true[keep]
    if data.rotation_axis is not None:
        return rms(plane_heading_error_deg(B_true, B_est, data.rotation_axis))
    return rms(azimuth_error_deg(data.samples.g[keep], B_true, B_est))


def noise_floor(data: KnownTruth) -> float:
    """The angle error the true parameters themselves give (noise only)."""
    return angle_error(data, data.truth.K, data.truth.b)


def row_for(name: str, data: KnownTruth, result: CalibrationResult) -> ComparisonRow:
    objective = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    k_err, b_err = parameter_errors(result.K, result.b, data.truth.K, data.truth.b)
    return ComparisonRow(name, result.method, result.model, result.runtime_s,
                         float(objective(pack(result.K, result.b))[0]),
                         result.metrics["field_error_rms_uT"],
                         angle_error(data, result.K, result.b),
                         k_err, b_err, result.observability.identifiable,
                         bool(result.warnings))


def compare(name: str, data: KnownTruth, methods: tuple[str, ...], seed: int = 0,
            population: int = 20, iterations: int = 600) -> list[ComparisonRow]:
    rows = []
    for method in methods:
        result = calibrate(data.samples, method, field_uT=data.field_uT, dip_deg=data.dip_deg,
                           seed=seed, population=population, iterations=iterations)
        rows.append(row_for(name, data, result))
    return rows


def uncalibrated_row(name: str, data: KnownTruth) -> ComparisonRow:
    eye, zero = np.eye(3), np.zeros(3)
    objective = PaperObjective(data.samples.g, data.samples.m, data.field_uT, data.dip_deg)
    field_rms = rms(np.linalg.norm(data.samples.m, axis=1) - data.field_uT)
    k_err, b_err = parameter_errors(eye, zero, data.truth.K, data.truth.b)
    return ComparisonRow(name, "none", "-", 0.0, float(objective(pack(eye, zero))[0]),
                         field_rms, angle_error(data, eye, zero), k_err, b_err, False)


HEADER = ("data", "method", "model", "time ms", "objective", "|B| rms µT", "angle rms °",
          "K err %", "b err µT", "identified", "warned")


def format_table(rows: list[ComparisonRow], floors: dict[str, float] | None = None) -> str:
    """A plain-text table; ``floors`` adds the noise-floor angle error per data set."""
    lines = [HEADER]
    for r in rows:
        lines.append((r.dataset, r.method, r.model, f"{r.runtime_s * 1e3:.1f}",
                      f"{r.objective:.4g}", f"{r.field_rms_uT:.3f}", f"{r.angle_error_deg:.3f}",
                      f"{100 * r.k_error:.3f}", f"{r.b_error_uT:.3f}",
                      "yes" if r.identifiable else "no", "yes" if r.warned else "no"))
    for name, floor in (floors or {}).items():
        lines.append((name, "truth", "noise floor", "", "", "", f"{floor:.3f}", "", "", "",
                      ""))
    widths = [max(len(row[i]) for row in lines) for i in range(len(HEADER))]
    out = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
           for row in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)
