"""The simulated bench's truth behind every sample the sub sends: the Earth's field and the
magnets' field in sensor axes, keyed by the sub's own timestamp.

Why a tap: the drivers see only what a real sub sends (raw readings); an accuracy figure
needs what the field really was at each of those samples.  The tap wraps the physics'
``sample`` so the samples read back from the store can be matched to their truth by the
device time stamped on each frame, whatever the pairing or the store did in between.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class TruthTap:
    """Install on a running ``SimulatedBench``; ``truth_for(samples)`` afterwards."""

    def __init__(self, simbench: Any) -> None:
        self._earth: dict[int, Array] = {}
        self._magnets: dict[int, Array] = {}
        self._total: dict[int, Array] = {}  # the field as computed (not earth + magnets)
        physics, sensor = simbench.physics, simbench.sensor
        original = physics.sample

        def sample(t_s: Any, outer: Any, inner: Any) -> Any:
            readings = original(t_s, outer, inner)
            # the sub stamps a frame with µs since its clock origin (its last reset); the
            # physics is sampled at simulated time, so the key is the difference
            clock0 = round(sensor.clock_origin_s * 1e6)
            for t, B, Bm in zip(np.atleast_1d(t_s), readings.B_true_uT,
                                readings.B_magnets_uT, strict=True):
                key = round(float(t) * 1e6) - clock0
                self._earth[key] = B - Bm
                self._magnets[key] = Bm
                self._total[key] = B
            return readings

        physics.sample = sample

    def truth_for(self, t_s: Any) -> tuple[NDArray[np.bool_], Array, Array]:
        """For device times ``t_s``: which have a truth, and for those the Earth's field
        and the magnets' field (N×3 each, µT, sensor axes)."""
        keys = np.rint(np.asarray(t_s, float) * 1e6).astype(np.int64)
        keep = np.array([int(k) in self._earth for k in keys], bool)
        earth = np.array([self._earth[int(k)] for k in keys[keep]], float).reshape(-1, 3)
        magnets = np.array([self._magnets[int(k)] for k in keys[keep]], float).reshape(-1, 3)
        return keep, earth, magnets

    def field_for(self, samples: Any) -> tuple[Any, Array]:
        """The samples (a ``SampleSet``) that have a truth, and the total field behind each
        (N×3, µT, sensor axes): ``reports.comparison``'s truth for bench data."""
        keep, _, _ = self.truth_for(samples.t_s)
        keys = np.rint(np.asarray(samples.t_s, float)[keep] * 1e6).astype(np.int64)
        B = np.array([self._total[int(k)] for k in keys], float).reshape(-1, 3)
        return samples.subset(keep), B
