"""The dual-axis turntable over Modbus (TCP, RTU over TCP, RTU on a serial line).

Synchronous on purpose: a procedure reads as a script, and the only concurrency is the
keep-alive thread, which shares the link through its lock.  The command procedure is the
device doc's: read the axis block, write MODE … CMD_SEQ with a new sequence number, read
back; the command is confirmed only when ``CMD_ACK`` equals that number, otherwise the
``REJECT_REASON`` is raised as ``CommandRejected``.  Limits are checked before anything is
written.  Every wait checks the device's safety state on each poll and, however it ends
badly (an error, a timeout, Ctrl-C), sends ALL_STOP before re-raising.  Timing numbers are
documented in ``drivers.modbus_link`` (link) and below (watchdog, polling).

Watchdog: ``watchdog_ms`` (device time, default 1000 ms) is written at connect; keep-alives
go every ``keepalive_s`` (0.2 s: five per timeout, the doc asks for at least three) while
anything moves, so a keep-alive that needs its retry still arrives 0.7 s after the one
before.  With the link down the device stops the table within ``watchdog_ms`` of the last
keep-alive that arrived, independently of the host, and the host reports ``LinkLost``
within ``LinkTiming.worst_case_s`` (1.5 s; in a wait, plus one poll) of the loss.  Device
time is the device's own clock: against the simulator at ``SimClock(speed=s)`` use
``watchdog_ms`` × s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

from bench.clock import WALL_CLOCK, Clock, next_multiple, sleep_until
from bench.ports import Axis, AxisStatus, Direction, TurntableIdentity, TurntableStatus
from drivers.modbus_link import DEFAULT_TIMING, Endpoint, LinkTiming, ModbusLink
from drivers.register_map import COMMAND_FIELDS, DEFAULT_MAP_PATH, Field, load_map
from drivers.turntable_errors import (
    CommandRejected,
    EStopActive,
    LimitError,
    MapMismatch,
    MotionAborted,
    TurntableError,
    WaitTimeout,
)
from drivers.turntable_keepalive import KeepAlive
from drivers.turntable_limits import AxisLimits
from drivers.turntable_status import HeartbeatWatch, check_safe, decode_status, describe

log = logging.getLogger(__name__)

Params = Callable[[AxisLimits, AxisStatus], Mapping[str, float | None]]


class ModbusTurntable:
    """``Turntable`` over Modbus.  Use as a context manager: leaving it stops all motion."""

    def __init__(self, endpoint: Endpoint | str, *, map_path: str | Path = DEFAULT_MAP_PATH,
                 timing: LinkTiming = DEFAULT_TIMING, watchdog_ms: int = 1000,
                 keepalive_s: float = 0.2, poll_s: float = 0.02,
                 frozen_after_s: float = 1.0, device_id: int | None = None,
                 clock: Clock = WALL_CLOCK) -> None:
        """``device_id`` overrides the map's; ``frozen_after_s`` 0 turns off that check.
        ``clock`` times the waits, polls and keep-alives (the host's own time unless a
        lock-step simulation shares its clock)."""
        self.clock = clock
        self.map = load_map(map_path)
        lo, hi = self.map.watchdog_range_ms
        if watchdog_ms != 0 and not lo <= watchdog_ms <= hi:
            raise ValueError(f"watchdog_ms must be 0 (off) or {lo}–{hi}, got {watchdog_ms}")
        if watchdog_ms and 3 * keepalive_s > watchdog_ms / 1000.0:
            raise ValueError(f"keepalive_s={keepalive_s} is too slow for watchdog_ms="
                             f"{watchdog_ms}: send at least three keep-alives per timeout")
        ep = Endpoint.parse(endpoint) if isinstance(endpoint, str) else endpoint
        self.timing = timing
        self.watchdog_ms, self.poll_s, self.frozen_after_s = watchdog_ms, poll_s, frozen_after_s
        unit = self.map.device_id if device_id is None else device_id
        self.link = ModbusLink(ep, timing, unit, self.map.names_in)
        self._keepalive = KeepAlive(self._keepalive_tick, self._probe, lambda: self.link.lost,
                                    keepalive_s, name=f"turntable keep-alive {ep}",
                                    clock=clock)
        self._limits: dict[Axis, AxisLimits] = {}
        self._keepalive_count = 0
        self._connected = False

    # --- lifecycle -----------------------------------------------------------------------

    def connect(self) -> None:
        """Open the link, check the map version, read the maxima, configure the watchdog."""
        if self._connected:
            return
        self.link.open()
        try:
            regs = self._snapshot("reading the device at connect")
            version = int(self.map.value(regs, self.map.system["map_version"]))
            if version != self.map.version:
                raise MapMismatch(f"{self.link.endpoint} reports map version {version}, but "
                                  f"{self.map.path.name} is version {self.map.version}")
            st = decode_status(self.map, regs)
            self._limits = {axis: self._read_limits(regs, st, axis) for axis in Axis}
            self._write(self.map.system["watchdog_ms"], self.watchdog_ms,
                        f"configuring the command watchdog ({self.watchdog_ms} ms)")
            sc = self.map.system["sys_control"]
            self.link.set_restore_write(sc.addr, sc.encode(self.map.system_control["all_stop"]),
                                        "stopping all motion: the first act on the returned link")
        except BaseException:
            self.link.close()
            raise
        self._keepalive.start()
        self._connected = True

    def close(self) -> None:
        """Stop all motion (best effort), stop the keep-alive thread, release the link."""
        if not self._connected:
            return
        self._connected = False
        self._keepalive.stop(self.timing.worst_case_s + 1.0)
        try:
            self._all_stop("closing the driver")
        except TurntableError as exc:
            log.warning("close: could not stop the table: %s", exc)
        finally:
            self.link.close()

    def __enter__(self) -> ModbusTurntable:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def identity(self) -> TurntableIdentity:
        return TurntableIdentity(str(self.link.endpoint), self.map.path.name, self.map.version)

    @property
    def limits(self) -> Mapping[Axis, AxisLimits]:
        """Device maxima read at connect (soft limits as of connect)."""
        return dict(self._limits)

    @property
    def keepalive_active(self) -> bool:
        return self._keepalive.active

    # --- reading -------------------------------------------------------------------------

    def status(self) -> TurntableStatus:
        return decode_status(self.map, self._snapshot("reading the status"))

    def read_positions(self) -> tuple[float, float, float | None]:
        st = self.status()
        return st.outer.position_deg, st.inner.position_deg, st.uptime_s

    # --- commands ------------------------------------------------------------------------

    def enable(self, axis: Axis | None = None) -> None:
        for ax in self._axes(axis):
            self._write(self.map.axes[ax]["control"], self.map.axis_control["enable"],
                        f"enabling the {ax.value} axis")
            a = self.status().axis(ax)
            if not a.enabled:
                text = (self.map.reject_reason(a.reject_reason) if a.reject_reason
                        else "the axis did not report ENABLED")
                raise CommandRejected(ax, "enable", a.reject_reason, text)

    def disable(self, axis: Axis | None = None) -> None:
        for ax in self._axes(axis):
            self._write(self.map.axes[ax]["control"], self.map.axis_control["disable"],
                        f"disabling the {ax.value} axis")

    def stop(self, axis: Axis) -> None:
        self._write(self.map.axes[axis]["control"], self.map.axis_control["stop"],
                    f"stopping the {axis.value} axis")

    def stop_all(self) -> None:
        self._all_stop("stopping all motion")

    def fault_reset(self) -> None:
        self._write(self.map.system["sys_control"], self.map.system_control["fault_reset"],
                    "resetting faults and the watchdog trip")

    def estop_reset(self) -> None:
        """Clear the e-stop latch; ``EStopActive`` if the button is still pressed."""
        self._write(self.map.system["sys_control"], self.map.system_control["estop_reset"],
                    "resetting the e-stop latch")
        st = self.status()
        if st.estop_open:
            raise EStopActive(st.estop_pressed)

    def home(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        """Home (both axes at once for ``None``) and wait until homed at position 0."""
        for ax in self._axes(axis):
            self._command(ax, "homing", "home", lambda lim, a: {})
        return self.wait_homed(axis, timeout_s)

    def move_to(self, axis: Axis, angle_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None,
                direction: Direction = Direction.SHORTEST) -> None:
        """Absolute move (outer targets wrap to [0, 360)); ``None`` keeps the device's limit."""
        lim = self._limits_of(axis)
        rate = None if rate_deg_s is None else lim.cruise_rate(rate_deg_s)
        accel = None if accel_deg_s2 is None else lim.accel(accel_deg_s2)
        if not self.map.axes[axis].continuous and direction is not Direction.SHORTEST:
            raise LimitError(axis, "direction", direction.value, "shortest (travel axis)")
        self._command(axis, "absolute", "move_to", lambda lim, a: {
            "target_pos": lim.target(angle_deg), "rate_limit": rate, "accel_limit": accel,
            "direction": self.map.directions[direction.value]})

    def move_by(self, axis: Axis, delta_deg: float, rate_deg_s: float | None = None,
                accel_deg_s2: float | None = None) -> None:
        """Relative move from the commanded position (several turns on the outer axis)."""
        lim = self._limits_of(axis)
        lim.relative(delta_deg, None)
        rate = None if rate_deg_s is None else lim.cruise_rate(rate_deg_s)
        accel = None if accel_deg_s2 is None else lim.accel(accel_deg_s2)

        def params(lim: AxisLimits, a: AxisStatus) -> Mapping[str, float | None]:
            here = a.position_deg + (a.following_error_deg or 0.0) if a.homed else None
            return {"rel_dist": lim.relative(delta_deg, here), "rate_limit": rate,
                    "accel_limit": accel}
        self._command(axis, "relative", "move_by", params)

    def rotate(self, axis: Axis, rate_deg_s: float, accel_deg_s2: float | None = None) -> None:
        """Rate mode; raises ``RATE_LIMIT`` to |rate| if it is lower (the rate's ceiling)."""
        lim = self._limits_of(axis)
        rate = lim.signed_rate(rate_deg_s)
        accel = None if accel_deg_s2 is None else lim.accel(accel_deg_s2)
        self._command(axis, "rate", "rotate", lambda lim, a: {
            "target_rate": rate, "accel_limit": accel,
            "rate_limit": max(a.rate_limit_deg_s, abs(rate)) if rate else None})

    # --- waits ---------------------------------------------------------------------------

    def wait_in_position(self, axis: Axis, timeout_s: float = 120.0) -> TurntableStatus:
        return self._wait(f"{axis.value} in position", [axis], lambda a: a.in_position,
                          ("absolute", "relative"), timeout_s)

    def wait_at_rate(self, axis: Axis, timeout_s: float = 60.0) -> TurntableStatus:
        return self._wait(f"{axis.value} at rate", [axis], lambda a: a.at_rate, ("rate",),
                          timeout_s)

    def wait_homed(self, axis: Axis | None = None, timeout_s: float = 120.0) -> TurntableStatus:
        def done(a: AxisStatus) -> bool:
            at_zero = abs((a.position_deg + 180.0) % 360.0 - 180.0) < 1e-3
            return a.homed and not a.homing and not a.moving and at_zero
        return self._wait("homed", self._axes(axis), done, ("homing",), timeout_s)

    def wait_stopped(self, axis: Axis | None = None, timeout_s: float = 30.0) -> TurntableStatus:
        """Wait until at rest; no safety checks (an e-stopped table is at rest too)."""
        return self._wait("at rest", self._axes(axis), lambda a: not a.moving, (), timeout_s,
                          guard=False)

    def _wait(self, what: str, axes: Sequence[Axis], done: Callable[[AxisStatus], bool],
              modes: Sequence[str], timeout_s: float, guard: bool = True) -> TurntableStatus:
        deadline = self.clock.now() + timeout_s
        heartbeat = HeartbeatWatch(self.frozen_after_s, f"waiting for {what}", self.clock)
        try:
            while True:
                st = decode_status(self.map, self._snapshot(f"waiting for {what}"))
                if guard:
                    check_safe(st, self.map)
                heartbeat.check(st)
                if all(done(st.axis(ax)) for ax in axes):
                    return st
                for ax in axes:
                    a = st.axis(ax)
                    if modes and not done(a) and a.active_mode not in modes:
                        why = ("stopped at a soft limit" if a.at_limit
                               else f"the axis is in mode {a.active_mode} (stopped?)")
                        raise MotionAborted(ax, what, why)
                if self.clock.now() >= deadline:
                    raise WaitTimeout(what, timeout_s, describe(st))
                # on the poll period's grid: in lock-step, at the encoder recorder's instants
                sleep_until(self.clock, next_multiple(self.clock, self.poll_s))
        except BaseException:
            self._stop_after_failed_wait(what)
            raise

    def _stop_after_failed_wait(self, what: str) -> None:
        if self.link.lost:
            return  # the link sends ALL_STOP first when it answers again
        try:
            self._all_stop(f"stopping all motion after the wait for {what} failed")
        except Exception as exc:  # best effort: the original error is what matters
            log.warning("could not stop the table: %s", exc)

    # --- internals -----------------------------------------------------------------------

    def _command(self, axis: Axis, mode: str, name: str, params: Params) -> AxisStatus:
        """One command: read, check, write MODE … CMD_SEQ, confirm by CMD_ACK."""
        am = self.map.axes[axis]
        doing = f"sending {name} to the {axis.value} axis"
        with self.link.lock:  # one sequence number at a time
            before = self.status().axis(axis)
            lim = replace(self._limits_of(axis), soft_min_deg=before.soft_min_deg,
                          soft_max_deg=before.soft_max_deg)
            values: dict[str, float] = {
                "mode": self.map.modes[mode], "direction": self.map.directions["shortest"],
                "target_pos": self._idle_target(lim), "rel_dist": 0.0, "target_rate": 0.0,
                "rate_limit": before.rate_limit_deg_s,
                "accel_limit": before.accel_limit_deg_s2}
            values |= {k: v for k, v in params(lim, before).items() if v is not None}
            seq = (before.cmd_seq + 1) & 0xFFFF
            values["cmd_seq"] = seq
            fields = [(am[n], values[n]) for n in COMMAND_FIELDS]
            if self.map.command_one_write:
                self._write_run(axis, fields, doing)
            else:
                for field_value in fields:  # parameters first, CMD_SEQ last
                    self._write_run(axis, [field_value], doing)
            after = self.status().axis(axis)
        if after.cmd_ack != seq:
            raise CommandRejected(axis, name, after.reject_reason,
                                  self.map.reject_reason(after.reject_reason))
        if mode != "off":
            self._keepalive.activate()
        return after

    @staticmethod
    def _idle_target(lim: AxisLimits) -> float:
        """A TARGET_POS the device accepts, for commands that do not use it."""
        if lim.continuous:
            return 0.0
        lo = lim.soft_min_deg if lim.soft_min_deg is not None else 0.0
        hi = lim.soft_max_deg if lim.soft_max_deg is not None else 0.0
        return min(max(0.0, lo), hi)

    def _write_run(self, axis: Axis, fields: Sequence[tuple[Field, float]], doing: str) -> None:
        words: list[int] = []
        for f, v in fields:
            try:
                words += f.encode(v)
            except ValueError:
                raise LimitError(axis, f.name, v, f"what a {f.type} with scale {f.scale:g} "
                                 "holds") from None
        self.link.write(fields[0][0].addr, words, doing)

    def _write(self, field: Field, value: float, doing: str) -> None:
        self.link.write(field.addr, field.encode(value), doing)

    def _all_stop(self, doing: str) -> None:
        self._write(self.map.system["sys_control"], self.map.system_control["all_stop"], doing)

    def _snapshot(self, doing: str) -> list[int]:
        return self.link.read(self.map.snapshot_start, self.map.snapshot_count, doing)

    def _read_limits(self, regs: Sequence[int], st: TurntableStatus, axis: Axis) -> AxisLimits:
        am = self.map.axes[axis]
        a = st.axis(axis)
        return AxisLimits(axis, float(self.map.value(regs, am["max_rate"])),
                          float(self.map.value(regs, am["max_accel"])), am.max_relative_deg,
                          am.continuous, a.soft_min_deg, a.soft_max_deg)

    def _limits_of(self, axis: Axis) -> AxisLimits:
        if axis not in self._limits:
            raise TurntableError("the turntable is not connected: call connect() first")
        return self._limits[axis]

    @staticmethod
    def _axes(axis: Axis | None) -> list[Axis]:
        return list(Axis) if axis is None else [axis]

    def _keepalive_tick(self) -> bool:
        """Feed the watchdog; True while anything moves."""
        if self.watchdog_ms == 0:
            return False
        self._keepalive_count = (self._keepalive_count + 1) & 0xFFFF
        ka, ss = self.map.system["keepalive"], self.map.system["sys_status"]
        self._write(ka, self._keepalive_count, "sending a keep-alive")
        bits = int(ss.decode(self.link.read(ss.addr, ss.size, "reading SYS_STATUS")))
        return bool(bits & self.map.system_bits["moving"])

    def _probe(self) -> None:
        mv = self.map.system["map_version"]
        self.link.read(mv.addr, mv.size, "probing the lost link")
