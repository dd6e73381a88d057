"""The status panel: the table and the sub as the bench's own connections last saw them.

Four lines that fit 80 columns (on a wider screen, its width: the ages stay at its edge).
Each line ends with the age of its values (bench clock time since they were read); a line
not updated for ``STALE_S`` is drawn dim, so a frozen value never looks live.  All text is
built as ``rich.text.Text`` (never markup), so a device's message with square brackets
shows as it is.
"""

from __future__ import annotations

from rich.text import Text
from textual.widgets import Static

from bench.app.console.telemetry import BenchState
from bench.ports import AxisStatus

STALE_S = 1.0
BAD = "bold white on red"
WARN = "bold black on yellow"
OK = "green"


def _age(t: float | None, now: float) -> tuple[str, bool]:
    """The age as shown, and whether it is stale."""
    if t is None:
        return " --", True
    age = max(0.0, now - t)
    return (f" {age:4.1f}s" if age < 100 else " >99s"), age > STALE_S


def _flag(text: Text, label: str, on: bool, style_on: str, style_off: str = "") -> None:
    text.append(label, style=style_on if on else style_off)
    text.append(" ")


def _axis(name: str, a: AxisStatus) -> str:
    return f"{name} {a.position_deg:7.2f}° {a.rate_deg_s:+7.2f}°/s"


def _vec(v: tuple[float, float, float], fmt: str) -> str:
    return " ".join(format(x, fmt) for x in v)


def render_state(s: BenchState, now: float, width: int = 80) -> Text:
    """The panel's four lines for one snapshot at bench time ``now``, ``width`` columns
    wide (the ages at the right edge)."""
    out = Text(no_wrap=True, overflow="ellipsis")
    table_age, table_stale = _age(s.table_t, now)
    line = Text()
    line.append("TABLE ", style="bold")
    st = s.table
    if s.table_link_lost or (s.table_error and table_stale):
        line.append("LINK LOST", style=BAD)
        line.append(f" {s.table_error or ''}"[:58])
    elif st is None:
        line.append("not connected", style="dim")
    else:
        line.append("ok ", style=OK)
        line.append(f"{st.outer.active_mode:8} ")
        _flag(line, "enabled" if st.all_enabled else "disabled", st.all_enabled, OK, "dim")
        _flag(line, "homed" if st.all_homed else "not-homed", st.all_homed, OK, WARN)
        _flag(line, f"FAULT {st.fault_code}" if st.fault else "fault -", st.fault, BAD, "dim")
        _flag(line, "E-STOP OPEN" if st.estop_open else "e-stop ok", st.estop_open, BAD, OK)
        _flag(line, "INTERLOCK" if st.interlock_open else "ilock ok", st.interlock_open, BAD,
              OK)
        _flag(line, "MOVING" if st.moving else "at rest", st.moving, WARN, "dim")
    _pad_age(line, table_age, table_stale, out, width)
    line = Text("  ")
    if st is not None:
        line.append(_axis("outer", st.outer) + "   " + _axis("inner", st.inner))
    _pad_age(line, table_age, table_stale, out, width)

    sample_age, sample_stale = _age(s.sample_t, now)
    line = Text()
    line.append("SUB   ", style="bold")
    if s.sensor_link_lost:
        line.append("LINK LOST", style=BAD)
        line.append(" ")
    elif s.link_t is None:
        line.append("not connected ", style="dim")
    else:
        line.append("ok ", style=OK)
    line.append(f"SN {s.sensor_serial or '?'} ")
    head = len(line)
    rate = "--" if s.frame_rate_hz is None else f"{s.frame_rate_hz:.1f}"
    line.append(f"{rate}Hz ")
    sample = s.sample
    if sample is not None:
        line.append(f"G {_vec(sample.g_ms2, '+.2f')} B {_vec(sample.m_uT, '+.1f')}")
    _pad_age(line, sample_age, sample_stale, out, width, dim_from=head)
    link_age, link_stale = _age(s.link_t, now)
    line = Text("  ")
    if sample is not None:
        b = sum(x * x for x in sample.m_uT) ** 0.5
        line.append(f"|B| {b:6.2f}µT ", style="dim" if sample_stale else "")
        if sample.temp_c is not None:
            line.append(f"{sample.temp_c:5.1f}°C ", style="dim" if sample_stale else "")
    n = s.link
    if n:
        lost = n.get("frames_lost", 0)
        line.append(f"lost {lost} ", style=WARN if lost else "")
        rejected = {k: n.get(f"rejected_{k}", 0) for k in ("crc", "range", "time", "seq")}
        rejected["dup"] = n.get("duplicates", 0)
        line.append("rej " + " ".join(f"{k} {v}" for k, v in rejected.items()),
                    style=WARN if any(rejected.values()) else "")
    _pad_age(line, link_age, link_stale, out, width)
    return out


def _pad_age(line: Text, age: str, stale: bool, out: Text, width: int = 80,
             dim_from: int = 6) -> None:
    """Right-align the age; a stale line is dimmed from ``dim_from`` on (its label stays)."""
    line.truncate(width - 7)
    line.pad_right(width - 7 - len(line))
    line.append(age.rjust(6), style="dim" if stale else "")
    if stale:
        line.stylize("dim", dim_from)
    if out.plain:
        out.append("\n")
    out.append_text(line)


class StatusPanel(Static):
    """Redrawn from the telemetry on the console's tick (5 Hz or more)."""

    DEFAULT_CSS = """
    StatusPanel { height: 4; width: 1fr; background: $boost; }
    """

    def __init__(self, **kwargs: object) -> None:
        super().__init__("", markup=False, **kwargs)  # type: ignore[arg-type]
        self.redraws = 0  # counted, so a test can read the refresh rate

    def show(self, state: BenchState, now: float | None) -> None:
        self.redraws += 1
        width = max(80, self.size.width)  # 80 until laid out; the screen's width after
        self.update(render_state(state, state.now if now is None else now, width))
