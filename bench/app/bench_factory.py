"""Opening the bench: the drivers for a configuration, or the simulated bench in-process,
wired to the core's ports.

``open_bench`` yields connected drivers and closes them however the block ends (the
turntable driver stops all motion when it closes).  With ``sim=True`` the simulated bench
starts first (real Modbus TCP on loopback, a real pty) and the drivers are pointed at it:
the same code path as hardware.  ``lockstep=True`` gives host and simulation one
``LockstepClock``: the run is then the same, sample for sample, whatever the machine's load,
and runs as fast as the machine allows; otherwise the simulation runs ``speed`` times
faster than the wall clock and the host keeps its own time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.acquisition.pairing import AngleRecorder
from bench.app.answerers import AutoOperator
from bench.clock import WALL_CLOCK, Clock, LockstepClock
from bench.config import BenchConfig, SensorConfig, TurntableConfig
from bench.errors import DeviceUnavailable, UserInputError
from bench.run.engine import Devices
from drivers.modbus_link import Endpoint, LinkTiming
from drivers.modbus_turntable import ModbusTurntable
from drivers.sensor_loader import SubMemory
from drivers.sensor_sub import SensorError, SensorSub
from drivers.turntable_errors import TurntableError

SIM_SPEED = 50.0


@dataclass
class BenchHandles:
    config: BenchConfig
    devices: Devices
    turntable: ModbusTurntable
    sensor: SensorSub
    sim: Any = None  # sim_drivers.bench.SimulatedBench when simulated

    @property
    def clock(self) -> Clock:
        return self.devices.clock


def endpoint(cfg: TurntableConfig) -> Endpoint:
    if cfg.transport == "rtu":
        return Endpoint.serial(cfg.serial_port, cfg.baudrate)
    return Endpoint.tcp(cfg.host, cfg.port)


@contextlib.contextmanager
def open_bench(config: BenchConfig, sim: bool = False, speed: float = SIM_SPEED,
               scenario: Any = None, lockstep: bool = False) -> Iterator[BenchHandles]:
    if lockstep and not sim:
        raise UserInputError("--lockstep needs --sim: real devices keep their own time")
    clock: Clock = LockstepClock() if lockstep else WALL_CLOCK
    with clock.actor(), contextlib.ExitStack() as stack:
        config, simbench = stack.enter_context(
            maybe_simulated(config, sim, speed, scenario, clock))
        turntable = stack.enter_context(connected_turntable(config, clock))
        sensor = stack.enter_context(connected_sensor(config, clock))
        recorder = AngleRecorder(turntable.read_positions, time_resolution_s=0.001,
                                 clock=clock)
        devices = Devices(turntable, sensor, recorder, clock, config.sensor.rate_hz,
                          SubMemory(sensor))
        yield BenchHandles(config, devices, turntable, sensor, simbench)


@contextlib.contextmanager
def maybe_simulated(config: BenchConfig, sim: bool, speed: float = SIM_SPEED,
                    scenario: Any = None, clock: Clock = WALL_CLOCK
                    ) -> Iterator[tuple[BenchConfig, Any]]:
    """With ``sim``, the simulated bench running and the configuration pointed at it."""
    if not sim:
        yield config, None
        return
    from sim_drivers.bench import SimulatedBench

    state_dir = sim_state_dir(config)
    simbench = SimulatedBench(scenario, clock=clock, state_dir=state_dir) \
        if isinstance(clock, LockstepClock) else \
        SimulatedBench(scenario, speed=speed, state_dir=state_dir)
    addr = simbench.start()
    try:
        yield config.with_overrides(
            turntable=TurntableConfig(transport="tcp", host=addr.modbus_host,
                                      port=addr.modbus_port),
            sensor=SensorConfig(port=addr.sensor_port, rate_hz=config.sensor.rate_hz)
        ), simbench
    finally:
        simbench.close()


def sim_state_dir(config: BenchConfig) -> Path:
    """The simulated sub's non-volatile memory: a folder beside the configured store, so a
    later ``--sim`` command finds the block an earlier one loaded."""
    return Path(config.store.path).parent / "sim-state"


@contextlib.contextmanager
def connected_turntable(config: BenchConfig, clock: Clock = WALL_CLOCK
                        ) -> Iterator[ModbusTurntable]:
    """The turntable driver, connected; closing it stops all motion."""
    kwargs: dict[str, Any] = {"map_path": config.turntable.map} if config.turntable.map \
        else {}
    try:
        timing = LinkTiming(config.turntable.timeout_s, config.turntable.retries)
        turntable = ModbusTurntable(endpoint(config.turntable), timing=timing,
                                    device_id=config.turntable.device_id, clock=clock,
                                    **kwargs)
        turntable.connect()
    except TurntableError as exc:
        raise DeviceUnavailable(f"turntable at {endpoint(config.turntable)}: {exc}; check "
                                "its power and cable and [turntable] in the configuration"
                                ) from None
    try:
        yield turntable
    finally:
        turntable.close()


@contextlib.contextmanager
def connected_sensor(config: BenchConfig, clock: Clock = WALL_CLOCK) -> Iterator[SensorSub]:
    """The sensor sub's driver, its output rate set."""
    try:
        sensor = SensorSub(config.sensor.port, baudrate=config.sensor.baudrate, clock=clock)
    except SensorError as exc:
        raise DeviceUnavailable(f"sensor sub at {config.sensor.port}: {exc}; check its "
                                "cable and [sensor] in the configuration") from None
    try:
        try:
            sensor.set_rate(config.sensor.rate_hz)
        except SensorError as exc:
            raise DeviceUnavailable(f"sensor sub at {config.sensor.port}: {exc}; check its "
                                    "power and cable and [sensor] in the configuration"
                                    ) from None
        yield sensor
    finally:
        sensor.close()


# Where the simulated operator puts the magnet for the n-th "move the magnet" prompt:
# around the sub, 25 cm away, in the room (a disturbance the calibration must see through).
_MAGNET_SPOTS = [(0.25, 0.0, 0.05), (0.0, 0.25, -0.05), (-0.2, -0.15, 0.0),
                 (0.15, -0.2, 0.1), (-0.1, 0.22, -0.1)]


def sim_operator(simbench: Any) -> AutoOperator:
    """An operator for the simulated bench: it moves the magnet, fixes one to the collar
    and re-clamps the sub when asked, by acting on the simulation's physics."""
    from sim_drivers.sensor_physics import Magnet, Mounting

    physics = simbench.physics
    room_magnet: list[int] = []
    collar_magnets: list[int] = []

    def move_magnet(data: Mapping[str, Any]) -> None:
        spot = _MAGNET_SPOTS[int(data.get("position", 0)) % len(_MAGNET_SPOTS)]
        if not room_magnet or physics.magnets[room_magnet[0]].position_m[0] > 1e3:
            room_magnet.clear()
            room_magnet.append(physics.add_magnet(Magnet(spot, (0.0, 0.0, 0.3), "room")))
        else:
            physics.move_magnet(room_magnet[0], spot)

    def fix_magnet(data: Mapping[str, Any]) -> None:
        collar_magnets.append(physics.add_magnet(
            Magnet((0.0, 0.06, 0.15), (0.0, 0.02, 0.0), "platform")))

    def remove_magnet(data: Mapping[str, Any]) -> None:
        for index in room_magnet + collar_magnets:  # far away is as good as gone
            physics.move_magnet(index, (1e4, 0.0, 0.0))

    def reclamp(data: Mapping[str, Any]) -> None:
        roll = float(data.get("roll_deg", 0.0))
        physics.set_mounting(Mounting(roll_deg=roll))

    return AutoOperator({"move_magnet": move_magnet, "fix_magnet": fix_magnet,
                         "remove_magnet": remove_magnet, "reclamp": reclamp})


def table_at_rest(bench: BenchHandles, timeout_s: float = 10.0, poll_s: float = 0.02
                  ) -> bool:
    """Read back from the simulator itself: both axes standing still within ``timeout_s``
    (waiting on the bench's clock, so that a lock-step simulation moves on meanwhile, and
    the device watchdog may be what stops it after a lost link)."""
    deadline = bench.clock.now() + timeout_s
    while bench.clock.now() < deadline:
        snap = bench.sim.motion.snapshot()
        if not any(ax.moving for ax in (snap.outer, snap.inner)):
            return True
        bench.clock.sleep(poll_s)
    return False
