"""The live plot: the horizontal circle of the raw readings (mx against my) as they come.

A run-record subscriber keeps the last ``POINTS`` raw samples; the widget redraws from
them on the console's slower tick (plotting is the most expensive thing on screen).
A sub turning about its axis traces an ellipse; a magnet moved near it bends the trace.
"""

from __future__ import annotations

import threading
from collections import deque

from textual_plotext import PlotextPlot

from bench.run import records as rec

POINTS = 1200


class PlotFeed:
    """Raw (mx, my) of the current run's samples, newest last."""

    def __init__(self, points: int = POINTS) -> None:
        self._lock = threading.Lock()
        self._xy: deque[tuple[float, float]] = deque(maxlen=points)
        self.version = 0  # bumped on new data: the widget redraws only then

    def __call__(self, record: rec.Record) -> None:
        if isinstance(record, rec.RunStarted):
            with self._lock:
                self._xy.clear()
                self.version += 1
        elif isinstance(record, rec.SampleBatch) and record.samples:
            with self._lock:
                self._xy.extend((s.m_uT[0], s.m_uT[1]) for s in record.samples)
                self.version += 1

    def points(self) -> list[tuple[float, float]]:
        with self._lock:
            return list(self._xy)


class LivePlot(PlotextPlot):
    DEFAULT_CSS = """
    LivePlot { height: 1fr; min-height: 6; }
    """

    def __init__(self, feed: PlotFeed, **kwargs: str) -> None:
        super().__init__(**kwargs)  # type: ignore[arg-type]
        self.feed = feed
        self._drawn = -1

    def on_mount(self) -> None:
        self._draw([])

    def refresh_from_feed(self) -> None:
        if self.feed.version != self._drawn:
            self._drawn = self.feed.version
            self._draw(self.feed.points())

    def _draw(self, xy: list[tuple[float, float]]) -> None:
        plt = self.plt
        plt.clear_data()
        plt.title("raw horizontal field: my against mx (µT)")
        # a series takes its colour from the theme set when it is added: set it here, not
        # only when the widget first renders (else the colour depends on which came first)
        plt.theme(self._get_plotext_theme_name(self.app.theme))
        if xy:
            xs, ys = zip(*xy, strict=True)
            plt.scatter(list(xs), list(ys), marker="dot")
        self.refresh()
