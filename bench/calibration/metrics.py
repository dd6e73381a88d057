"""How well a calibration explains the data: field magnitude and dip against the reference."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bench.calibration.params import apply
from bench.reference import survey

Array = NDArray[np.float64]


def field_metrics(g: Array, m: Array, K: Array, b: Array, field_uT: float,
                  dip_deg: float) -> dict[str, float]:
    B = apply(K, b, m)
    field_err = survey.total(B) - field_uT
    dip_err = survey.dip_deg(g, B) - dip_deg
    return {
        "field_error_rms_uT": float(np.sqrt(np.mean(field_err**2))),
        "field_error_max_uT": float(np.max(np.abs(field_err))),
        "field_error_mean_uT": float(np.mean(field_err)),
        "dip_error_rms_deg": float(np.sqrt(np.mean(dip_err**2))),
        "dip_error_max_deg": float(np.max(np.abs(dip_err))),
        "samples": int(len(m)),
    }


def disturbed_stretches(t_s: Array, flagged: NDArray[np.bool_], max_gap: int = 3
                        ) -> list[tuple[float, float, int]]:
    """Contiguous runs of flagged samples as (t_start, t_end, count); gaps of up to
    ``max_gap`` clean samples inside a run do not split it."""
    idx = np.flatnonzero(flagged)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > max_gap + 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [idx.size - 1]])
    return [(float(t_s[idx[s]]), float(t_s[idx[e]]), int(e - s + 1))
            for s, e in zip(starts, ends, strict=True)]
