"""The simulated sensor sub as a real serial device on a pseudo-terminal.

A host opens the pty's slave path with pyserial exactly as it would a USB-serial adapter
and speaks ``docs/sensor-sub-protocol.md``.  The emitter thread samples frame k at
``t0 + k/rate`` in simulated time (it waits on the shared ``SimClock`` and, when late,
samples every due frame in one batch, so it never skips one); the reader thread parses host
commands from the same pty and replies; a writer thread per pty writes what both queued.
Frames and replies are queued under one lock, so a reply never splits a frame and no data
frame follows a STOPPED reply, and nothing waits on a slow host while holding that lock.

Faults: corrupted bytes (probability per byte, one bit flipped), dropped bytes (a UART
overrun: the frame arrives one byte short), dropped frames (the sequence number still
advances), a stuck magnetometer axis, a firmware reset without STARTED (numbering and clock
restart, streaming goes on), foreign bytes put on the line between frames, and unplug (the
device end of the pty is closed, so the host's read raises ``SerialException``).  Counters
let tests check a host's statistics exactly.

Protocol version 2 (``identity.protocol_version``; 1 plays a sub without it): the calibration
memory (``sensor_calmemory.CalMemory``: staging area, checked commit, the active block kept
per serial in ``state_dir`` across a ``power_cycle``) and the corrected output.  Its faults:
a power loss after the n-th chunk or before the commit (``power_loss``), a chunk stored with
a bit flipped (``corrupt_next_chunk``), a corrupted non-volatile copy (``corrupt_stored_block``),
a worn cell of it (``cal_worn_cell``: a bit that reads back inverted) and another sub on the
line (``swap_sub``); a scenario's ``[faults] cal_*`` keys arm them (``SimulatedBench``).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from bench.clock import DEVICE, Clock, ClockThread, sleep_until
from sim_drivers import sensor_protocol as sp
from sim_drivers.clock import TableAngles, device_ticks
from sim_drivers.sensor_calmemory import CalCommandError, CalMemory
from sim_drivers.sensor_physics import SensorPhysics

MAX_BATCH = 256  # frames sampled and written in one go when the emitter is late
POLL_S = 0.05  # wall-clock period at which the threads look at their stop flags
BATCH_WALL_S = 0.002  # the emitter wakes at most this often (wall): due frames go together
IDLE_WAIT_S = 1.0  # simulated seconds between looks at the stop flag while not streaming


@dataclass(frozen=True)
class SubCounters:
    """A snapshot of the device's counters (frames are data frames unless said)."""

    frames_sampled: int = 0  # sequence numbers used: sent + dropped + unplugged
    frames_sent: int = 0  # handed to the line (corrupted ones included)
    frames_dropped: int = 0  # dropped-frame fault
    frames_unplugged: int = 0  # sampled while unplugged, so lost
    frames_corrupted: int = 0  # data frames with at least one corrupted byte
    bytes_corrupted: int = 0  # in data frames and replies
    bytes_dropped: int = 0  # left out of what was written (the byte-drop fault)
    resets: int = 0  # firmware resets (``reset``)
    bytes_overrun: int = 0  # discarded: the host took nothing for write_timeout_s
    commands: int = 0  # good command frames received
    command_errors: int = 0  # of which answered with ERROR
    command_crc_errors: int = 0  # host frames whose CRC failed (ignored, no reply)


class _Line:
    """One pty pair: the device (master) end, the host (slave) path, and a writer thread.

    Bytes are queued in order by ``send`` and written by the writer alone, so the device's
    lock is never held while a write waits for a slow host.  A host that takes nothing for
    ``write_timeout_s`` loses what was queued, as a real host's UART would overrun.
    """

    def __init__(self, write_timeout_s: float, on_overrun: Callable[[int], None],
                 clock: Clock) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing: a byte pipe like a real UART
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        # bytes in flight each way, for a lock-step clock (the host names them alike)
        self.to_host = clock.channel(f"{self.path}:to-host")
        self.to_device = clock.channel(f"{self.path}:to-device")
        self.closing = threading.Event()
        self.threads: list[threading.Thread] = []
        self._write_timeout_s = write_timeout_s
        self._on_overrun = on_overrun
        self._queue: deque[bytes] = deque()
        self._writing = False  # the writer has bytes out of the queue, not yet written
        self._ready = threading.Condition()

    def send(self, data: bytes) -> None:
        """Write what the line takes at once (never blocking); the writer does the rest."""
        self.to_host.sent(len(data))
        with self._ready:
            if not self._queue and not self._writing:
                try:
                    data = data[os.write(self.master, data):]
                except BlockingIOError:
                    pass
                except OSError:  # the line is closed: the bytes are gone
                    self.to_host.received(len(data))
                    return
                if not data:
                    return
            self._queue.append(data)
            self._ready.notify()

    def write_loop(self) -> None:
        while not self.closing.is_set():
            with self._ready:
                if not self._queue:
                    self._ready.wait(POLL_S)
                chunk = b"".join(self._queue)
                self._queue.clear()
                self._writing = bool(chunk)
            if chunk:
                self._write(chunk)
                with self._ready:
                    self._writing = False

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + self._write_timeout_s
        while view and not self.closing.is_set():
            try:
                view = view[os.write(self.master, view):]
                deadline = time.monotonic() + self._write_timeout_s
                continue
            except BlockingIOError:
                pass
            except OSError:
                return
            if time.monotonic() > deadline:
                break
            select.select([], [self.master], [], POLL_S)
        if view:
            self.to_host.received(len(view))  # never delivered: not owed
            self._on_overrun(len(view))

    def close(self) -> None:
        self.closing.set()
        with self._ready:
            self._ready.notify_all()
        for thread in self.threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self.to_host.reset()
        self.to_device.reset()


class SensorSubSimulator:
    """A sensor sub on a pty.  Like the real sub it powers up silent: streaming starts on a
    START command, or at ``start()`` if ``autostart=True`` (default False; frames written
    before the host opens the port are flushed by pyserial's open, so the host's first seq
    may then be above 0).

    ``rate_hz`` must be one of ``sensor_protocol.ALLOWED_RATES_HZ``.  ``first_seq`` lets a
    test start the 32-bit sequence number near its wrap.  ``physics`` defaults to
    ``SensorPhysics(seed=seed)`` (the lab's field today).  A host that reads nothing for
    ``write_timeout_s`` (wall) loses the bytes queued meanwhile (``bytes_overrun``).
    """

    def __init__(self, clock: Clock, table: TableAngles, physics: SensorPhysics | None = None,
                 rate_hz: int = 20, seed: int = 0, *, autostart: bool = False,
                 identity: sp.Identity | None = None, first_seq: int = 0,
                 drop_probability: float = 0.0, corrupt_probability: float = 0.0,
                 byte_drop_probability: float = 0.0, write_timeout_s: float = 1.0,
                 state_dir: Path | None = None, cal_binary32: bool = False,
                 cal_worn_cell: int | None = None) -> None:
        if rate_hz not in sp.ALLOWED_RATES_HZ:
            raise ValueError(f"rate_hz must be one of {sp.ALLOWED_RATES_HZ}")
        self.clock, self.table = clock, table
        self.physics = physics or SensorPhysics(seed=seed)
        self.identity = identity or sp.Identity(serial=f"SIM-{seed:06d}")
        self.autostart = autostart
        self.write_timeout_s = write_timeout_s
        self.state_dir, self.cal_binary32 = state_dir, cal_binary32
        self.cal = CalMemory(self.identity.serial, state_dir, binary32=cal_binary32,
                             worn_cell=cal_worn_cell)
        self._corrected = False  # SET_OUTPUT corrected (raw after power-up)
        self._power_loss: tuple[str, int] | None = None  # ("chunks", n) or ("commit", 0)
        self._rate = rate_hz
        self._seq = first_seq % 2**32
        self._streaming = False
        self._next_us = 0
        self._last_sampled_us = -1  # simulated time of the last frame sampled
        self._clock0_us = 0  # simulated time of the last reset: the sub's clock counts from it
        self._sampled_since_start = False
        self._pending_flags = 0
        self._p_drop = self._p_corrupt = self._p_byte_drop = 0.0
        self.set_drop_probability(drop_probability)
        self.set_corruption(corrupt_probability)
        self.set_byte_drop(byte_drop_probability)
        drop_ss, corrupt_ss = np.random.SeedSequence([seed, 0x5AB]).spawn(2)
        self._rng_drop = np.random.default_rng(drop_ss)
        self._rng_corrupt = np.random.default_rng(corrupt_ss)
        self._rng_byte_drop = np.random.default_rng([seed, 0xD20])
        self._n = dict.fromkeys((f.name for f in fields(SubCounters)), 0)
        self._lock = threading.Lock()  # state, counters and the order of queued bytes
        self._wake = clock.event()  # the emitter re-reads its schedule
        self._stop = threading.Event()
        self._line: _Line | None = None
        self._emitter: ClockThread | None = None

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> str:
        """Create the pty and the threads; returns the device path for the host."""
        if self._emitter is not None:
            raise RuntimeError("the simulator was started already")
        path = self._plug()
        if self.autostart:
            with self._lock:
                self._start_streaming()
        self._emitter = self.clock.thread(self._emit_loop, "sensor-sub-emitter", phase=DEVICE)
        self._emitter.start()
        return path

    def stop(self) -> None:
        """Stop the threads and close the pty (for good)."""
        self._stop.set()
        self._wake.set()
        if self._emitter is not None:
            self._emitter.join(timeout=5.0)
        self.unplug()

    def __enter__(self) -> SensorSubSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> str | None:
        """The host's device path, or None while unplugged."""
        line = self._line
        return None if line is None else line.path

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def rate_hz(self) -> int:
        return self._rate

    @property
    def clock_origin_s(self) -> float:
        """The simulated time at which the sub's clock read 0 (its last ``reset``): a frame's
        t_us is µs since then."""
        return self._clock0_us / 1e6

    def counters(self) -> SubCounters:
        with self._lock:
            return SubCounters(**self._n)

    # --- faults ------------------------------------------------------------------------

    def set_drop_probability(self, p: float) -> None:
        """Each sampled frame is dropped with probability ``p``; its seq is used up."""
        if not 0.0 <= p <= 1.0:
            raise ValueError("probability must be in [0, 1]")
        self._p_drop = p

    def set_corruption(self, p: float) -> None:
        """Each byte written has one random bit flipped with probability ``p``."""
        if not 0.0 <= p <= 1.0:
            raise ValueError("probability must be in [0, 1]")
        self._p_corrupt = p

    def set_byte_drop(self, p: float) -> None:
        """Each byte written (frames and replies) is left out with probability ``p``, as a
        host UART that overruns loses it: the frame arrives one byte short."""
        if not 0.0 <= p <= 1.0:
            raise ValueError("probability must be in [0, 1]")
        self._p_byte_drop = p

    def inject(self, data: bytes) -> None:
        """Put ``data`` on the line now, between two frames (a foreign or forged frame, line
        noise); it is written as is, without the corruption faults."""
        with self._lock:
            self._send(bytes(data))

    def forge_data(self, seq_offset: int = 0, t_offset_us: int = 0, *,
                   g_ms2: tuple[float, float, float] = (0.0, 0.0, 9.80665),
                   m_uT: tuple[float, float, float] = (20.0, -2.0, 45.0), temp_c: float = 25.0,
                   status: int = 0) -> tuple[int, int]:
        """Put a CRC-valid data frame the sub did not sample on the line now, between two
        frames: seq = the next frame's + ``seq_offset`` (mod 2³²), t_us = the next frame's +
        ``t_offset_us``, the values as given (not clipped: a forged or shifted frame, for a
        host's plausibility gate).  Returns the (seq, t_us) written."""
        with self._lock:
            seq = (self._seq + seq_offset) % 2**32
            t_us = max(self._next_us - self._clock0_us + t_offset_us, 0)
            counts = [round(v / sp.G_LSB_MS2) for v in g_ms2] + \
                [round(v / sp.B_LSB_UT) for v in m_uT]
            payload = sp.DATA_LAYOUT.pack(seq, t_us, *counts, round(temp_c / sp.TEMP_LSB_C),
                                          status)
            self._send(sp.encode_frame(sp.FrameType.DATA, payload))
            return seq, t_us

    def reset(self, resume: bool = True) -> None:
        """A firmware reset (a watchdog, a brown-out): the sequence number restarts at 0 and
        the sub's clock at 0 µs (the first frame after it is stamped 1 µs).  ``resume``: it
        streams on at the same rate without sending STARTED (firmware that restores its
        state), else it comes up silent at 20 Hz."""
        with self._lock:
            now_us = device_ticks(self.clock.now(), 1e6)
            self._n["resets"] += 1
            self._seq = 0
            self._clock0_us = now_us
            if resume and self._streaming:  # sampling goes on at once, as after START
                self._next_us = now_us + 1
                self._sampled_since_start = False
                self._pending_flags |= sp.Status.STREAM_START
            else:
                self._streaming = False
                self._rate = 20
                self._corrected = False
            self.cal.power_up()  # the firmware restarts: its RAM (the staging area) is lost
            self._wake.set()

    def power_cycle(self) -> None:
        """Power off and on: a reset that comes up silent at 20 Hz, raw output, the staging
        area lost and the active block read back from non-volatile memory."""
        with self._lock:
            self._power_cycle_locked()

    def power_loss(self, after_chunks: int | None = None, before_commit: bool = False) -> None:
        """Arm a power loss: after the ``after_chunks``-th WRITE_CAL is answered, or just
        before the next COMMIT_CAL is handled (the sub is up again when it arrives)."""
        with self._lock:
            self._power_loss = ("commit", 0) if before_commit else ("chunks", int(after_chunks
                                                                                   or 0))

    def corrupt_next_chunk(self) -> None:
        """The next WRITE_CAL's data is stored with one bit flipped (its CRC-16 held)."""
        with self._lock:
            self.cal.corrupt_next_chunk = True

    def corrupt_stored_block(self) -> None:
        """A bit of the non-volatile copy flips: after the next power-up READ_CAL says
        invalid."""
        with self._lock:
            self.cal.corrupt_stored()

    def swap_sub(self, serial: str) -> None:
        """Another sub on the line: it answers with its own serial and calibration memory."""
        with self._lock:
            self.identity = replace(self.identity, serial=serial)
            self.cal = CalMemory(serial, self.state_dir, binary32=self.cal_binary32)
            self._corrected = False

    @property
    def corrected(self) -> bool:
        return self._corrected

    def stick_axis(self, axis: int, value_uT: float | None = None) -> None:
        """Magnetometer ``axis`` freezes (see ``SensorPhysics.stick_axis``)."""
        self.physics.stick_axis(axis, value_uT)

    def unstick(self, axis: int | None = None) -> None:
        self.physics.unstick(axis)

    def unplug(self) -> None:
        """Cable pull: close the device end.  The sub keeps sampling (seq advances)."""
        with self._lock:
            line, self._line = self._line, None
        if line is not None:
            line.close()

    def replug(self) -> str:
        """Plug the cable back in: a new pty (a new path); the device state is kept."""
        if self._stop.is_set():
            raise RuntimeError("the simulator was stopped")
        self.unplug()
        return self._plug()

    def _plug(self) -> str:
        line = _Line(self.write_timeout_s, self._count_overrun, self.clock)
        line.threads = [
            threading.Thread(target=self._read_loop, args=(line,), name="sensor-sub-reader",
                             daemon=True),
            threading.Thread(target=line.write_loop, name="sensor-sub-writer", daemon=True)]
        with self._lock:
            self._line = line
        for thread in line.threads:
            thread.start()
        return line.path

    def _count_overrun(self, n_bytes: int) -> None:
        with self._lock:
            self._n["bytes_overrun"] += n_bytes

    # --- streaming state (call with the lock held) ---------------------------------------

    def _start_streaming(self) -> None:
        if self._streaming:
            return
        self._streaming = True
        # the first frame is sampled as START is handled (on the lock-step clock it shares
        # that instant with the host, and so do the frames a period apart after it), but
        # after the last frame already sampled: a new stream starts later than the old ended
        self._next_us = max(device_ticks(self.clock.now(), 1e6), self._last_sampled_us + 1)
        self._sampled_since_start = False
        self._pending_flags |= sp.Status.STREAM_START
        self._wake.set()

    def _set_rate(self, rate_hz: int) -> None:
        if rate_hz == self._rate:
            return
        if self._streaming:
            if self._sampled_since_start:  # one new period after the last frame sampled
                self._next_us += 10**6 // rate_hz - 10**6 // self._rate
            self._pending_flags |= sp.Status.RATE_CHANGED
        self._rate = rate_hz
        self._wake.set()

    # --- emitter -----------------------------------------------------------------------

    def _emit_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            with self._lock:
                streaming, due_us = self._streaming, self._next_us
            if not streaming:
                self._wake.wait(IDLE_WAIT_S)
                continue
            if not sleep_until(self.clock, due_us / 1e6, self._wake):
                continue  # woken: state changed (or stopping)
            with self._lock:
                if self._streaming and self._next_us == due_us:
                    self._emit_due()
            if not self.clock.lockstep:
                # Pace the wake-ups so that at 5000 frames/s the emitter does not hog the
                # GIL and delay replies; timestamps stay exact, only delivery comes in bursts.
                time.sleep(BATCH_WALL_S)

    def _emit_due(self) -> None:
        """Sample and write every frame that is due (at most MAX_BATCH)."""
        period = 10**6 // self._rate
        now_us = device_ticks(self.clock.now(), 1e6)
        n = min((now_us - self._next_us) // period + 1, MAX_BATCH)
        if n < 1:
            return
        t_us = self._next_us + period * np.arange(n, dtype=np.int64)
        t_s = t_us / 1e6
        angles = np.array([self.table.angles_at(float(t)) for t in t_s], float)
        r = self.physics.sample(t_s, angles[:, 0], angles[:, 1])
        status = (r.warming_up * sp.Status.WARMING_UP + r.mag_overrange * sp.Status.MAG_OVERRANGE
                  + r.accel_overrange * sp.Status.ACCEL_OVERRANGE).astype(np.int64)
        status[0] |= self._pending_flags
        m_uT = r.m_uT
        if self._corrected and self.cal.block is not None:
            m_uT = self._firmware_correction(r.m_uT, r.temp_c)
            status |= sp.Status.CORRECTED
        frames = sp.encode_data_batch(self._seq, t_us - self._clock0_us, r.g_ms2, m_uT,
                                      r.temp_c, status)
        self._pending_flags = 0
        self._seq = (self._seq + n) % 2**32
        self._next_us += n * period
        self._last_sampled_us = int(t_us[-1])
        self._sampled_since_start = True
        self._n["frames_sampled"] += n
        if self._line is None:
            self._n["frames_unplugged"] += n
            return
        keep = self._rng_drop.random(n) >= self._p_drop
        self._n["frames_dropped"] += int(n - keep.sum())
        kept = [frame for frame, k in zip(frames, keep.tolist(), strict=True) if k]
        data, hit = self._corrupt(b"".join(kept))
        self._n["frames_corrupted"] += len(np.unique(hit // sp.DATA_FRAME_LEN))
        self._n["frames_sent"] += len(kept)
        self._send(self._drop_bytes(data))

    def _firmware_correction(self, m_uT: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
        """K(m − b) from the readings as the frame would carry them (1 nT, 0.01 °C)."""
        m = np.clip(np.rint(np.asarray(m_uT) / sp.B_LSB_UT), -2**31, 2**31 - 1) * sp.B_LSB_UT
        t = np.rint(np.asarray(temp_c) / sp.TEMP_LSB_C) * sp.TEMP_LSB_C
        return self.cal.apply(m, t)

    def _corrupt(self, data: bytes) -> tuple[bytes, np.ndarray]:
        """Flip one bit in each byte hit; returns the bytes and the offsets hit.  The uniform
        that picks a byte also picks its bit, so the draws (one per byte written) do not
        depend on the probability or on how frames are batched."""
        u = self._rng_corrupt.random(len(data))
        hit = np.flatnonzero(u < self._p_corrupt)
        if hit.size == 0:
            return data, hit
        buf = np.frombuffer(data, np.uint8).copy()
        bits = (u[hit] / self._p_corrupt * 8).astype(np.uint8)
        buf[hit] ^= np.left_shift(1, bits).astype(np.uint8)
        self._n["bytes_corrupted"] += int(hit.size)
        return buf.tobytes(), hit

    def _drop_bytes(self, data: bytes) -> bytes:
        """Leave bytes out (the byte-drop fault); no draws while it is off."""
        if self._p_byte_drop <= 0.0:
            return data
        keep = self._rng_byte_drop.random(len(data)) >= self._p_byte_drop
        self._n["bytes_dropped"] += int(len(data) - keep.sum())
        return np.frombuffer(data, np.uint8)[keep].tobytes()

    def _send(self, data: bytes) -> None:
        """Queue bytes for the line (lock held): the queue keeps frames and replies in order."""
        if self._line is not None:
            self._line.send(data)

    # --- command reader ----------------------------------------------------------------

    def _read_loop(self, line: _Line) -> None:
        parser = sp.FrameParser(strict=False, lookahead=True)
        while not (line.closing.is_set() or self._stop.is_set()):
            try:
                ready, _, _ = select.select([line.master], [], [], POLL_S)
                if not ready:
                    continue
                data = os.read(line.master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                return
            crc_before = parser.crc_errors
            frames = parser.feed(data)
            with self._lock:
                self._n["command_crc_errors"] += parser.crc_errors - crc_before
                if self._line is not line:
                    return
                for frame in frames:
                    self._handle(frame)  # replies are queued (and counted) first
            line.to_device.received(len(data))

    def _handle(self, frame: sp.Frame) -> None:
        """Answer one host frame (lock held)."""
        token = frame.payload[0] if frame.payload else 0
        v1_only = self.identity.protocol_version < sp.CAL_PROTOCOL_VERSION
        if frame.type not in sp.COMMANDS or (v1_only and frame.type in sp.CAL_COMMANDS):
            if frame.type < 0x80:  # a host→device type that is no command (0x01 included)
                self._reply_error(token, frame.type, sp.ErrorCode.UNKNOWN_COMMAND)
            return  # reply types echoed back (a loop-back cable): ignore
        self._n["commands"] += 1
        command = sp.FrameType(frame.type)
        if len(frame.payload) != sp.PAYLOAD_LEN[command]:
            self._reply_error(token, command, sp.ErrorCode.BAD_LENGTH)
            return
        if command == sp.FrameType.IDENTIFY:
            self._reply(sp.encode_identity(token, self.identity))
            return
        if command in sp.CAL_COMMANDS:
            try:
                self._reply(self._calibration_command(command, token, frame.payload))
            except CalCommandError as exc:
                self._reply_error(token, command, exc.code)
            self._power_loss_after(command)
            return
        if command == sp.FrameType.START:
            self._start_streaming()
        elif command == sp.FrameType.STOP:
            self._streaming = False
            self._wake.set()
        elif command == sp.FrameType.SET_RATE:
            rate = int.from_bytes(frame.payload[1:3], "little")
            if rate not in sp.ALLOWED_RATES_HZ:
                self._reply_error(token, command, sp.ErrorCode.INVALID_RATE)
                return
            self._set_rate(rate)
        self._reply(sp.encode_state(sp.FrameType(command | 0x80), token, self._streaming,
                                    self._rate, self._seq))

    def _calibration_command(self, command: sp.FrameType, token: int, payload: bytes) -> bytes:
        """WRITE_CAL, COMMIT_CAL, READ_CAL or SET_OUTPUT: the reply (lock held)."""
        cal = self.cal
        if command == sp.FrameType.WRITE_CAL:
            _, offset, count, data = sp.WRITE_CAL_LAYOUT.unpack(payload)
            return sp.encode_cal_written(token, count, offset, cal.write(offset, count, data))
        if command == sp.FrameType.COMMIT_CAL:
            if self._power_loss == ("commit", 0):
                self._power_loss = None
                self._power_cycle_locked()
            _, length, crc = sp.COMMIT_CAL_LAYOUT.unpack(payload)
            return sp.encode_cal_committed(token, *cal.commit(length, crc))
        if command == sp.FrameType.READ_CAL:
            _, offset, count = sp.READ_CAL_LAYOUT.unpack(payload)
            state, length, data = cal.read(offset, count)
            return sp.encode_cal_data(token, state, length, offset, data)
        mode = payload[1]
        if mode not in tuple(sp.OutputMode):
            raise CalCommandError(sp.ErrorCode.INVALID_MODE)
        if mode == sp.OutputMode.CORRECTED and cal.block is None:
            raise CalCommandError(sp.ErrorCode.NO_CAL)
        self._corrected = mode == sp.OutputMode.CORRECTED
        return sp.encode_output_set(token, mode, cal.active_crc if self._corrected else 0)

    def _power_loss_after(self, command: sp.FrameType) -> None:
        """An armed power loss after the n-th chunk: it strikes once that chunk is answered."""
        if command != sp.FrameType.WRITE_CAL or self._power_loss is None or \
                self._power_loss[0] != "chunks":
            return
        left = self._power_loss[1] - 1
        self._power_loss = ("chunks", left) if left > 0 else None
        if left <= 0:
            self._power_cycle_locked()

    def _power_cycle_locked(self) -> None:
        """``power_cycle`` from the reader thread (lock held)."""
        self._n["resets"] += 1
        self._seq = 0
        self._clock0_us = device_ticks(self.clock.now(), 1e6)
        self._streaming, self._rate, self._corrected = False, 20, False
        self.cal.power_up()
        self._wake.set()

    def _reply_error(self, token: int, command: int, code: sp.ErrorCode) -> None:
        self._n["command_errors"] += 1
        self._reply(sp.encode_error(token, command, code))

    def _reply(self, data: bytes) -> None:
        data, _ = self._corrupt(data)
        self._send(self._drop_bytes(data))
