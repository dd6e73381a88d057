"""One Modbus connection, shared by a caller and a background thread, with a retry budget.

pymodbus 3.16's sync clients do the framing (TCP, RTU over TCP, RTU on a serial device);
this module decides what a silent or broken link means.  Numbers (``LinkTiming``
defaults, within the device doc's advice of 0.5–1 s with 1–2 retries):

- reply timeout 0.5 s per attempt: a loopback reply takes 1–2 ms and a 100-register RTU
  reply at 19200 baud about 0.11 s, so 0.5 s is 4× the slowest legitimate reply;
- 1 retry (2 attempts) of the identical request: every write the driver makes is
  idempotent (the same ``CMD_SEQ`` twice starts nothing), so a retry is always safe;
- so a request without a reply fails after timeout × (retries + 1) = 1.0 s, and with the
  reconnect that follows any failed request (the connect timeout is the same 0.5 s) the
  worst case for one call to raise ``LinkLost`` is ``LinkTiming.worst_case_s`` = 1.5 s;
- requests queued behind a request that fails fail at once with it, so a caller and the
  keep-alive thread do not wait out the budget one after the other.

After a failure the link is "lost": the next request that finds the link working first
sends the restore write (the driver registers ALL_STOP), so the first act on a returned
link is always to stop motion.  A request that did not complete (timeout, Ctrl-C), or
that was answered only after a retry, marks the connection dirty and it is reopened
before the next one: that drops late or partial replies, which over RTU (no transaction
id) would otherwise be read as the answer to the next request.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException
from pymodbus.framer import FramerType

from drivers.turntable_errors import LinkLost, ModbusExceptionError, TurntableError

log = logging.getLogger(__name__)

TRANSPORTS = ("tcp", "rtu-tcp", "rtu")


@dataclass(frozen=True)
class Endpoint:
    """Where the device is: Modbus TCP, RTU frames over TCP, or RTU on a serial device."""

    transport: str  # one of TRANSPORTS
    address: str  # host name, or the serial device path
    port: int = 502
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")

    @classmethod
    def tcp(cls, host: str, port: int = 502) -> Endpoint:
        return cls("tcp", host, port)

    @classmethod
    def rtu_over_tcp(cls, host: str, port: int) -> Endpoint:
        return cls("rtu-tcp", host, port)

    @classmethod
    def serial(cls, path: str, baudrate: int = 19200, parity: str = "N",
               stopbits: int = 1) -> Endpoint:
        return cls("rtu", path, baudrate=baudrate, parity=parity, stopbits=stopbits)

    @classmethod
    def parse(cls, url: str) -> Endpoint:
        """``tcp://host:502``, ``rtu+tcp://host:4001`` or ``rtu:///dev/ttyUSB0?baudrate=19200``."""
        u = urlsplit(url)
        if u.scheme in ("tcp", "rtu+tcp") and u.hostname:
            return cls("tcp" if u.scheme == "tcp" else "rtu-tcp", u.hostname, u.port or 502)
        if u.scheme == "rtu" and u.path:
            q = {k: v[-1] for k, v in parse_qs(u.query).items()}
            return cls.serial(u.path, int(q.get("baudrate", 19200)), q.get("parity", "N"),
                              int(q.get("stopbits", 1)))
        raise ValueError(f"not a turntable address: {url!r} (tcp://host:port, "
                         "rtu+tcp://host:port or rtu:///dev/ttyX?baudrate=19200)")

    def __str__(self) -> str:
        if self.transport == "rtu":
            return f"rtu://{self.address}?baudrate={self.baudrate}"
        scheme = "tcp" if self.transport == "tcp" else "rtu+tcp"
        return f"{scheme}://{self.address}:{self.port}"


@dataclass(frozen=True)
class LinkTiming:
    timeout_s: float = 0.5
    retries: int = 1

    @property
    def no_reply_s(self) -> float:
        """How long one request waits for a reply before it fails: timeout × (retries + 1)."""
        return self.timeout_s * (self.retries + 1)

    @property
    def worst_case_s(self) -> float:
        """Longest one call can take to raise LinkLost: a reconnect, then every attempt."""
        return self.timeout_s + self.no_reply_s


DEFAULT_TIMING = LinkTiming()


@dataclass(frozen=True)
class RequestRecord:
    """One request as the link saw it (kept for diagnostics and tests)."""

    t: float  # time.monotonic() when it was sent
    kind: str  # "read" or "write"
    addr: int
    count: int
    values: tuple[int, ...]
    ok: bool
    doing: str


class ModbusLink:
    """The pymodbus client behind a re-entrant lock; errors become driver exceptions."""

    def __init__(self, endpoint: Endpoint, timing: LinkTiming, device_id: int,
                 names: Callable[[int, int], str] = lambda a, n: f"registers {a}+{n}") -> None:
        self.endpoint, self.timing, self.device_id = endpoint, timing, device_id
        self._names = names
        self.lock = threading.RLock()
        self._client: ModbusTcpClient | ModbusSerialClient | None = None
        self._dirty = False
        self._lost = False
        self._failed_at: float | None = None
        self._last_cause = ""
        self._restore: tuple[int, list[int], str] | None = None
        self.history: deque[RequestRecord] = deque(maxlen=256)

    # --- lifecycle -----------------------------------------------------------------------

    def open(self) -> None:
        with self.lock:
            if self._client is None:
                self._client = self._make_client()
            if not self._client.connect():
                self._client = None
                raise LinkLost(f"connecting to {self.endpoint}", "cannot open the connection")
            self._dirty = self._lost = False

    def close(self) -> None:
        with self.lock:
            if self._client is not None:
                self._client.close()
            self._client = None

    @property
    def is_open(self) -> bool:
        return self._client is not None

    @property
    def lost(self) -> bool:
        """True from a failed request until a request gets through again."""
        return self._lost

    def set_restore_write(self, addr: int, values: Sequence[int], doing: str) -> None:
        """The write sent before anything else once a lost link answers again."""
        self._restore = (addr, list(values), doing)

    # --- requests ------------------------------------------------------------------------

    def read(self, addr: int, count: int, doing: str) -> list[int]:
        return self._request("read", addr, count, [], doing)

    def write(self, addr: int, values: Sequence[int], doing: str) -> None:
        self._request("write", addr, len(values), list(values), doing)

    def _request(self, kind: str, addr: int, count: int, values: list[int],
                 doing: str) -> list[int]:
        queued_at = time.monotonic()
        with self.lock:
            if self._client is None:
                raise TurntableError(f"the link to {self.endpoint} is closed (while {doing}): "
                                     "connect() first")
            if self._failed_at is not None and self._failed_at > queued_at:
                raise LinkLost(doing, f"failed with the request ahead of it ({self._last_cause})",
                               time.monotonic() - queued_at)
            if self._lost and self._restore is not None:
                r_addr, r_values, r_doing = self._restore
                try:
                    self._execute("write", r_addr, len(r_values), r_values, r_doing)
                except LinkLost as exc:
                    raise LinkLost(doing, exc.cause, exc.elapsed_s) from exc
                log.warning("link to %s is back: %s", self.endpoint, r_doing)
            return self._execute(kind, addr, count, values, doing)

    def _execute(self, kind: str, addr: int, count: int, values: list[int],
                 doing: str) -> list[int]:
        assert self._client is not None
        client = self._client
        t0 = time.monotonic()
        if self._dirty:
            client.close()  # drop whatever a failed request left in the buffers
        self._dirty = True
        try:
            if kind == "read":
                rr = client.read_holding_registers(addr, count=count, device_id=self.device_id)
            else:
                rr = client.write_registers(addr, values, device_id=self.device_id)
        except ModbusIOException as exc:
            raise self._failed(t0, kind, addr, count, values, doing,
                               f"no reply from {self.endpoint} within "
                               f"{self.timing.retries + 1} × {self.timing.timeout_s:g} s") from exc
        except (ConnectionException, OSError) as exc:
            raise self._failed(t0, kind, addr, count, values, doing,
                               f"connection to {self.endpoint} failed or closed") from exc
        if (rr.function_code & 0x7F) != (3 if kind == "read" else 16):  # a stale reply
            raise self._failed(t0, kind, addr, count, values, doing,
                               f"a reply to another request (FC {rr.function_code & 0x7F})")
        # answered after a retry: the reply to the first attempt may still be on its way,
        # and without transaction ids (RTU) it would be taken for the next request's reply
        self._dirty = getattr(rr, "retries", 0) > 0
        self._record(t0, kind, addr, count, values, not rr.isError(), doing)
        self._lost = False
        if rr.isError():
            raise ModbusExceptionError(doing, rr.function_code & 0x7F, addr, count,
                                       self._names(addr, count), rr.exception_code)
        if kind == "read" and len(rr.registers) < count:
            raise TurntableError(f"short reply while {doing}: {len(rr.registers)} of {count} "
                                 "registers")
        return list(rr.registers[:count]) if kind == "read" else []

    def _failed(self, t0: float, kind: str, addr: int, count: int, values: list[int],
                doing: str, cause: str) -> LinkLost:
        """Mark the link lost (the connection stays dirty) and build the error to raise."""
        self._record(t0, kind, addr, count, values, False, doing)
        self._lost, self._failed_at, self._last_cause = True, time.monotonic(), cause
        log.warning("link lost while %s: %s", doing, cause)
        return LinkLost(doing, cause, self._failed_at - t0)

    def _record(self, t0: float, kind: str, addr: int, count: int, values: list[int],
                ok: bool, doing: str) -> None:
        self.history.append(RequestRecord(t0, kind, addr, count, tuple(values), ok, doing))

    def _make_client(self) -> ModbusTcpClient | ModbusSerialClient:
        ep, t = self.endpoint, self.timing
        if ep.transport == "rtu":
            return ModbusSerialClient(ep.address, framer=FramerType.RTU, baudrate=ep.baudrate,
                                      bytesize=ep.bytesize, parity=ep.parity,
                                      stopbits=ep.stopbits, timeout=t.timeout_s,
                                      retries=t.retries)
        framer = FramerType.SOCKET if ep.transport == "tcp" else FramerType.RTU
        return ModbusTcpClient(ep.address, port=ep.port, framer=framer, timeout=t.timeout_s,
                               retries=t.retries)
