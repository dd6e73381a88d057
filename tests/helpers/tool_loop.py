"""The tool loop's shared test parts: the raw reading behind every frame the simulated sub
sent, so that a corrected sample can be compared with the bench's arithmetic on it."""

from __future__ import annotations

from typing import Any

import numpy as np

B_LSB_UT = 1e-3  # a frame's field count: 1 nT


class RawTap:
    """The raw reading (µT, as a frame carries it) behind every frame, by device time."""

    def __init__(self, simbench: Any) -> None:
        self.raw: dict[int, np.ndarray] = {}
        physics, sensor = simbench.physics, simbench.sensor
        original = physics.sample

        def sample(t_s: Any, outer: Any, inner: Any) -> Any:
            readings = original(t_s, outer, inner)
            clock0 = round(sensor.clock_origin_s * 1e6)
            m = np.rint(np.asarray(readings.m_uT) / B_LSB_UT) * B_LSB_UT
            for t, row in zip(np.atleast_1d(t_s), m, strict=True):
                self.raw[round(float(t) * 1e6) - clock0] = row
            return readings

        physics.sample = sample

    def of(self, device_time_s: float) -> np.ndarray:
        return self.raw[round(device_time_s * 1e6)]
