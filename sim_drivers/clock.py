"""One simulated clock shared by every simulated device.

Simulated time runs ``speed`` times faster than the wall clock, so a 60 s sweep can run
in about a second; device timestamps are simulated time.  The clock can also be paused
and stepped by hand (``speed=0``) for deterministic tests.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Protocol


class SimClock:
    def __init__(self, speed: float = 1.0) -> None:
        if speed < 0:
            raise ValueError("speed must be ≥ 0")
        self._lock = threading.Lock()
        self._speed = float(speed)
        self._wall0 = time.monotonic()
        self._sim0 = 0.0

    @property
    def speed(self) -> float:
        return self._speed

    def set_speed(self, speed: float) -> None:
        """Change the speed without a jump in simulated time."""
        with self._lock:
            self._sim0 = self._now_locked()
            self._wall0 = time.monotonic()
            self._speed = float(speed)

    def now(self) -> float:
        """Simulated seconds since the clock started."""
        with self._lock:
            return self._now_locked()

    def advance(self, seconds: float) -> None:
        """Step simulated time by hand (for tests with speed 0)."""
        with self._lock:
            self._sim0 += seconds

    def wall_delay(self, sim_seconds: float) -> float:
        """Wall-clock seconds until ``sim_seconds`` more simulated time has passed."""
        if self._speed == 0:
            return 0.01
        return max(sim_seconds, 0.0) / self._speed

    def sleep_until(self, sim_t: float, stop: threading.Event | None = None) -> bool:
        """Block until simulated time ``sim_t``; False if ``stop`` was set first."""
        while True:
            remaining = sim_t - self.now()
            if remaining <= 0:
                return True
            delay = min(self.wall_delay(remaining), 0.05)
            if stop is not None:
                if stop.wait(delay):
                    return False
            else:
                time.sleep(delay)

    async def async_sleep_until(self, sim_t: float) -> None:
        while (remaining := sim_t - self.now()) > 0:
            await asyncio.sleep(min(self.wall_delay(remaining), 0.05))

    def _now_locked(self) -> float:
        return self._sim0 + (time.monotonic() - self._wall0) * self._speed


class TableAngles(Protocol):
    """What the sensor-sub simulator needs from the turntable: its encoder angles."""

    def angles_at(self, sim_t: float) -> tuple[float, float]:
        """(outer_deg, inner_deg) at simulated time ``sim_t`` (advancing the motion)."""
        ...
