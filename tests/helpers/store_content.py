"""What the store's tests put into a store: a run, sample records made from a
``SampleSet``, and a calibration result with every field set."""

from __future__ import annotations

import numpy as np

from bench.calibration.api import CalibrationResult
from bench.calibration.observability import Observability
from bench.ports import Sample
from bench.reference.samples import SampleSet
from bench.store import RunRef, Store


def new_run(store: Store, procedure: str = "multi-position") -> RunRef:
    return store.create_run(procedure, "2", {"rate_deg_s": 10.0, "tilts": [0, 30]},
                            {"station": {"name": "bay 1"}},
                            {"sensor": {"serial": "SN-123", "firmware": "4.2"},
                             "turntable": {"map_version": 3}}, "alice")


def rows_of(samples: SampleSet, segment: str | None = None, seq0: int = 0,
            optional: bool = True) -> list[Sample]:
    """Sample records for a SampleSet; the optional columns are made up when asked for."""
    out = []
    for i in range(len(samples)):
        temp, outer, inner, bound = (20.0 + 0.01 * i, 3.0 * i % 360, 30.0, 1e-3) if optional \
            else (None, None, None, None)
        out.append(Sample(1000.0 + float(samples.t_s[i]), float(samples.t_s[i]), seq0 + i,
                          tuple(map(float, samples.g[i])), tuple(map(float, samples.m[i])),
                          temp, i % 3, outer, inner, bound, segment))
    return out


def write(store: Store, run: RunRef, rows: list[Sample]) -> None:
    with store.sample_writer(run) as writer:
        writer.add(rows)



def made_result() -> CalibrationResult:
    obs = Observability(False, 9, float("inf"), ["b_z", "k_zz"], np.array([0.0, 0.0, 1.0]))
    return CalibrationResult("iso", "planar", np.eye(3) * 1.01, np.array([1.5, -2.0, 0.25]),
                             52.84, 53.83, {"field_rms_uT": 0.12, "dip_rms_deg": 0.03}, obs,
                             1.25, 12000, 7, np.array([3.0, 2.0, 1.5]),
                             ["fitted the identifiable sub-model"])
