"""Simulated sensor subs, each read by the real driver over its pty, on one lock-step clock:
the ``make_sub`` fixture of the driver's tests, and ``fake``, a scripted line where a test
needs one the simulator will not produce (``tests/conftest.py`` registers them and
``sub_driver``; a module that wants other driver arguments for every sub defines its own
``sub_driver``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pty_device import FakeDevice

from bench.clock import LockstepClock
from bench.geomag import ReferenceField
from drivers.sensor_sub import SensorSub
from sim_drivers.sensor_physics import SensorPhysics
from sim_drivers.sensor_sub import SensorSubSimulator

REF = ReferenceField(total_uT=52.84, dip_deg=53.83, declination_deg=-5.44, source="test")
MakeSub = Callable[..., tuple[SensorSubSimulator, SensorSub]]


class ConstantRate:
    """A fake turntable: 6°/s about the outer axis, inner fixed (a pure function of time)."""

    def __init__(self, rate_deg_s: float = 6.0, inner_deg: float = 30.0) -> None:
        self.rate_deg_s, self.inner_deg = rate_deg_s, inner_deg

    def angles_at(self, sim_t: float) -> tuple[float, float]:
        return (self.rate_deg_s * sim_t) % 360.0, self.inner_deg


@pytest.fixture
def sub_driver() -> dict[str, Any]:
    """The driver's keyword arguments for every sub of the module (none: its defaults)."""
    return {}


@pytest.fixture
def make_sub(sub_driver: dict[str, Any]) -> Iterator[MakeSub]:
    """``make_sub(rate_hz=20, seed=0, driver=None, **sim_kwargs)``: a simulated sub
    (deterministic from its seed) and its driver, on one lock-step clock (``sim.clock``;
    the test's thread an actor); all closed at the end."""
    clock = LockstepClock()
    made: list[tuple[SensorSubSimulator, SensorSub]] = []

    def make(rate_hz: int = 20, seed: int = 0, driver: dict | None = None,
             **kwargs: object) -> tuple[SensorSubSimulator, SensorSub]:
        sim = SensorSubSimulator(clock, ConstantRate(),
                                 SensorPhysics(reference=REF, seed=seed), rate_hz=rate_hz,
                                 seed=seed, **kwargs)
        sub = SensorSub(sim.start(), clock=clock, **{**sub_driver, **(driver or {})})
        made.append((sim, sub))
        return sim, sub

    with clock.actor():
        yield make
        for sim, sub in made:
            sub.close()
            sim.stop()


@pytest.fixture
def fake() -> Iterator[FakeDevice]:
    """A scripted line on a lock-step clock (``fake.clock``; the test's thread an actor)."""
    clock = LockstepClock()
    dev = FakeDevice(clock)
    with clock.actor():
        yield dev
    dev.close()
