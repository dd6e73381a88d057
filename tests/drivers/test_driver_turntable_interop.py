"""The driver against an independent Modbus server (modbus-tk), so the map is checked
against the document and not only against our own simulator.

The test writes registers of the v1 map with its own encoding (``struct``, the word order
written out by hand, addresses from docs/turntable-modbus.md), and checks that
``status()`` decodes them and that the driver's writes land where the document says.
A second case edits the map file (another word order, another axis base and stride, a
scaled integer position, a moved status bit) and serves the matching layout: the same
driver code reads it, which is the point of keeping the map as data.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.ports import Axis
from drivers.modbus_link import Endpoint
from drivers.modbus_turntable import ModbusTurntable
from drivers.register_map import DEFAULT_MAP_PATH
from drivers.turntable_errors import LimitError

modbus_tcp = pytest.importorskip("modbus_tk.modbus_tcp")
cst = pytest.importorskip("modbus_tk.defines")
# an independent peer on the wall clock (its own threads and timing): a real-time test
pytestmark = [pytest.mark.filterwarnings("ignore:isSet:DeprecationWarning"),  # modbus-tk's
              pytest.mark.realtime]


def f32_words(x: float, word_order: str = "big") -> list[int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", x))
    return [hi, lo] if word_order == "big" else [lo, hi]


def i32_words(x: int, word_order: str = "big") -> list[int]:
    hi, lo = struct.unpack(">HH", struct.pack(">i", x))
    return [hi, lo] if word_order == "big" else [lo, hi]


def words_f32(w: list[int]) -> float:
    return struct.unpack(">f", struct.pack(">HH", *w))[0]


class TkServer:
    """A modbus-tk TCP server with device 1 holding ``size`` registers from 0."""

    def __init__(self, size: int) -> None:
        with socket.socket() as s:  # a free port (modbus-tk binds inside its own thread)
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.server = modbus_tcp.TcpServer(port=self.port, address="127.0.0.1")
        self.server.start()
        self.slave = self.server.add_slave(1)
        self.slave.add_block("hr", cst.HOLDING_REGISTERS, 0, size)
        deadline = time.monotonic() + 5.0
        while True:  # wait until it listens
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    def set(self, addr: int, words: list[int]) -> None:
        self.slave.set_values("hr", addr, words)

    def get(self, addr: int, n: int) -> list[int]:
        return list(self.slave.get_values("hr", addr, n))

    def stop(self) -> None:
        """Stop; connections wake its 1 s select at once, so this takes milliseconds."""
        stopper = threading.Thread(target=self.server.stop)
        stopper.start()
        while stopper.is_alive():
            with contextlib.suppress(OSError):
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
            stopper.join(0.02)


@pytest.fixture
def tk_v1() -> Iterator[TkServer]:
    s = TkServer(100)
    yield s
    s.stop()


def fill_v1(s: TkServer) -> None:
    """A homed table spinning the outer axis, the inner at its upper soft limit."""
    ready, enabled, remote, all_homed, moving = 1 << 0, 1 << 1, 1 << 5, 1 << 7, 1 << 9
    s.set(0, [1, ready | enabled | remote | all_homed | moving, 0, 0, 1234, 0x0001, 0xE240])
    ax_enabled, ax_moving, at_rate, homed, at_limit, rejected, at_max = (
        1 << 0, 1 << 1, 1 << 3, 1 << 4, 1 << 5, 1 << 7, 1 << 9)
    # outer block at 20
    s.set(29, f32_words(360.0) + f32_words(720.0) + [41, 42, 0,
                                                      ax_enabled | ax_moving | at_rate | homed,
                                                      0, 3])
    s.set(40, f32_words(123.25) + f32_words(-45.5) + f32_words(0.125) + f32_words(1200.0)
          + f32_words(1200.0))
    # inner block at 60
    s.set(69, f32_words(30.0) + f32_words(60.0) + [7, 8, 9,
                                                   ax_enabled | homed | at_limit | rejected
                                                   | at_max, 0, 1])
    s.set(80, f32_words(45.0) + f32_words(0.0) + f32_words(0.0) + f32_words(60.0)
          + f32_words(120.0) + f32_words(-30.0) + f32_words(45.0))


def test_status_decodes_registers_written_by_an_independent_server(tk_v1: TkServer) -> None:
    fill_v1(tk_v1)
    tt = ModbusTurntable(Endpoint.tcp("127.0.0.1", tk_v1.port), watchdog_ms=750)
    tt.connect()
    try:
        assert tk_v1.get(8, 1) == [750]  # WATCHDOG_MS written at connect
        st = tt.status()
        assert st.ready and st.remote and st.all_homed and st.moving and st.all_enabled
        assert not (st.fault or st.estop_open or st.interlock_open or st.watchdog_tripped)
        assert st.heartbeat == 1234 and st.uptime_s == 123.456
        o, i = st.outer, st.inner
        assert (o.position_deg, o.rate_deg_s, o.following_error_deg) == (123.25, -45.5, 0.125)
        assert o.enabled and o.moving and o.at_rate and o.homed and not o.in_position
        assert o.active_mode == "rate" and (o.cmd_seq, o.cmd_ack) == (41, 42)
        assert (o.rate_limit_deg_s, o.accel_limit_deg_s2) == (360.0, 720.0)
        assert i.position_deg == 45.0 and i.at_limit and i.at_max_limit and not i.at_min_limit
        assert i.rejected and i.reject_reason == 9 and i.active_mode == "absolute"
        assert (i.soft_min_deg, i.soft_max_deg) == (-30.0, 45.0)
        assert tt.limits[Axis.INNER].max_accel_deg_s2 == 120.0
        assert tt.read_positions() == (123.25, 45.0, 123.456)

        with pytest.raises(LimitError):  # the soft limit read from the server
            tt.move_to(Axis.INNER, 45.5)
        tt.move_to(Axis.INNER, 44.0, rate_deg_s=20.0, accel_deg_s2=50.0)  # ACK 8 = seq 7 + 1
        w = tk_v1.get(61, 13)  # MODE, DIRECTION, TARGET_POS, REL_DIST, TARGET_RATE, …, CMD_SEQ
        assert w[0:2] == [1, 0] and w[12] == 8
        assert [words_f32(w[k:k + 2]) for k in (2, 4, 6, 8, 10)] == [44.0, 0.0, 0.0, 20.0, 50.0]
        deadline = time.monotonic() + 5.0
        while tk_v1.get(9, 1) == [0]:  # SYS_STATUS says moving: keep-alives arrive
            assert time.monotonic() < deadline, "no keep-alive written to register 9"
            time.sleep(0.01)
    finally:
        tt.close()
    assert tk_v1.get(7, 1) == [1]  # ALL_STOP in SYS_CONTROL on close


def vendor_map(tmp_path: Path) -> Path:
    """v1 with low word first, axes at 40 + 40·i, positions as i32 millidegrees, READY on 12."""
    text = DEFAULT_MAP_PATH.read_text()
    for old, new in [('word_order = "big"', 'word_order = "little"'),
                     ("snapshot_count = 100", "snapshot_count = 120"),
                     ("base = 20", "base = 40"),
                     ('act_pos = { offset = 20, type = "f32" }',
                      'act_pos = { offset = 20, type = "i32", scale = 0.001 }'),
                     ("ready = 0", "ready = 12")]:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "vendor.toml"
    path.write_text(text)
    return path


def test_a_vendor_layout_needs_only_a_map_file(tmp_path: Path) -> None:
    server = TkServer(120)
    lw: dict[str, Any] = {"word_order": "little"}
    try:
        server.set(0, [1, 1 << 12 | 1 << 5, 0, 0, 7, *i32_words(5000, **lw)])
        for base, pos_mdeg, max_rate in ((40, 123250, 1200.0), (80, -12500, 60.0)):
            server.set(base + 20, i32_words(pos_mdeg, **lw) + f32_words(-2.5, **lw)
                       + f32_words(0.0, **lw) + f32_words(max_rate, **lw)
                       + f32_words(100.0, **lw))
        server.set(80 + 30, f32_words(-90.0, **lw) + f32_words(90.0, **lw))
        with ModbusTurntable(Endpoint.tcp("127.0.0.1", server.port),
                             map_path=vendor_map(tmp_path), watchdog_ms=0) as tt:
            st = tt.status()
            assert st.ready and st.remote and st.uptime_s == 5.0  # UPTIME low word first
            assert st.outer.position_deg == 123.25 and st.inner.position_deg == -12.5
            assert st.outer.rate_deg_s == -2.5
            assert (st.inner.soft_min_deg, st.inner.soft_max_deg) == (-90.0, 90.0)
            assert tt.limits[Axis.OUTER].max_rate_deg_s == 1200.0
            with pytest.raises(LimitError):
                tt.move_to(Axis.INNER, 95.0)
        assert server.get(7, 1) == [1]  # ALL_STOP, at the same system address
    finally:
        server.stop()
