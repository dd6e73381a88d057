"""The whole simulated bench in one object: clock, turntable (Modbus) and sensor sub (pty).

The turntable's Modbus server runs on its own event loop in a background thread, as a
device would; the sensor sub runs its own threads.  Both read one clock, and the sub
takes its attitude from the turntable's motion model.  Used by ``magbench sim``, by the
tests and by the demo; drivers talk to it only through Modbus and the serial line.

The clock is a ``SimClock`` running ``speed`` times faster than the wall clock, or, for a
repeatable run, the host's ``LockstepClock`` given as ``clock`` (then host and devices share
one time, and the simulation moves only when the host has taken everything due).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from bench.clock import DEVICE, Clock, ClockThread, sleep_until
from bench.errors import UserInputError
from sim_drivers import sensor_protocol as sp
from sim_drivers.clock import SimClock
from sim_drivers.loop_thread import LoopThread
from sim_drivers.motion import MotionModel
from sim_drivers.scenario import Scenario
from sim_drivers.sensor_sub import SensorSubSimulator
from sim_drivers.turntable_server import TurntableSimulator

T = TypeVar("T")
HOST = "127.0.0.1"
DEFAULT_MODBUS_PORT = 5020
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class BenchAddresses:
    modbus_host: str
    modbus_port: int
    sensor_port: str  # the sub's serial device path
    rtu_port: str | None = None  # the turntable over RTU on a serial device, if asked for


class SimulatedBench:
    """Start with ``start()`` (or ``with``); everything stops on ``close()``.  ``state_dir``:
    where the sub keeps its calibration block, a file per serial, across benches (None: in
    memory, for this bench's life)."""

    def __init__(self, scenario: Scenario | None = None, *, speed: float | None = None,
                 clock: Clock | None = None, modbus_port: int = 0, rtu: bool = False,
                 state_dir: Path | None = None) -> None:
        self.scenario = scenario or Scenario()
        if clock is None:
            clock = SimClock(self.scenario.speed if speed is None else speed)
        self.clock = clock
        # the watchdog watches the host: in wall time when the simulation runs faster
        # (a lock-step clock's speed is 1; a paused one, 0, steps the watchdog by hand too)
        scale = getattr(clock, "speed", 1.0) or 1.0
        self.motion = MotionModel(self.clock, liveness_scale=scale)
        self._modbus_port = modbus_port
        self._rtu = rtu
        self._loop = LoopThread("sim-modbus")
        self.turntable = TurntableSimulator(self.clock, self.motion)
        sc = self.scenario
        self.physics = sc.physics()
        self.sensor = SensorSubSimulator(
            self.clock, self.motion, self.physics, rate_hz=sc.rate_hz, seed=sc.seed,
            autostart=sc.autostart, drop_probability=sc.drop_probability,
            corrupt_probability=sc.corrupt_probability, state_dir=state_dir,
            cal_binary32=sc.cal_binary32, cal_worn_cell=sc.cal_faults.worn_cell,
            identity=sp.Identity(serial=f"SIM-{sc.seed:06d}", protocol_version=sc.protocol_version,
                                 firmware=f"{sc.protocol_version}.0.0"))
        self.addresses: BenchAddresses | None = None
        self._closing = clock.event()
        self._fault_thread: ClockThread | None = None

    def start(self) -> BenchAddresses:
        try:
            port = self._loop.run(self.turntable.start_tcp(HOST, self._modbus_port))
        except OSError as exc:
            self.close()
            raise UserInputError(f"cannot serve Modbus on {HOST}:{self._modbus_port} ({exc}); "
                                 "choose another --modbus-port") from None
        rtu_path = self._loop.run(self.turntable.start_rtu_pty()) if self._rtu else None
        sensor_path = self.sensor.start()
        if self.scenario.stuck_axis is not None:
            self.sensor.stick_axis(_AXES[self.scenario.stuck_axis])
        self._arm_cal_faults()
        self.addresses = BenchAddresses(HOST, port, sensor_path, rtu_path)
        if self.scenario.turntable_faults:
            self._fault_thread = self.clock.thread(self._inject_scheduled, "sim-faults",
                                                   phase=DEVICE)
            self._fault_thread.start()
        return self.addresses

    def _arm_cal_faults(self) -> None:
        """The scenario's calibration-memory faults, each once (the first load meets them)."""
        faults = self.scenario.cal_faults
        if faults.power_loss_after_chunks is not None:
            self.sensor.power_loss(after_chunks=faults.power_loss_after_chunks)
        elif faults.power_loss_before_commit:
            self.sensor.power_loss(before_commit=True)
        if faults.corrupt_chunk:
            self.sensor.corrupt_next_chunk()

    def _inject_scheduled(self) -> None:
        """The scenario's turntable faults, each at its simulated time."""
        for fault in self.scenario.turntable_faults:
            if not sleep_until(self.clock, fault.t_s, self._closing):
                return
            self.inject(fault.fault, fault.axis, fault.duration_s)

    def inject(self, fault: str, axis: Any = None, duration_s: float | None = None) -> None:
        """A turntable fault (see ``TurntableSimulator.inject``), from any thread."""
        self.call(self.turntable.inject, fault, axis, duration_s)

    def clear(self, fault: str, axis: Any = None) -> None:
        self.call(self.turntable.clear, fault, axis)

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` in the turntable's event-loop thread."""
        return self._loop.call(fn, *args)

    def close(self) -> None:
        self._closing.set()
        if self._fault_thread is not None:
            self._fault_thread.join(timeout=5)
        self.sensor.stop()
        if self._loop.running:
            try:
                self._loop.run(self.turntable.stop())
            finally:
                self._loop.close()

    def __enter__(self) -> SimulatedBench:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
