"""The robust spread the fits, the screening and the clock maps share: 1.4826 × the median
absolute deviation, which is the standard deviation for normal data and hardly moves for a
few wild points."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution × this = its standard deviation


def robust_scale(x: ArrayLike, centre: float | None = None) -> float:
    """1.4826 × the median of ``|x − centre|`` (``centre``: the median of ``x`` if None)."""
    x = np.asarray(x)
    return MAD_TO_SIGMA * float(np.median(np.abs(x - (np.median(x) if centre is None
                                                      else centre))))
