"""The nightly campaign's regression rule, as pure math (no store, no app).

A figure is compared with the median of its last ``window`` nights (at least
``min_nights``, else there is no baseline).  It is flagged when it moves in the worse
direction by more than the largest of: ``k`` robust standard deviations (1.4826 × MAD), a
per-metric absolute floor, and a relative fraction of the median.  Lock-step figures repeat
exactly, so MAD is often 0: the floors are what keep a 1e-12 change from being flagged.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from bench.reference.robust import MAD_TO_SIGMA

WINDOW = 14
MIN_NIGHTS = 5
K_MAD = 4.0
RELATIVE = 0.05

NO_BASELINE, OK, REGRESSION, IMPROVED = "no baseline", "ok", "regression", "improved"


@dataclass(frozen=True)
class Judgement:
    """Tonight's figure against its history."""

    status: str  # no baseline, ok, regression, improved
    value: float | None
    median: float | None = None
    mad: float | None = None
    threshold: float | None = None  # allowed move in the worse direction
    nights: int = 0  # nights in the baseline

    @property
    def flagged(self) -> bool:
        return self.status == REGRESSION


def judge(history: Sequence[float | None], value: float | None, better: str,
          abs_floor: float, *, relative: float = RELATIVE, window: int = WINDOW,
          min_nights: int = MIN_NIGHTS, k: float = K_MAD) -> Judgement:
    """Judge ``value`` against ``history`` (oldest first, tonight excluded).

    ``better`` is ``lower`` or ``higher``; missing or non-finite past values are skipped.
    A missing tonight's value is never a regression (the failed check says why instead).
    """
    if better not in ("lower", "higher"):
        raise ValueError(f"better must be 'lower' or 'higher', got {better!r}")
    past = [float(v) for v in history if v is not None and math.isfinite(v)][-window:]
    if value is None or not math.isfinite(value):
        return Judgement(NO_BASELINE if len(past) < min_nights else OK, value,
                         nights=len(past))
    if len(past) < min_nights:
        return Judgement(NO_BASELINE, value, nights=len(past))
    median = statistics.median(past)
    mad = statistics.median(abs(v - median) for v in past)
    threshold = max(k * MAD_TO_SIGMA * mad, abs_floor, relative * abs(median))
    worse = value - median if better == "lower" else median - value
    status = REGRESSION if worse > threshold else IMPROVED if -worse > threshold else OK
    return Judgement(status, value, median, mad, threshold, len(past))
