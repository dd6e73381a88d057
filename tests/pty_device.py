"""The device end of a real pty, scripted by a test: what the serial driver talks to when
a test writes the sub's bytes itself (faults no simulator makes).

On a lock-step ``clock`` it keeps the line's channels as the simulator does: what the test
writes is in flight until the driver has read it, and a thread takes the host's bytes off
the line as they come (so simulated time never waits for the test to read them)."""

from __future__ import annotations

import contextlib
import os
import select
import struct
import threading
import time
import tty

from bench.clock import WALL_CLOCK, Clock
from sim_drivers import sensor_protocol as sp


class FakeDevice:
    """The device end of a pty, scripted by the test."""

    def __init__(self, clock: Clock = WALL_CLOCK) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.clock = clock
        self._to_host = clock.channel(f"{self.path}:to-host")
        self._to_device = clock.channel(f"{self.path}:to-device")
        self._received = b""  # the host's bytes taken off the line, not yet read
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()

    def write(self, data: bytes) -> None:
        """All of ``data``, in pieces the pty takes (a long stream fills its buffer)."""
        self._to_host.sent(len(data))
        view = memoryview(data)
        while view:
            select.select([], [self.master], [], 1.0)
            view = view[os.write(self.master, view[:4096]):]

    def read_frames(self, n: int, timeout: float = 5.0) -> list[bytes]:
        """The next ``n`` host frames (commands are 7 or 9 bytes, CRC checked here)."""
        deadline = time.monotonic() + timeout
        frames: list[bytes] = []
        while len(frames) < n:
            assert time.monotonic() < deadline, f"got {len(frames)} of {n} host frames"
            with self._lock:
                buf = self._received
                while len(buf) >= 4 and len(buf) >= buf[3] + 6 and len(frames) < n:
                    size = buf[3] + 6
                    assert sp.crc16_modbus(buf[:size - 2]) == struct.unpack_from(
                        "<H", buf, size - 2)[0]
                    frames.append(buf[:size])
                    buf = buf[size:]
                self._received = buf
            if len(frames) < n:
                time.sleep(0.005)
        return frames

    def close(self) -> None:
        self._closing.set()
        self._reader.join(2.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._to_host.reset()
        self._to_device.reset()

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                if not select.select([self.master], [], [], 0.01)[0]:
                    continue
                data = os.read(self.master, 4096)
            except OSError:
                return
            with self._lock:
                self._received += data
            self._to_device.received(len(data))
