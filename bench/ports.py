"""The core's ports: what the engine, the acquisition and the procedures may ask of the
devices, whatever speaks to them, and the one error type every device raises.

Drivers (``drivers/``) implement these; the app layer wires a driver, a simulated device or
an in-process fake to them.  Nothing here knows Modbus, serial lines or the simulator.
Angles are degrees, rates deg/s, accelerations deg/s², times seconds; the outer (azimuth)
axis is continuous and reads [0, 360), the inner (tilt) axis has soft travel limits.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

# --- errors ----------------------------------------------------------------------------

LINK, SAFETY, FAULT, TIMEOUT, REJECTED = "link", "safety", "fault", "timeout", "rejected"
ERROR_KINDS = (LINK, SAFETY, FAULT, TIMEOUT, REJECTED)


class DeviceError(Exception):
    """Base of every device error.  ``kind`` says what happened (the engine decides by it):

    - ``link``: the device stopped answering (cable, adapter, a frozen device): the run fails
      as a lost link;
    - ``safety``: the hardware safety chain acted (e-stop, interlock, local control): the run
      is aborted;
    - ``fault``: the device reports a fault (an axis fault, a tripped watchdog);
    - ``timeout``: an awaited state or sample did not come in time;
    - ``rejected``: the device (or the driver, before sending) refused a request.

    ``recoverable``: clearing the cause and repeating the step can succeed, so the engine
    offers the operator a retry.
    """

    kind: ClassVar[str] = FAULT
    recoverable: ClassVar[bool] = False


class StreamTimeout(DeviceError, TimeoutError):
    """The sensor stream did not deliver the samples awaited in time."""

    kind = TIMEOUT
    recoverable = True


class Axis(Enum):
    OUTER = "outer"  # azimuth, continuous
    INNER = "inner"  # tilt, soft travel limits


class Direction(Enum):
    """How the outer axis reaches an absolute target (the inner axis has one way only)."""

    SHORTEST = "shortest"  # exactly 180° goes positive
    POSITIVE = "positive"
    NEGATIVE = "negative"


@dataclass(frozen=True)
class AxisStatus:
    """One axis as the device reported it in one consistent snapshot."""

    axis: Axis
    position_deg: float
    rate_deg_s: float
    enabled: bool
    moving: bool
    in_position: bool
    at_rate: bool
    homed: bool
    homing: bool
    at_limit: bool
    at_min_limit: bool
    at_max_limit: bool
    faulted: bool
    fault_code: int
    rejected: bool
    reject_reason: int
    active_mode: str  # "off", "absolute", "relative", "rate", "homing" (or "mode N")
    cmd_seq: int
    cmd_ack: int
    rate_limit_deg_s: float
    accel_limit_deg_s2: float
    following_error_deg: float | None  # None: the map has no such register
    soft_min_deg: float | None  # inner axis only
    soft_max_deg: float | None


@dataclass(frozen=True)
class TurntableStatus:
    """The whole table at one instant: system bits and both axes."""

    ready: bool
    all_enabled: bool
    fault: bool
    estop_open: bool
    estop_pressed: bool
    interlock_open: bool
    remote: bool
    watchdog_tripped: bool
    all_homed: bool
    moving: bool
    fault_code: int
    fault_axis: Axis | None
    heartbeat: int | None  # None: the map has no heartbeat register
    uptime_s: float | None  # device time since power-up; None if the map has none
    watchdog_ms: int
    outer: AxisStatus
    inner: AxisStatus

    def axis(self, axis: Axis) -> AxisStatus:
        return self.outer if axis is Axis.OUTER else self.inner


@runtime_checkable
class Turntable(Protocol):
    """A dual-axis turntable.  Every method raises a ``TurntableError`` subclass on failure.

    Motion commands return once the device has accepted them; the ``wait_*`` methods block
    until the state is reached and stop all motion if anything goes wrong while waiting
    (an exception, a timeout, Ctrl-C).  ``axis=None`` means both axes.
    """

    def connect(self) -> None: ...

    def identity(self) -> TurntableIdentity:
        """Where the table is and which register map speaks to it (for the run record)."""
        ...

    def close(self) -> None:
        """Stop all motion, then release the link."""
        ...

    def status(self) -> TurntableStatus: ...

    def read_positions(self) -> tuple[float, float, float | None]:
        """(outer_deg, inner_deg, device_time_s or None) from one snapshot."""
        ...

    def enable(self, axis: Axis | None = None) -> None: ...

    def disable(self, axis: Axis | None = None) -> None: ...

    def home(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        """Home and wait until homed."""
        ...

    def move_to(self, axis: Axis, angle_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None,
                direction: Direction = Direction.SHORTEST) -> None: ...

    def move_by(self, axis: Axis, delta_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None) -> None: ...

    def rotate(self, axis: Axis, rate_deg_s: float,
               accel_deg_s2: float | None = None) -> None: ...

    def stop(self, axis: Axis) -> None: ...

    def stop_all(self) -> None: ...

    def wait_in_position(self, axis: Axis, timeout_s: float) -> TurntableStatus: ...

    def wait_at_rate(self, axis: Axis, timeout_s: float) -> TurntableStatus: ...

    def wait_homed(self, axis: Axis | None = None,
                   timeout_s: float = 120.0) -> TurntableStatus: ...

    def wait_stopped(self, axis: Axis | None = None,
                     timeout_s: float = 30.0) -> TurntableStatus: ...

    def fault_reset(self) -> None: ...

    def estop_reset(self) -> None: ...


# --- the sensor sub --------------------------------------------------------------------

class Sample(NamedTuple):
    """One sensor sample, from its arrival to the store (g in m/s², m in µT, sensor axes).

    The driver fills the first seven fields; the acquisition adds the table angles at the
    sample's time, the bound on that pairing's time error and the recording segment.
    """

    host_time_s: float  # the host clock when the frame that carried it arrived
    device_time_s: float  # the sub's own sample time
    seq: int | None
    g_ms2: tuple[float, float, float]
    m_uT: tuple[float, float, float]
    temp_c: float | None = None
    status: int = 0
    outer_deg: float | None = None
    inner_deg: float | None = None
    pair_bound_s: float | None = None  # bound on the sample's time error on the table clock
    segment: str | None = None


@dataclass(frozen=True)
class SensorIdentity:
    model: str
    serial: str
    firmware: str
    protocol: int


@dataclass(frozen=True)
class TurntableIdentity:
    endpoint: str
    register_map: str
    map_version: int


@runtime_checkable
class SensorStream(Protocol):
    """A sensor that streams samples.  Every method raises a ``DeviceError`` on failure."""

    def identify(self) -> SensorIdentity: ...

    def set_rate(self, rate_hz: int) -> Any: ...

    def start_streaming(self) -> Any: ...

    def stop_streaming(self) -> Any:
        """Stop; when it returns every sample of the stream has been queued or counted lost."""
        ...

    def get_samples(self, max_n: int | None = None, timeout_s: float = 0.0) -> Sequence[Sample]:
        """Queued samples (waiting up to ``timeout_s`` for the first); [] if none came."""
        ...

    def link_stats(self) -> Mapping[str, int]:
        """The link's counters (frames good, lost, rejected ...), for the run record."""
        ...

    def take_link_events(self) -> Sequence[Mapping[str, Any]]:
        """The link's events since the last call, oldest first (a device reset, a stream
        jump), for the run record while it goes on: each a mapping with ``event`` (its
        kind), ``message`` and the numbers involved.  The default: a link that has none
        (a class that subclasses the protocol inherits it; others define it)."""
        return []

    def close(self) -> None: ...


# --- the calibration inside the sub (protocol version 2) --------------------------------

@dataclass(frozen=True)
class ToolBlock:
    """The calibration block a sub holds in its own memory, as it reports it."""

    state: str  # "valid", "none" (never committed), "invalid" (its CRC fails), "unsupported"
    run_uid: str = ""  # the calibration run it came from
    certificate: str = ""
    crc32: int = 0
    K: tuple[float, ...] = ()  # 9 values, row-major, as the sub applies them
    b: tuple[float, ...] = ()  # µT
    binary32: bool = False  # the sub stores the values as binary32
    thermal: bool = False
    problem: str = ""  # why it is not valid, in words


class ToolMemory(Protocol):
    """A sub's calibration memory and corrected output.  Raises ``DeviceError`` on failure."""

    corrected_flag: int  # the ``Sample.status`` bit of a sample that is corrected output

    def active_block(self) -> ToolBlock: ...

    def set_corrected(self, corrected: bool) -> None:
        """Data frames carry the sub's corrected output K(m − b) (True) or raw readings."""
        ...
