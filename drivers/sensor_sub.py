"""Driver for the serial sensor sub (``docs/sensor-sub-protocol.md``) on pyserial.

One background thread owns the port's input: it reads whatever has arrived (a short read
timeout keeps ``close`` prompt), feeds ``sensor_frames.FrameParser``, passes every data frame
through the plausibility gate (``drivers/sensor_gate.py``: range, time, sequence window,
resynchronisation; it also drops repeats and counts lost frames from the gaps), queues a
``Sample`` for each frame the gate accepts (and hands it to an optional callback), keeps the
gate's link events (a device reset, a stream jump) for ``take_link_events``, and hands
replies to the command that waits for them.  A frame the gate rejects never becomes a
sample.  Commands are
matched to replies by token, time out and are retried (the commands are idempotent).  A cable
pull shows up in the reader as ``SerialException``/``OSError``; from then on every call raises
``SensorLinkLost`` at once instead of waiting for a device that is gone, until ``reconnect``
reopens the port (the frames missed meanwhile then count as lost).

Timing numbers (``docs/sensor-sub-protocol.md``: the sub replies within 20 ms, a host allows
100 ms before it retries): ``REPLY_TIMEOUT_S`` = 0.1 s per attempt and ``RETRIES`` = 2, so a
command that gets no reply fails after 0.3 s with ``SensorTimeout``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from bench.clock import WALL_CLOCK, Clock
from bench.ports import LINK, REJECTED, TIMEOUT, DeviceError, Sample, SensorIdentity
from drivers import sensor_frames as sf
from drivers.sensor_gate import LIMITS, SEQ_MOD, FrameGate, GateLimits

BAUD = 115200
REPLY_TIMEOUT_S = 0.1  # per attempt: the sub replies within 20 ms
RETRIES = 2  # attempts after the first
READ_TIMEOUT_S = 0.05  # reader poll: bounds how long close() waits for the thread
MAX_QUEUED = 200_000  # samples kept for get_samples (33 min at 100 Hz); oldest go first
MAX_EVENTS = 1000  # link events kept for take_link_events; oldest go first
__all__ = ["BAUD", "LIMITS", "SEQ_MOD", "DeviceState", "GateLimits", "LinkStats",
           "SensorCommandError", "SensorError", "SensorLinkLost", "SensorPortError",
           "SensorSub", "SensorTimeout"]


# --- errors --------------------------------------------------------------------------

class SensorError(DeviceError):
    """Base class of the sensor-sub driver's errors."""


class SensorPortError(SensorError):
    """The serial port does not exist or cannot be opened."""

    kind = LINK


class SensorTimeout(SensorError):
    """No reply (after the retries), or not enough samples before a deadline."""

    kind = TIMEOUT
    recoverable = True


class SensorCommandError(SensorError):
    """The sub answered a command with ERROR."""

    kind = REJECTED

    def __init__(self, message: str, command: int, code: int) -> None:
        super().__init__(message)
        self.command, self.code = command, code


class SensorLinkLost(SensorError):
    """The port failed under us (cable pulled, adapter gone): the driver must be reopened."""

    kind = LINK


# --- values --------------------------------------------------------------------------

@dataclass(frozen=True)
class DeviceState:
    """The state a PONG, STARTED, STOPPED or RATE_SET reports."""

    streaming: bool
    rate_hz: int
    next_seq: int  # the seq the next sampled frame will carry


@dataclass(frozen=True)
class LinkStats:
    """The link's counters; ``link_stats()`` gives them as a flat dict (the run record, the
    console and the nightly read these keys).  Every data frame whose CRC held is counted
    once: samples + rejected_range + rejected_time + rejected_seq + duplicates + frames_held
    (frames_held is a level, not a counter: frames waiting for confirmation now)."""

    frames_good: int = 0  # frames whose CRC held (data and replies)
    bad_checksum: int = 0
    bad_header: int = 0
    bytes_discarded: int = 0
    unknown_type: int = 0
    samples: int = 0  # data frames accepted by the gate
    frames_lost: int = 0  # sum of the seq gaps, frames lost after the last one included
    gaps: int = 0  # number of gaps
    duplicates: int = 0  # frames dropped because the same (seq, t_us) was accepted already
    device_restarts: int = 0  # a state reply's next_seq went back: the sub was powered up
    stale_replies: int = 0  # replies nobody waited for (late, or for an older token)
    retries: int = 0  # command attempts after the first
    samples_overflowed: int = 0  # dropped from a full queue (the caller did not take them)
    callback_errors: int = 0  # exceptions raised by on_sample
    rejected_crc: int = 0  # candidate frames whose CRC failed (= bad_checksum)
    rejected_range: int = 0  # a value outside the sensor's range, a reserved status bit
    rejected_time: int = 0  # t_us impossible, or not where seq puts it
    rejected_seq: int = 0  # seq outside the window or behind, never confirmed
    device_resets: int = 0  # the stream's seq restarted or its time went back (no STARTED)
    stream_jumps: int = 0  # the stream moved to a new line ahead and was followed
    frames_held: int = 0  # data frames waiting for confirmation right now


class LinkIntake:
    """Bytes in, samples and replies out: the parser and the plausibility gate, exactly as
    the driver's reader thread uses them (a test or a benchmark feeds it in memory).

    Items are handled in stream order; a state reply goes to the gate before the caller sees
    it, so held frames it confirms come out with it.  A sample's host time is when its frame
    arrived, also for a frame the gate held for a while.
    """

    def __init__(self, limits: GateLimits = LIMITS) -> None:
        self.parser = sf.FrameParser()
        self.gate = FrameGate(limits)
        self._arrived: dict[tuple[int, int], float] = {}  # held frames: (seq, t_us) → host s

    def feed(self, data: bytes, host_time_s: float) -> tuple[list[Sample], list[sf.Reply]]:
        samples: list[Sample] = []
        replies: list[sf.Reply] = []
        gate, arrived, add = self.gate, self._arrived, samples.append
        for item in self.parser.feed(data):
            if type(item) is sf.DataFrame:
                frames = gate.accept(item)
                if gate.n.frames_held:  # held, or others still held: remember when it came
                    arrived.setdefault((item.seq, item.t_us), host_time_s)
            else:
                replies.append(item)  # type: ignore[arg-type]
                if type(item) is not sf.StateReply:
                    continue
                frames = gate.on_state(item.type, item.streaming, item.rate_hz, item.next_seq)
            for f in frames:  # only what the gate accepted becomes a sample
                t = arrived.pop((f.seq, f.t_us), host_time_s) if arrived else host_time_s
                add(Sample(t, f.t_us * 1e-6, f.seq, f.g_ms2, f.m_uT, f.temp_c, f.status))
            if arrived and not gate.n.frames_held:
                arrived.clear()  # nothing held any more
        return samples, replies


@dataclass
class _Pending:
    command: int
    token: int
    reply: sf.Reply | None = None


# --- the driver ----------------------------------------------------------------------

class SensorSub:
    """The sensor sub on a serial port; opens it at once and starts the reader.

    ``on_sample`` is called in the reader thread for every accepted sample (keep it short and
    do not call this driver's commands from it).  Samples are also queued for
    ``get_samples`` / ``wait_samples`` unless ``queue_samples`` is False.  ``limits`` are the
    plausibility gate's (``drivers/sensor_gate.py``; the protocol page lists the defaults).
    """

    def __init__(self, port: str, *, baudrate: int = BAUD,
                 reply_timeout_s: float = REPLY_TIMEOUT_S, retries: int = RETRIES,
                 on_sample: Callable[[Sample], None] | None = None,
                 queue_samples: bool = True, max_queued: int = MAX_QUEUED,
                 read_timeout_s: float = READ_TIMEOUT_S, clock: Clock = WALL_CLOCK,
                 limits: GateLimits = LIMITS) -> None:
        self.port, self.baudrate, self.read_timeout_s = port, baudrate, read_timeout_s
        self.clock = clock
        self.reply_timeout_s, self.retries = reply_timeout_s, retries
        self._on_sample, self._queue_samples = on_sample, queue_samples
        self._max_queued = max_queued
        self._intake = LinkIntake(limits)
        self._parser, self._gate = self._intake.parser, self._intake.gate
        self._events: deque[dict[str, object]] = deque(maxlen=MAX_EVENTS)
        self._cond = clock.condition()
        self._cmd_lock = threading.Lock()
        self._queue: deque[Sample] = deque()
        self._pending: _Pending | None = None
        self._token = 0
        self._n = {"samples": 0, "stale_replies": 0, "retries": 0, "samples_overflowed": 0,
                   "callback_errors": 0}
        self._lost: str | None = None  # why the link failed
        self._closed = False
        self._ser = self._open(port)
        self._reader = self._start_reader()

    # --- lifecycle ---------------------------------------------------------------------

    def _open(self, port: str) -> serial.Serial:
        """A device path or a pyserial URL (``loop://``, ``socket://host:port``,
        ``spy://PORT?file=trace.txt`` for a trace during a lab incident)."""
        try:
            ser = serial.serial_for_url(port, self.baudrate, timeout=self.read_timeout_s,
                                        write_timeout=1.0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SensorPortError(f"cannot open the sensor sub's port {port!r}: {exc}") from exc
        # the line's bytes in flight, for a lock-step clock (no-ops in real time); what was
        # on the line before the port opened is not owed
        self._rx = self.clock.channel(f"{port}:to-host")
        self._tx = self.clock.channel(f"{port}:to-device")
        self._rx.reset()
        return ser

    def _start_reader(self) -> threading.Thread:
        self._stopping = threading.Event()
        thread = threading.Thread(target=self._read_loop, args=(self._ser, self._stopping),
                                  name=f"sensor-sub {self.port}", daemon=True)
        thread.start()
        return thread

    def _stop_reader(self) -> None:
        self._stopping.set()
        with contextlib.suppress(serial.SerialException, OSError, AttributeError):
            self._ser.cancel_read()
        self._reader.join(timeout=2.0)
        with contextlib.suppress(serial.SerialException, OSError):
            self._ser.close()
        self._rx.reset()
        self._tx.reset()

    def close(self) -> None:
        """Stop the reader and close the port (idempotent; samples still queued are kept)."""
        if self._closed:
            return
        self._closed = True
        self._stop_reader()
        with self._cond:
            self._cond.notify_all()

    def reconnect(self, port: str | None = None) -> None:
        """Reopen the port after a lost link (a replugged adapter may come back under a new
        path).  Statistics and the sequence baseline carry over, so the frames the sub
        sampled while the cable was out are counted as lost; the device state is its own."""
        with self._cmd_lock:
            if self._closed:
                raise SensorError(f"the sensor sub driver on {self.port} is closed")
            self._stop_reader()
            ser = self._open(port or self.port)
            with self._cond:
                self.port, self._ser, self._lost = port or self.port, ser, None
                self._parser.discard_pending()  # half a frame from the old line
            self._reader = self._start_reader()

    def __enter__(self) -> SensorSub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def link_lost(self) -> bool:
        return self._lost is not None

    def stats(self) -> LinkStats:
        with self._cond:
            p = self._parser.stats
            return LinkStats(frames_good=p.frames_good, bad_checksum=p.bad_checksum,
                             bad_header=p.bad_header, bytes_discarded=p.bytes_discarded,
                             unknown_type=p.unknown_type, rejected_crc=p.bad_checksum,
                             **{k: self._n[k] for k in ("samples", "stale_replies", "retries",
                                                        "samples_overflowed",
                                                        "callback_errors")},
                             **self._gate.counts())

    def link_stats(self) -> dict[str, int]:
        return dataclasses.asdict(self.stats())

    def take_link_events(self) -> list[dict[str, object]]:
        """The link events since the last call, oldest first: a device reset or a stream
        jump the gate followed, a restart a state reply showed.  Each is a dict with
        ``event`` (its kind), ``message`` and the seqs and device times involved."""
        with self._cond:
            events = list(self._events)
            self._events.clear()
            return events

    # --- commands ----------------------------------------------------------------------

    def ping(self) -> DeviceState:
        return self._state(sf.PING)

    def identify(self) -> SensorIdentity:
        r = self._command(sf.IDENTIFY)
        assert isinstance(r, sf.IdentityReply)
        return SensorIdentity(r.model, r.serial, r.firmware, r.protocol)

    def start_streaming(self) -> DeviceState:
        return self._state(sf.START)

    def stop_streaming(self) -> DeviceState:
        """STOP; when it returns, every frame of the stream has been queued or counted lost
        (STOPPED's next_seq accounts for frames lost after the last one received)."""
        return self._state(sf.STOP)

    def set_rate(self, rate_hz: int) -> DeviceState:
        """Output rate in Hz; the sub accepts 1, 5, 10, 20, 50 and 100 (others: its ERROR
        reply raises ``SensorCommandError``)."""
        return self._state(sf.SET_RATE, rate_hz)

    # --- protocol version 2: the calibration block and the corrected output ----------------

    def write_cal(self, offset: int, data: bytes) -> sf.CalWrittenReply:
        """WRITE_CAL: ``data`` (1 … 56 bytes) into the staging area at ``offset``; the reply
        carries the CRC-32 of the chunk as the sub stored it."""
        return self._cal(sf.WRITE_CAL, lambda t: sf.encode_write_cal(t, offset, data))

    def commit_cal(self, length: int, crc32: int) -> sf.CalCommittedReply:
        """COMMIT_CAL: the sub checks the staged block and only then makes it active."""
        return self._cal(sf.COMMIT_CAL, lambda t: sf.encode_commit_cal(t, length, crc32))

    def read_cal(self, offset: int, count: int) -> sf.CalDataReply:
        """READ_CAL: the active block's state and length, and ``count`` bytes from it."""
        return self._cal(sf.READ_CAL, lambda t: sf.encode_read_cal(t, offset, count))

    def set_output(self, corrected: bool) -> sf.OutputSetReply:
        """SET_OUTPUT: data frames carry the sub's corrected output K(m − b), or raw."""
        mode = sf.OutputMode.CORRECTED if corrected else sf.OutputMode.RAW
        return self._cal(sf.SET_OUTPUT, lambda t: sf.encode_set_output(t, mode))

    def _cal(self, command: int, encode: Callable[[int], bytes]) -> Any:
        return self._command(command, encode=encode)

    def _state(self, command: int, rate_hz: int | None = None) -> DeviceState:
        r = self._command(command, rate_hz)
        assert isinstance(r, sf.StateReply)
        return DeviceState(r.streaming, r.rate_hz, r.next_seq)

    def _command(self, command: int, rate_hz: int | None = None,
                 encode: Callable[[int], bytes] | None = None) -> sf.Reply:
        name = sf.COMMAND_NAMES[command]
        with self._cmd_lock:
            self._check_open()
            self._token = self._token % 255 + 1  # 1..255; the same token for every retry
            pending = _Pending(command, self._token)
            frame = encode(pending.token) if encode is not None else \
                sf.encode_command(command, pending.token, rate_hz)
            with self._cond:
                self._pending = pending
            try:
                for attempt in range(self.retries + 1):
                    if attempt:
                        with self._cond:
                            self._n["retries"] += 1
                    self._write(frame)
                    if self._wait_reply(pending):
                        break
                else:
                    raise SensorTimeout(
                        f"no reply to {name} from the sensor sub on {self.port} after "
                        f"{self.retries + 1} attempts of {self.reply_timeout_s:g} s")
            finally:
                with self._cond:
                    self._pending = None
        reply = pending.reply
        if isinstance(reply, sf.ErrorReply):
            what = f"SET_RATE {rate_hz} Hz" if command == sf.SET_RATE else name
            hint = " (allowed: 1, 5, 10, 20, 50, 100 Hz)" if reply.code == 0x03 else ""
            raise SensorCommandError(f"the sensor sub on {self.port} refused {what}: "
                                     f"{reply.code_name}{hint}", command, reply.code)
        assert reply is not None
        return reply

    def _wait_reply(self, pending: _Pending) -> bool:
        deadline = self.clock.now() + self.reply_timeout_s
        with self._cond:
            while pending.reply is None:
                self._check_open()
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def _write(self, frame: bytes) -> None:
        try:
            self._tx.sent(len(frame))
            self._ser.write(frame)
        except serial.SerialTimeoutException as exc:
            raise SensorTimeout(f"the sensor sub on {self.port} does not take bytes "
                                f"(write timed out)") from exc
        except (serial.SerialException, OSError, TypeError) as exc:
            self._link_failed(exc, self._stopping)
            self._check_open()

    # --- samples -----------------------------------------------------------------------

    def get_samples(self, max_n: int | None = None, timeout_s: float = 0.0) -> list[Sample]:
        """Take queued samples (waiting up to ``timeout_s`` for the first); [] if none came.
        Raises ``SensorLinkLost`` once the link has failed and the queue is empty."""
        deadline = self.clock.now() + timeout_s
        with self._cond:
            while not self._queue:
                self._check_open()
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    return []
                self._cond.wait(remaining)
            n = len(self._queue) if max_n is None else min(max_n, len(self._queue))
            return [self._queue.popleft() for _ in range(n)]

    def wait_samples(self, n: int, timeout_s: float) -> list[Sample]:
        """Exactly ``n`` samples, or ``SensorTimeout`` / ``SensorLinkLost`` (then the samples
        stay queued)."""
        deadline = self.clock.now() + timeout_s
        with self._cond:
            while len(self._queue) < n:
                self._check_open()
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    raise SensorTimeout(f"{len(self._queue)} of {n} samples from the sensor "
                                        f"sub on {self.port} within {timeout_s:g} s")
                self._cond.wait(remaining)
            return [self._queue.popleft() for _ in range(n)]

    # --- reader thread -----------------------------------------------------------------

    def _check_open(self) -> None:
        """Raise if the link failed or the driver was closed (call with or without _cond)."""
        if self._lost is not None:
            raise SensorLinkLost(self._lost)
        if self._closed:
            raise SensorError(f"the sensor sub driver on {self.port} is closed")

    def _link_failed(self, exc: BaseException, stopping: threading.Event) -> None:
        with self._cond:
            if self._lost is None and not stopping.is_set():
                self._lost = f"lost the link to the sensor sub on {self.port}: {exc}"
            self._cond.notify_all()
        self._rx.reset()

    def _read_loop(self, ser: serial.Serial, stopping: threading.Event) -> None:
        try:
            while not stopping.is_set():
                data = ser.read(ser.in_waiting or 1)
                host_time_s = self.clock.now()  # before parsing: the stamp is the arrival
                if data:
                    self._handle(data, host_time_s)
                    self._rx.received(len(data))  # handled: a lock-step clock may move on
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial's fd vanished under a concurrent close
            self._link_failed(exc, stopping)

    def _handle(self, data: bytes, host_time_s: float) -> None:
        with self._cond:  # the gate's counters are read under the lock
            new, replies = self._intake.feed(data, host_time_s)
            for reply in replies:
                self._on_reply(reply)
            if self._queue_samples:
                queue = self._queue
                for sample in new:
                    if len(queue) >= self._max_queued:
                        queue.popleft()
                        self._n["samples_overflowed"] += 1
                    queue.append(sample)
            gate = self._gate
            if gate.events:
                self._events.extend(gate.events)
                gate.events.clear()
            self._n["samples"] += len(new)
            self._cond.notify_all()
        if self._on_sample is not None:
            for sample in new:
                try:
                    self._on_sample(sample)
                except Exception:  # a consumer's bug must not kill the link
                    self._n["callback_errors"] += 1

    def _on_reply(self, reply: sf.Reply) -> None:
        """Match a reply to the command waiting for it (the gate has seen a state reply)."""
        p = self._pending
        if p is not None and p.reply is None and reply.token == p.token and (
                (isinstance(reply, sf.ErrorReply) and reply.command == p.command)
                or reply.type == p.command | 0x80):
            p.reply = reply
        else:
            self._n["stale_replies"] += 1

