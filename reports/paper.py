"""The seed paper's published numbers, in one place (Yang et al., "Error compensation of
magnetometer while drilling based on ISO", J. Electronic Measurement and Instrumentation,
DOI 10.13382/j.jemi.B2306817).

Why one module: the reproduction page, the optimiser benchmark and the tests all compare
against the same figures; a copy per script drifts.  Everything here is as printed in the
paper; what the paper does not give (the site's dip and declination) is not here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
METHODS = ("pso", "so", "iso")  # the paper's order


@dataclass(frozen=True)
class PaperResult:
    """One column of Table 2 and the method's headline figures."""

    k: tuple[float, ...]  # k1..k12: K row by row (k1..k9), then b in µT (k10..k12)
    runtime_s: float  # Table 2's mean run time
    field_error_uT: float  # Fig. 5: the field-magnitude error is within ± this
    azimuth_mae_deg: float  # Fig. 6: mean absolute azimuth error against the 0° reference

    @property
    def K(self) -> Array:
        return np.array(self.k[:9], float).reshape(3, 3)

    @property
    def b(self) -> Array:
        return np.array(self.k[9:], float)


# Table 2 (the simulated drilling run), the text around Fig. 5 and Fig. 6.
TABLE2: dict[str, PaperResult] = {
    "pso": PaperResult((1.1521, 0.5573, -0.1899, -0.2696, 0.6522, 0.1651, -0.1276, 0.8249,
                        1.9372, -40.4590, 7.6315, 18.4528), 12.98, 2.0, 5.4),
    "so": PaperResult((1.0788, 0.4385, -0.2561, -0.6963, 0.8038, 0.3912, -0.1690, 0.6833,
                       1.2636, -45.3004, 14.2394, 20.0846), 8.47, 1.2, 4.6),
    "iso": PaperResult((0.9003, 0.3042, -0.3003, -0.5001, 0.9006, 0.6000, -0.3011, 0.4006,
                        1.6000, -49.9979, 12.0036, 24.0000), 6.83, 0.2, 2.1),
}

# The sensor the reproduction simulates: the paper's ISO column, its best estimate of the
# real sub (the paper publishes no true K and b).
SENSOR_K = TABLE2["iso"].K
SENSOR_B = TABLE2["iso"].b

SITE_FIELD_UT = 52.65  # "the lab's true field", both experiments
SITE_LAT_DEG, SITE_LON_DEG = 35.0, 113.0  # the drilling lab, 35°N 113°E
POPULATION, ITERATIONS = 20, 600  # Table 1, every method
PSO_C1, PSO_C2 = 2.0, 1.5  # Table 1

TURNTABLE_RATE_DEG_S = 6.0  # one revolution about the azimuth axis, magnet moved about
DRILLING_SPIN_RAD_S = 20.0
DRILLING_RATE_HZ = 20
DRILLING_DURATION_S = 60.0
RANKING = ("iso", "so", "pso")  # best first, by every figure the paper gives
