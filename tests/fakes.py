"""In-process fakes of the core's ports (``bench.ports``), for fast engine unit tests.

``FakeTurntable`` is a ``Turntable`` with a simple kinematic model on an injected ``Clock``:
moves run at a constant rate from the command to the target (no ramps), rate mode ramps at
the commanded acceleration, a stop is instant, homing drives to 0° and then reports homed.
Each axis keeps its motion history, so its angles can be evaluated at any past instant
(``angles_at``): that is what the sensor fake samples, so a sample's angles are exact at
its own time whatever order the threads ran in.

``FakeSensorStream`` is a ``SensorStream`` whose samples come from a small physics: a
constant Earth field and gravity (NED) seen by a sensor mounted on the table,
body → NED = Rz(outer)·Ry(inner), read through a known ``B = K(m − b)`` error model with
seeded Gaussian noise.  Samples fall due at ``rate_hz`` after ``start_streaming``; those
due by ``clock.now()`` are produced when the stream is read, stamped with their due time as
host time (and a constant offset as device time), so a run is deterministic on a
``LockstepClock``.

Fault injection on both: ``fail_next(method, exc)`` raises ``exc`` from the next call of a
method, ``fail_at(t_s, exc)`` from the first matching call at or after a clock time
(a wait notices it at its next poll, so it fails mid-step); ``sticky=True`` makes the
device dead from then on (every call raises, ``stop_all`` included).  The turntable also has
a hardware e-stop (``press_estop``) and latched axis faults (``latch_fault``); the sensor
can ``stall`` (samples due in a window are lost) and ``unstall``.

Everything that waits waits on the injected clock: on a ``LockstepClock`` call the fakes
from an actor (the engine's run, a ``clock.thread``, or ``with clock.actor():``).
"""

from __future__ import annotations

import bisect
import contextlib
import math
import threading
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.acquisition.pairing import AngleRecorder
from bench.clock import Clock, LockstepClock
from bench.ports import (
    Axis,
    AxisStatus,
    Direction,
    Sample,
    SensorIdentity,
    TurntableIdentity,
    TurntableStatus,
)
from bench.run.engine import Devices
from drivers.sensor_sub import SensorCommandError
from drivers.turntable_errors import (
    CommandRejected,
    DeviceFault,
    EStopActive,
    LimitError,
    MotionAborted,
    WaitTimeout,
)

G_MS2 = 9.80665
UPTIME0_S = 1000.0  # the fake table's uptime when the clock reads 0
SUB_CLOCK0_S = 500.0  # the fake sub's clock when the run clock reads 0


# --- fault plans -------------------------------------------------------------------------

@dataclass
class _Fault:
    exc: BaseException
    method: str | None  # None: any method but the ones a plan spares
    at_s: float = -math.inf
    skip: int = 0  # matching calls to let through first
    sticky: bool = False


class _FaultPlan:
    """One-shot (or sticky) exceptions for a fake's methods; call ``check`` under its lock."""

    def __init__(self, spared: Sequence[str] = ()) -> None:
        self._faults: list[_Fault] = []
        self.dead: BaseException | None = None
        self.spared = tuple(spared)  # not hit by a fault without a method (background polls)
        self.raised: list[tuple[float, str, BaseException]] = []

    def add(self, fault: _Fault) -> None:
        self._faults.append(fault)

    def check(self, method: str, now: float) -> None:
        if self.dead is not None:
            self.raised.append((now, method, self.dead))
            raise self.dead
        for fault in self._faults:
            if now < fault.at_s:
                continue
            if fault.method is None and method in self.spared:
                continue
            if fault.method is not None and fault.method != method:
                continue
            if fault.skip > 0:
                fault.skip -= 1
                continue
            self._faults.remove(fault)
            if fault.sticky:
                self.dead = fault.exc
            self.raised.append((now, method, fault.exc))
            raise fault.exc

    def next_at(self, now: float) -> float:
        """The earliest time a scheduled fault falls due after ``now`` (inf if none)."""
        return min((f.at_s for f in self._faults if f.at_s > now), default=math.inf)


# --- the turntable -----------------------------------------------------------------------

@dataclass(frozen=True)
class _Motion:
    """One axis from ``t0`` until the next motion: unwrapped degrees, deg/s."""

    t0: float
    p0: float
    mode: str  # off, absolute, relative, rate, homing
    v: float = 0.0  # cruise (moves) or target rate (rate mode)
    v0: float = 0.0  # rate mode: the velocity at t0
    accel: float = math.inf  # rate mode: |dv/dt| of the ramp
    target: float | None = None  # moves: unwrapped target, reached at t1
    t1: float = math.inf

    @property
    def ramp_s(self) -> float:
        return 0.0 if math.isinf(self.accel) else abs(self.v - self.v0) / self.accel

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at ``t`` ≥ t0."""
        dt = max(0.0, t - self.t0)
        if self.target is not None:
            return (self.target, 0.0) if t >= self.t1 else (self.p0 + self.v * dt, self.v)
        if self.mode != "rate":
            return self.p0, 0.0
        ramp = self.ramp_s
        a = math.copysign(self.accel, self.v - self.v0) if ramp > 0 else 0.0
        if dt < ramp:
            return self.p0 + self.v0 * dt + 0.5 * a * dt * dt, self.v0 + a * dt
        return self.p0 + self.v0 * ramp + 0.5 * a * ramp * ramp + self.v * (dt - ramp), self.v


class _AxisModel:
    def __init__(self, axis: Axis, position_deg: float, rate_deg_s: float,
                 max_rate_deg_s: float, accel_deg_s2: float,
                 soft: tuple[float, float] | None) -> None:
        self.axis = axis
        self.history: list[_Motion] = [_Motion(-math.inf, position_deg, "off")]
        self.starts: list[float] = [-math.inf]
        self.rate_deg_s, self.max_rate_deg_s = rate_deg_s, max_rate_deg_s
        self.accel_deg_s2 = accel_deg_s2
        self.soft = soft
        self.enabled = False
        self.homed_at: float | None = None
        self.fault_code = 0
        self.cmd_seq = 0

    def motion(self, t: float) -> _Motion:
        return self.history[bisect.bisect_right(self.starts, t) - 1]

    def at(self, t: float) -> tuple[float, float]:
        return self.motion(t).at(t)

    def push(self, motion: _Motion) -> None:
        if motion.t0 < self.starts[-1]:
            raise AssertionError("an axis's motions must be pushed in time order")
        self.history.append(motion)
        self.starts.append(motion.t0)
        self.cmd_seq = (self.cmd_seq + 1) & 0xFFFF

    def halt(self, t: float) -> None:
        pos, vel = self.at(t)
        current = self.motion(t)
        if vel != 0.0 or (current.target is not None and t < current.t1) or \
                current.mode == "rate":
            self.push(_Motion(t, pos, "off"))


class FakeTurntable:
    """A ``Turntable`` on ``clock`` (see the module docstring).

    ``calls`` lists ``(clock time, method)`` of every call but the encoder polls
    (``read_positions``, counted in ``polls``); ``fault_plan.raised`` what was injected.
    """

    def __init__(self, clock: Clock, *, outer_deg: float = 37.0, inner_deg: float = 3.0,
                 outer_rate_deg_s: float = 60.0, inner_rate_deg_s: float = 30.0,
                 home_rate_deg_s: float = 60.0, inner_limits_deg: tuple[float, float] = (
                     -100.0, 100.0), poll_s: float = 0.02,
                 endpoint: str = "fake://turntable") -> None:
        self.clock = clock
        self.poll_s = poll_s
        self.home_rate_deg_s = home_rate_deg_s
        self.endpoint = endpoint
        self._axes = {
            Axis.OUTER: _AxisModel(Axis.OUTER, outer_deg, outer_rate_deg_s, 1500.0, 600.0,
                                   None),
            Axis.INNER: _AxisModel(Axis.INNER, inner_deg, inner_rate_deg_s, 60.0, 120.0,
                                   inner_limits_deg)}
        self._lock = threading.RLock()
        self.fault_plan = _FaultPlan(spared=("read_positions", "identity"))
        self._events: list[tuple[float, str, Any]] = []  # (time, what, arg), applied lazily
        self.estop_open = self.estop_pressed = False
        self.connected = False
        self.closed = False
        self.calls: list[tuple[float, str]] = []
        self.polls = 0

    # --- test hooks ----------------------------------------------------------------------
    def fail_next(self, method: str, exc: BaseException, *, after: int = 0,
                  sticky: bool = False) -> None:
        """Raise ``exc`` from the next call of ``method`` (after ``after`` calls)."""
        with self._lock:
            self.fault_plan.add(_Fault(exc, method, skip=after, sticky=sticky))

    def fail_at(self, t_s: float, exc: BaseException, method: str | None = None, *,
                sticky: bool = False) -> None:
        """Raise ``exc`` from the first call of ``method`` (any but the encoder polls when
        None) at or after clock time ``t_s``; a running wait raises it at its next poll."""
        with self._lock:
            self.fault_plan.add(_Fault(exc, method, at_s=t_s, sticky=sticky))

    def fail_now(self, exc: BaseException, method: str | None = None, *,
                 sticky: bool = False) -> None:
        self.fail_at(self.clock.now(), exc, method, sticky=sticky)

    def press_estop(self, at_s: float | None = None) -> None:
        """The e-stop button at ``at_s`` (now if None): both axes stop and are disabled;
        motion commands and waits raise ``EStopActive`` until released and reset."""
        self._schedule(at_s, "estop", None)

    def release_estop(self) -> None:
        with self._lock:
            self.estop_pressed = False

    def latch_fault(self, axis: Axis, code: int = 2, at_s: float | None = None) -> None:
        """An axis fault (a following error) at ``at_s``: the table stops, the axis is
        disabled, waits raise ``DeviceFault`` until ``fault_reset()``."""
        self._schedule(at_s, "fault", (axis, code))

    def _schedule(self, at_s: float | None, what: str, arg: Any) -> None:
        with self._lock:
            t = self.clock.now() if at_s is None else at_s
            self._events.append((t, what, arg))
            self._events.sort(key=lambda e: e[0])

    def angles_at(self, t_s: float) -> tuple[float, float]:
        """(outer unwrapped, inner) in degrees at clock time ``t_s`` ≤ now (the truth)."""
        with self._lock:
            self._apply_events(self.clock.now())
            return self._axes[Axis.OUTER].at(t_s)[0], self._axes[Axis.INNER].at(t_s)[0]

    def at_rest(self) -> bool:
        now = self.clock.now()
        with self._lock:
            self._apply_events(now)
            return all(not self._moving(ax, now) for ax in self._axes.values())

    def called(self, method: str, since_s: float = -math.inf) -> int:
        return sum(1 for t, m in self.calls if m == method and t >= since_s)

    # --- internals -----------------------------------------------------------------------
    def _enter(self, method: str, record: bool = True) -> float:
        """Record a call, apply what fell due, raise an injected fault (lock held)."""
        now = self.clock.now()
        if record:
            self.calls.append((now, method))
        self._apply_events(now)
        self.fault_plan.check(method, now)
        return now

    def _apply_events(self, now: float) -> None:
        while self._events and self._events[0][0] <= now:
            t, what, arg = self._events.pop(0)
            for ax in self._axes.values():
                ax.halt(t)
            if what == "estop":
                self.estop_open = self.estop_pressed = True
                for ax in self._axes.values():
                    ax.enabled = False
            elif what == "fault":
                axis, code = arg
                self._axes[axis].fault_code = code
                self._axes[axis].enabled = False

    def _moving(self, ax: _AxisModel, t: float) -> bool:
        m = ax.motion(t)
        return m.at(t)[1] != 0.0 or (m.target is not None and t < m.t1)

    def _axis_status(self, ax: _AxisModel, t: float) -> AxisStatus:
        m = ax.motion(t)
        pos, vel = m.at(t)
        moving = self._moving(ax, t)
        arrived = m.target is not None and t >= m.t1
        shown = pos % 360.0 if ax.axis is Axis.OUTER else pos
        return AxisStatus(
            axis=ax.axis, position_deg=shown, rate_deg_s=vel, enabled=ax.enabled,
            moving=moving, in_position=arrived and m.mode in ("absolute", "relative"),
            at_rate=m.mode == "rate" and t >= m.t0 + m.ramp_s,
            homed=ax.homed_at is not None and t >= ax.homed_at,
            homing=m.mode == "homing" and not arrived, at_limit=False, at_min_limit=False,
            at_max_limit=False, faulted=ax.fault_code != 0, fault_code=ax.fault_code,
            rejected=False, reject_reason=0, active_mode=m.mode, cmd_seq=ax.cmd_seq,
            cmd_ack=ax.cmd_seq, rate_limit_deg_s=ax.max_rate_deg_s,
            accel_limit_deg_s2=ax.accel_deg_s2, following_error_deg=0.0,
            soft_min_deg=None if ax.soft is None else ax.soft[0],
            soft_max_deg=None if ax.soft is None else ax.soft[1])

    def _snapshot(self, t: float) -> TurntableStatus:
        outer = self._axis_status(self._axes[Axis.OUTER], t)
        inner = self._axis_status(self._axes[Axis.INNER], t)
        faulted = [a for a in (outer, inner) if a.faulted]
        return TurntableStatus(
            ready=not self.estop_open and not faulted, all_enabled=outer.enabled and inner.enabled,
            fault=bool(faulted), estop_open=self.estop_open, estop_pressed=self.estop_pressed,
            interlock_open=False, remote=True, watchdog_tripped=False,
            all_homed=outer.homed and inner.homed, moving=outer.moving or inner.moving,
            fault_code=faulted[0].fault_code if faulted else 0,
            fault_axis=faulted[0].axis if faulted else None, heartbeat=int(t * 100) & 0xFFFF,
            uptime_s=UPTIME0_S + t, watchdog_ms=1000, outer=outer, inner=inner)

    def _check_safe(self) -> None:
        if self.estop_open:
            raise EStopActive(self.estop_pressed)
        for ax in self._axes.values():
            if ax.fault_code:
                raise DeviceFault(ax.fault_code, ax.axis, "following error (fake)")

    def _ready_to_move(self, ax: _AxisModel, command: str) -> None:
        self._check_safe()
        if not ax.enabled:
            raise CommandRejected(ax.axis, command, 3, "axis not enabled")

    def _rate(self, ax: _AxisModel, rate_deg_s: float | None) -> float:
        rate = ax.rate_deg_s if rate_deg_s is None else float(rate_deg_s)
        if not 0.0 < rate <= ax.max_rate_deg_s:
            raise LimitError(ax.axis, "rate", rate_deg_s, f"(0, {ax.max_rate_deg_s:g}] deg/s")
        return rate

    def _move(self, ax: _AxisModel, now: float, delta: float, rate: float, mode: str) -> None:
        pos = ax.at(now)[0]
        target = pos + delta
        if ax.soft is not None and not ax.soft[0] <= target <= ax.soft[1]:
            raise LimitError(ax.axis, "target", target, f"[{ax.soft[0]:g}, {ax.soft[1]:g}]")
        duration = abs(delta) / rate
        ax.push(_Motion(now, pos, mode, v=math.copysign(rate, delta) if delta else 0.0,
                        target=target, t1=now + duration))

    def _axes_of(self, axis: Axis | None) -> list[_AxisModel]:
        return list(self._axes.values()) if axis is None else [self._axes[axis]]

    # --- the Turntable protocol ----------------------------------------------------------
    def connect(self) -> None:
        with self._lock:
            self._enter("connect")
            self.connected = True

    def identity(self) -> TurntableIdentity:
        with self._lock:
            self._enter("identity")
            return TurntableIdentity(self.endpoint, "fake-map", 1)

    def close(self) -> None:
        with self._lock:
            now = self._enter("close")
            for ax in self._axes.values():
                ax.halt(now)
            self.closed = True

    def status(self) -> TurntableStatus:
        with self._lock:
            return self._snapshot(self._enter("status"))

    def read_positions(self) -> tuple[float, float, float | None]:
        with self._lock:
            now = self._enter("read_positions", record=False)
            self.polls += 1
            outer, inner = self._axes[Axis.OUTER].at(now)[0], self._axes[Axis.INNER].at(now)[0]
            return outer % 360.0, inner, UPTIME0_S + now

    def enable(self, axis: Axis | None = None) -> None:
        with self._lock:
            self._enter("enable")
            self._check_safe()
            for ax in self._axes_of(axis):
                ax.enabled = True

    def disable(self, axis: Axis | None = None) -> None:
        with self._lock:
            now = self._enter("disable")
            for ax in self._axes_of(axis):
                ax.halt(now)
                ax.enabled = False

    def home(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        with self._lock:
            now = self._enter("home")
            for ax in self._axes_of(axis):
                self._ready_to_move(ax, "home")
                pos = ax.at(now)[0]
                delta = -(((pos + 180.0) % 360.0) - 180.0) if ax.axis is Axis.OUTER else -pos
                self._move(ax, now, delta, self.home_rate_deg_s, "homing")
                ax.homed_at = now + abs(delta) / self.home_rate_deg_s
        return self.wait_homed(axis, timeout_s)

    def move_to(self, axis: Axis, angle_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None,
                direction: Direction = Direction.SHORTEST) -> None:
        with self._lock:
            now = self._enter("move_to")
            ax = self._axes[axis]
            self._ready_to_move(ax, "move_to")
            rate = self._rate(ax, rate_deg_s)
            pos = ax.at(now)[0]
            if axis is Axis.INNER:
                if direction is not Direction.SHORTEST:
                    raise LimitError(axis, "direction", direction.value, "shortest")
                delta = float(angle_deg) - pos
            else:
                delta = (float(angle_deg) - pos) % 360.0
                backwards = delta > 180.0 if direction is Direction.SHORTEST else (
                    direction is Direction.NEGATIVE and delta > 0.0)
                if backwards:
                    delta -= 360.0
            self._move(ax, now, delta, rate, "absolute")

    def move_by(self, axis: Axis, delta_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None) -> None:
        with self._lock:
            now = self._enter("move_by")
            ax = self._axes[axis]
            self._ready_to_move(ax, "move_by")
            self._move(ax, now, float(delta_deg), self._rate(ax, rate_deg_s), "relative")

    def rotate(self, axis: Axis, rate_deg_s: float, accel_deg_s2: float | None = None) -> None:
        with self._lock:
            now = self._enter("rotate")
            ax = self._axes[axis]
            self._ready_to_move(ax, "rotate")
            if axis is not Axis.OUTER:
                raise LimitError(axis, "rate mode", rate_deg_s, "the outer axis only")
            if abs(rate_deg_s) > ax.max_rate_deg_s:
                raise LimitError(axis, "rate", rate_deg_s, f"±{ax.max_rate_deg_s:g} deg/s")
            accel = ax.accel_deg_s2 if accel_deg_s2 is None else float(accel_deg_s2)
            pos, vel = ax.at(now)
            ax.push(_Motion(now, pos, "rate", v=float(rate_deg_s), v0=vel, accel=accel))

    def stop(self, axis: Axis) -> None:
        with self._lock:
            self._axes[axis].halt(self._enter("stop"))

    def stop_all(self) -> None:
        with self._lock:
            now = self._enter("stop_all")
            for ax in self._axes.values():
                ax.halt(now)

    def wait_in_position(self, axis: Axis, timeout_s: float) -> TurntableStatus:
        return self._wait("wait_in_position", f"{axis.value} in position", [axis],
                          lambda a: a.in_position, ("absolute", "relative"), timeout_s)

    def wait_at_rate(self, axis: Axis, timeout_s: float) -> TurntableStatus:
        return self._wait("wait_at_rate", f"{axis.value} at rate", [axis], lambda a: a.at_rate,
                          ("rate",), timeout_s)

    def wait_homed(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        axes = [Axis.OUTER, Axis.INNER] if axis is None else [axis]
        return self._wait("wait_homed", "homed", axes,
                          lambda a: a.homed and not a.homing and not a.moving, ("homing",),
                          timeout_s)

    def wait_stopped(self, axis: Axis | None = None,
                     timeout_s: float = 30.0) -> TurntableStatus:
        axes = [Axis.OUTER, Axis.INNER] if axis is None else [axis]
        return self._wait("wait_stopped", "at rest", axes, lambda a: not a.moving, (),
                          timeout_s, guard=False)

    def _wait(self, method: str, what: str, axes: Sequence[Axis],
              done: Callable[[AxisStatus], bool], modes: Sequence[str], timeout_s: float,
              guard: bool = True) -> TurntableStatus:
        """Poll every ``poll_s`` like a driver; stop all motion if the wait fails."""
        with self._lock:
            start = self._enter(method)
        deadline = start + timeout_s
        try:
            while True:
                with self._lock:
                    now = self.clock.now()
                    self._apply_events(now)
                    self.fault_plan.check(method, now)
                    st = self._snapshot(now)
                    if guard:
                        self._check_safe()
                    if all(done(st.axis(a)) for a in axes):
                        return st
                    for a in axes:
                        s = st.axis(a)
                        if modes and not s.moving and s.active_mode not in modes:
                            raise MotionAborted(a, what, f"the axis is in mode {s.active_mode}"
                                                " (stopped?)")
                if now >= deadline:
                    raise WaitTimeout(what, timeout_s, f"{st.outer}; {st.inner}")
                self.clock.sleep(min(self.poll_s, deadline - now))
        except BaseException:
            with self._lock:
                if self.fault_plan.dead is None:  # a dead link cannot stop it
                    for ax in self._axes.values():
                        ax.halt(self.clock.now())
            raise

    def fault_reset(self) -> None:
        with self._lock:
            self._enter("fault_reset")
            for ax in self._axes.values():
                ax.fault_code = 0

    def estop_reset(self) -> None:
        with self._lock:
            self._enter("estop_reset")
            if self.estop_pressed:
                raise EStopActive(True)
            self.estop_open = False


# --- the sensor sub ----------------------------------------------------------------------

def _rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def earth_field_ned(total_uT: float, dip_deg: float, declination_deg: float = 0.0
                    ) -> np.ndarray:
    i, d = math.radians(dip_deg), math.radians(declination_deg)
    h = total_uT * math.cos(i)
    return np.array([h * math.cos(d), h * math.sin(d), total_uT * math.sin(i)])


TRUE_K = np.array([[1.02, 0.01, -0.005], [0.01, 0.97, 0.008], [-0.005, 0.008, 1.01]])
TRUE_B = np.array([12.0, -18.0, 5.0])


class FakeSensorStream:
    """A ``SensorStream`` on ``clock`` sampling the table ``turntable`` (see the module
    docstring); without a table it stands still at outer 0°, inner 0°."""

    RATES = (1, 5, 10, 20, 50, 100)

    def __init__(self, clock: Clock, turntable: FakeTurntable | None = None, *,
                 field_uT: float = 50.0, dip_deg: float = 55.0, declination_deg: float = 0.0,
                 K: np.ndarray = TRUE_K, b: np.ndarray = TRUE_B, mag_noise_uT: float = 0.05,
                 accel_noise_ms2: float = 0.002, temp_c: float = 25.0, rate_hz: int = 20,
                 seed: int = 0, serial: str = "FAKE-0001", model: str = "fake-sub",
                 firmware: str = "1.0.0") -> None:
        self.clock, self.turntable = clock, turntable
        self.K, self.b = np.asarray(K, float), np.asarray(b, float)
        self._L = np.linalg.inv(self.K)
        self.field_ned = earth_field_ned(field_uT, dip_deg, declination_deg)
        self.mag_noise_uT, self.accel_noise_ms2 = mag_noise_uT, accel_noise_ms2
        self.temp_c = temp_c
        self.rate_hz = rate_hz
        self.ident = SensorIdentity(model, serial, firmware, 1)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.fault_plan = _FaultPlan()
        self.streaming = False
        self._t_start = 0.0
        self._k = 0  # samples due so far in this stream (the next is k + 1)
        self._seq = 0
        self._queue: deque[Sample] = deque()
        self._stalls: list[tuple[float, float]] = []
        self._delays: list[tuple[float, float]] = []
        self._held: list[Sample] = []
        self.stats = {"frames_good": 0, "samples": 0, "frames_lost": 0, "gaps": 0,
                      "starts": 0, "stops": 0}
        self.calls: list[tuple[float, str]] = []
        self.closed = False

    # --- test hooks ----------------------------------------------------------------------
    def fail_next(self, method: str, exc: BaseException, *, after: int = 0,
                  sticky: bool = False) -> None:
        with self._lock:
            self.fault_plan.add(_Fault(exc, method, skip=after, sticky=sticky))

    def fail_at(self, t_s: float, exc: BaseException, method: str | None = "get_samples", *,
                sticky: bool = False) -> None:
        with self._lock:
            self.fault_plan.add(_Fault(exc, method, at_s=t_s, sticky=sticky))

    def stall(self, from_s: float | None = None, until_s: float = math.inf) -> None:
        """Samples due in [from_s (now if None), until_s) never arrive (counted lost)."""
        with self._lock:
            start = self.clock.now() if from_s is None else from_s
            self._stalls.append((start, until_s))

    def delay(self, from_s: float, until_s: float) -> None:
        """Samples due in [from_s, until_s) wait in a buffer and arrive together at
        ``until_s`` (stamped with that arrival as host time), as over a busy link."""
        with self._lock:
            self._delays.append((from_s, until_s))

    def unstall(self) -> None:
        """End every stall now (samples due from now on arrive)."""
        with self._lock:
            now = self.clock.now()
            self._stalls = [(a, min(b, now)) for a, b in self._stalls]

    def truth(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(g, B) in sensor axes (noise-free, true field) and the table angles at ``t_s``."""
        outer, inner = self.turntable.angles_at(t_s) if self.turntable else (0.0, 0.0)
        C = _rot_z(outer) @ _rot_y(inner)  # body → NED
        return C.T @ np.array([0.0, 0.0, G_MS2]), C.T @ self.field_ned, outer, inner

    # --- internals -----------------------------------------------------------------------
    def _enter(self, method: str) -> float:
        now = self.clock.now()
        self.calls.append((now, method))
        self.fault_plan.check(method, now)
        return now

    def _stalled(self, t: float) -> bool:
        return any(a <= t < b for a, b in self._stalls)

    def _due(self, k: int) -> float:
        return self._t_start + k / self.rate_hz

    def _produce(self, now: float) -> None:
        """Queue every sample due by ``now`` (lock held)."""
        arrived = [s for s in self._held if s.host_time_s <= now + 1e-9]
        self._held = [s for s in self._held if s.host_time_s > now + 1e-9]
        self._queue.extend(arrived)
        lost = 0
        while self.streaming and self._due(self._k + 1) <= now + 1e-9:
            self._k += 1
            t = self._due(self._k)
            self._seq += 1
            if self._stalled(t):
                lost += 1
                continue
            if lost:
                self.stats["gaps"] += 1
                self.stats["frames_lost"] += lost
                lost = 0
            held = next((b for a, b in self._delays if a <= t < b), None)
            if held is None:
                self._queue.append(self._sample(t))
            else:
                self._held.append(self._sample(t)._replace(host_time_s=held))
        if lost:
            self.stats["gaps"] += 1
            self.stats["frames_lost"] += lost

    def _sample(self, t: float) -> Sample:
        g, B, _, _ = self.truth(t)
        noise = self._rng.standard_normal(6)
        m = self._L @ B + self.b + noise[:3] * self.mag_noise_uT
        g = g + noise[3:] * self.accel_noise_ms2
        self.stats["frames_good"] += 1
        self.stats["samples"] += 1
        return Sample(t, SUB_CLOCK0_S + t, self._seq, (float(g[0]), float(g[1]), float(g[2])),
                      (float(m[0]), float(m[1]), float(m[2])), self.temp_c, 0)

    # --- the SensorStream protocol -------------------------------------------------------
    def identify(self) -> SensorIdentity:
        with self._lock:
            self._enter("identify")
            return self.ident

    def set_rate(self, rate_hz: int) -> Any:
        with self._lock:
            now = self._enter("set_rate")
            if rate_hz not in self.RATES:
                raise SensorCommandError(f"the fake sub refused SET_RATE {rate_hz} Hz", 3, 3)
            self._produce(now)
            if self.streaming:  # the grid restarts at the new rate
                self._t_start, self._k = now, 0
            self.rate_hz = rate_hz
            return {"rate_hz": rate_hz}

    def start_streaming(self) -> Any:
        with self._lock:
            now = self._enter("start_streaming")
            if not self.streaming:
                self.streaming = True
                self._t_start, self._k = now, 0
                self.stats["starts"] += 1
            return {"streaming": True}

    def stop_streaming(self) -> Any:
        with self._lock:
            now = self._enter("stop_streaming")
            self._produce(now)
            if self.streaming:
                self.stats["stops"] += 1
            self.streaming = False
            return {"streaming": False}

    def get_samples(self, max_n: int | None = None, timeout_s: float = 0.0) -> list[Sample]:
        with self._lock:
            now = self._enter("get_samples")
        deadline = now + timeout_s
        while True:
            with self._lock:
                now = self.clock.now()
                self._produce(now)
                if self._queue or now >= deadline:
                    n = len(self._queue) if max_n is None else min(max_n, len(self._queue))
                    return [self._queue.popleft() for _ in range(n)]
                wake = self._due(self._k + 1) if self.streaming else deadline
            self.clock.sleep(max(min(wake, deadline) - now, 0.0) or 1e-3)

    def link_stats(self) -> Mapping[str, int]:
        with self._lock:
            self._enter("link_stats")
            return dict(self.stats)

    def take_link_events(self) -> list[Mapping[str, Any]]:
        return []  # the fake's link has no resets or jumps

    def close(self) -> None:
        with self._lock:
            self._enter("close")
            self.streaming = False
            self.closed = True


# --- the bench -----------------------------------------------------------------------------

def make_devices(turntable: FakeTurntable, sensor: FakeSensorStream, clock: Clock,
                 rate_hz: int) -> Devices:
    """The engine's ``Devices`` over the fakes (the encoder recorder polls the fake table)."""
    return Devices(turntable, sensor, AngleRecorder(turntable.read_positions, clock=clock),
                   clock, rate_hz)


@dataclass
class FakeBench:
    clock: Clock
    turntable: FakeTurntable
    sensor: FakeSensorStream
    devices: Devices

    def stop_threads(self) -> None:
        """Stop the encoder recorder if a run left it polling (a clean-up for tests)."""
        self.devices.recorder.stop()


def fake_bench(clock: Clock | None = None, *, rate_hz: int = 20, seed: int = 0,
               serial: str = "FAKE-0001", turntable: Mapping[str, Any] | None = None,
               **sensor: Any) -> FakeBench:
    """A fake table and sensor on one clock (a fresh ``LockstepClock`` unless given)."""
    clock = clock or LockstepClock()
    table = FakeTurntable(clock, **dict(turntable or {}))
    stream = FakeSensorStream(clock, table, rate_hz=rate_hz, seed=seed, serial=serial, **sensor)
    return FakeBench(clock, table, stream, make_devices(table, stream, clock, rate_hz))


@contextlib.contextmanager
def acting(clock: Clock) -> Iterator[None]:
    """Call the fakes' waits from the test's own thread (an actor of a lock-step clock)."""
    with clock.actor():
        yield
