"""The run's progress: one fraction that never goes back, the current step, time left.

Steps and log lines carry the fraction of the whole run; a ``progress`` record's fraction
is of the long step it belongs to (the method comparison: methods done of methods), so it
is placed between the fraction reached before it and the end.  The time left is the run
clock's elapsed time scaled by what is left, refreshed on every record and on the panel's
tick; the procedure's planned motion is not read here (see the report of issue 14).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.widgets import ProgressBar, Static

from bench import records as rec


@dataclass(frozen=True)
class ProgressState:
    running: bool = False
    fraction: float = 0.0
    step: str = ""
    started_t: float | None = None
    last_t: float | None = None
    ended: str | None = None  # the run's status once it ended

    def time_left_s(self, now: float | None) -> float | None:
        if not self.running or self.started_t is None or self.fraction <= 0.01:
            return None
        elapsed = (now if now is not None else self.last_t or 0.0) - self.started_t
        return max(0.0, elapsed * (1.0 - self.fraction) / self.fraction)


class ProgressModel:
    """A run-record subscriber; the UI reads ``state`` on its tick."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.state = ProgressState()
        self._base = 0.0  # the run fraction before the current step's inner progress
        self._inner = False

    def __call__(self, record: rec.Record) -> None:
        with self._lock:
            s = self.state
            fraction, step = s.fraction, s.step
            match record:
                case rec.RunStarted():
                    self.state = ProgressState(True, 0.0, "starting", record.t_s, record.t_s)
                    self._base, self._inner = 0.0, False
                    return
                case rec.StepStarted(name=name, fraction=f):
                    step, self._inner = name, False
                    fraction = max(fraction, f) if f is not None else fraction
                case rec.LogLine(fraction=f) if f is not None:
                    fraction, self._inner = max(fraction, f), False
                case rec.Progress(message=message, fraction=f):
                    if not self._inner:
                        self._base, self._inner = fraction, True
                    step = message
                    if f is not None:
                        fraction = max(fraction, self._base + (1.0 - self._base) * f)
                case rec.RunEnded(status=status):
                    self.state = ProgressState(False, 1.0 if status == "finished" else
                                               fraction, step, s.started_t, record.t_s,
                                               status)
                    return
                case _:
                    return
            self.state = ProgressState(True, min(fraction, 1.0), step, s.started_t,
                                       record.t_s)


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "--:--"
    seconds = int(round(seconds))
    return f"{seconds // 60:d}:{seconds % 60:02d}"


class ProgressPanel(Horizontal):
    """The bar, the percentage and the time left on one line, the step on the next."""

    DEFAULT_CSS = """
    ProgressPanel { height: 1; width: 1fr; }
    ProgressPanel ProgressBar { width: 24; }
    ProgressPanel #progress-text { width: 1fr; height: 1; }
    """

    def compose(self) -> ComposeResult:
        yield ProgressBar(total=100, show_eta=False, show_percentage=True, id="progress")
        yield Static("", id="progress-text", markup=False)

    def show(self, state: ProgressState, now: float | None) -> None:
        self.query_one(ProgressBar).update(progress=100.0 * state.fraction)
        if state.ended:
            text = Text(f" {state.ended} · {state.step}")
        elif state.running:
            text = Text(f" {format_duration(state.time_left_s(now))} left · {state.step}")
        else:
            text = Text(" no run")
        text.no_wrap, text.overflow = True, "ellipsis"
        self.query_one("#progress-text", Static).update(text)
