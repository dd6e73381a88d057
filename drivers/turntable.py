"""What a procedure may ask of a dual-axis turntable, whatever speaks to it.

Procedures and the engine depend on this interface only, so the Modbus driver, a future
vendor driver and a test double are interchangeable.  Angles are degrees, rates deg/s,
accelerations deg/s², times seconds; the outer (azimuth) axis is continuous and reads
[0, 360), the inner (tilt) axis has soft travel limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable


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
