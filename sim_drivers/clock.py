"""The simulator's clock: simulated time, shared by every simulated device.

``SimClock`` runs ``speed`` times faster than the wall clock (a 60 s sweep in about a
second), or is paused (``speed=0``) and stepped by hand for tests.  In a lock-step
simulation the devices share the host's ``bench.clock.LockstepClock`` instead; the device
code is written against the ``bench.clock.Clock`` port and runs on either.
"""

from __future__ import annotations

import math
import threading
from typing import Protocol

from bench.clock import RealTimeClock


class SimClock(RealTimeClock):
    """A ``RealTimeClock`` with the blocking helper the simulator's tests use."""

    def sleep_until(self, sim_t: float, stop: threading.Event | None = None) -> bool:
        """Block until simulated time ``sim_t``; False if ``stop`` was set first."""
        while (remaining := sim_t - self.now()) > 0:
            delay = min(self.wall_delay(remaining), 0.05)
            if stop is not None:
                if stop.wait(delay):
                    return False
            else:
                threading.Event().wait(delay)
        return True


class TableAngles(Protocol):
    """What the sensor-sub simulator needs from the turntable: its encoder angles."""

    def angles_at(self, sim_t: float) -> tuple[float, float]:
        """(outer_deg, inner_deg) at simulated time ``sim_t`` (advancing the motion)."""
        ...


def device_ticks(t_s: float, per_s: float) -> int:
    """Whole ticks (``per_s`` a second: 1000 for ms, 10⁶ for µs) of a device clock at
    simulated time ``t_s``.

    A time on the lock-step grid (k ms) is a float a few ulp either side of k ms, and a
    plain floor would lose a tick at whichever boundaries happen to round low; so a time
    within 4 ulp below a boundary counts as on it (the product carries two roundings)."""
    x = t_s * per_s
    return math.floor(x + 4.0 * math.ulp(x))
