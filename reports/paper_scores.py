"""How the reproduction scores a calibration of the paper's experiments, against the
simulator's truth on the same samples (the paper's figures, measured the paper's way).

* field error: ``‖K(m − b)‖ − F`` per sample; its range is the largest |error| (the
  paper's "within ±0.2 µT", Fig. 5);
* azimuth error: the paper's eq. 1 heading ``atan2(Bx, By)`` of the compensated field minus
  that of the Earth's true field at the sample, absolute, averaged (its Fig. 6 and "mean
  absolute error 2.1°").  On a vertical tool this heading is the magnetic toolface: it
  turns with the spin.  The paper subtracts a "0° reference"; ours is the true heading at
  each sample, so a perfect compensation scores 0 and nothing is fitted away.  Also given
  less its constant part (``without_constant``): one-axis data cannot fix the heading
  reference (a rotation of K about the spin axis changes neither ‖B‖ nor g·B), so that
  part is what the data do determine;
* the noise floor: the same measures for the true K and b (the sensor's, plus a magnet
  fixed to the sub) on the same samples.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bench.calibration import CalibrationResult
from bench.calibration.evaluation import plane_heading_error_deg, without_constant_deg
from bench.calibration.params import apply
from bench.geomag import ReferenceField
from bench.reference.samples import SampleSet

Array = NDArray[np.float64]
SPIN_AXIS = np.array([0.0, 0.0, 1.0])  # the sub's axis, vertical on the table and the rig


@dataclass(frozen=True)
class Solve:
    """One calibration of an experiment's samples: method, search (None: lm, auto), seed."""

    method: str
    search: str | None
    seed: int
    result: CalibrationResult

    @property
    def label(self) -> str:
        return self.method if self.search is None else f"{self.method} --search {self.search}"


@dataclass
class Score:
    field_error_uT: Array  # per sample
    azimuth_error_deg: Array  # per sample, signed, against the true heading

    @property
    def field_range_uT(self) -> float:
        return float(np.max(np.abs(self.field_error_uT)))

    @property
    def field_rms_uT(self) -> float:
        return float(np.sqrt(np.mean(self.field_error_uT ** 2)))

    @property
    def azimuth_mae_deg(self) -> float:
        return float(np.mean(np.abs(self.azimuth_error_deg)))

    @property
    def azimuth_mae_less_constant_deg(self) -> float:
        return float(np.mean(np.abs(without_constant_deg(self.azimuth_error_deg))))


@dataclass
class Experiment:
    """One of the paper's experiments as run on the bench, and every solve of its data."""

    name: str  # turntable, drilling
    procedure: str
    run_uid: str
    samples: SampleSet
    earth_uT: Array  # the Earth's true field behind each sample (sensor axes)
    truth_K: Array
    truth_b: Array  # the sensor's offset plus a magnet fixed to the sub
    reference: ReferenceField
    solves: list[Solve]
    seeds: int
    population: int
    iterations: int
    procedure_results: dict[str, Any] = field(default_factory=dict)

    def score(self, K: Array, b: Array) -> Score:
        B = apply(K, b, self.samples.m)
        return Score(np.linalg.norm(B, axis=1) - self.reference.total_uT,
                     plane_heading_error_deg(self.earth_uT, B, SPIN_AXIS))

    @property
    def floor(self) -> Score:
        return self.score(self.truth_K, self.truth_b)

    def labels(self) -> list[str]:
        return list(dict.fromkeys(s.label for s in self.solves))

    def of(self, label: str) -> list[Solve]:
        return [s for s in self.solves if s.label == label]

    def typical(self, label: str) -> Solve:
        """The seed with the median azimuth error: the run a figure shows for a method."""
        solves = sorted(self.of(label), key=lambda s: self.score(s.result.K,
                                                                  s.result.b).azimuth_mae_deg)
        return solves[(len(solves) - 1) // 2]


@dataclass(frozen=True)
class Summary:
    """A method's figures over the seeds: means, and the spread of the azimuth error."""

    label: str
    field_range_uT: float
    field_rms_uT: float
    azimuth_mae_deg: float
    azimuth_mae_min_deg: float
    azimuth_mae_max_deg: float
    azimuth_less_constant_deg: float
    runtime_s: float
    warned: int  # of the seeds, how many results carry a warning
    model: str


def summarise(exp: Experiment, label: str) -> Summary:
    solves = exp.of(label)
    scores = [exp.score(s.result.K, s.result.b) for s in solves]
    mae = [sc.azimuth_mae_deg for sc in scores]
    return Summary(label, statistics.mean(sc.field_range_uT for sc in scores),
                   statistics.mean(sc.field_rms_uT for sc in scores), statistics.mean(mae),
                   min(mae), max(mae),
                   statistics.mean(sc.azimuth_mae_less_constant_deg for sc in scores),
                   statistics.mean(s.result.runtime_s for s in solves),
                   sum(bool(s.result.warnings) for s in solves),
                   "/".join(sorted({s.result.model for s in solves})))


def ranking(summaries: Sequence[Summary], key: str = "azimuth_mae_deg") -> list[str]:
    """Labels best first by ``key``."""
    return [s.label for s in sorted(summaries, key=lambda s: getattr(s, key))]
