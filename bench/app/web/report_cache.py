"""The run report as the run page shows it, rendered once per run state and kept.

A report of a long run reads every sample and draws its figures (seconds for 600 000
samples); it changes only while the run is being recorded, so it is kept under the run's
store, id, status and sample count and rendered again when any of them moves.  One render a
key at a time: a second request for the same run waits for the first's result."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any


class ReportCache:
    def __init__(self, size: int = 32) -> None:
        self.size = size
        self._kept: OrderedDict[Hashable, bytes] = OrderedDict()
        self._lock = threading.Lock()
        self._rendering: dict[Hashable, threading.Lock] = {}
        self.renders = 0  # how many were made (the tests and the benchmark read it)

    def get(self, key: Hashable, render: Callable[[], bytes]) -> bytes:
        with self._lock:
            if key in self._kept:
                self._kept.move_to_end(key)
                return self._kept[key]
            one = self._rendering.setdefault(key, threading.Lock())
        with one:
            with self._lock:
                if key in self._kept:
                    return self._kept[key]
            page = render()
            with self._lock:
                self.renders += 1
                self._kept[key] = page
                while len(self._kept) > self.size:
                    self._kept.popitem(last=False)
                self._rendering.pop(key, None)
            return page


PAGE_SAMPLES = 20_000  # about what the page's report draws from, at most (a figure's cap)


class Thinned:
    """A run reader whose samples are every k-th of a long run's: the report drawn for the
    page (its figures thin to 20 000 points anyway; the numbers it prints come from the
    stored results and checks, not from the samples).  Everything else is the reader's."""

    def __init__(self, reader: Any, sample_count: int, cap: int | None = None,
                 segments: list[str] | None = None) -> None:
        self._reader, self._segments = reader, segments
        self.stride = max(1, -(-sample_count // (cap or PAGE_SAMPLES)))

    def segments(self, run: Any) -> list[str]:
        """The run's segment labels (given: the page's, kept by run state)."""
        return self._segments if self._segments is not None else self._reader.segments(run)

    def samples(self, run: Any, segments: Any = None) -> Any:
        return self._reader.samples(run, segments, stride=self.stride)

    def sample_rows(self, run: Any, segments: Any = None) -> Any:
        return self._reader.sample_rows(run, segments, stride=self.stride)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._reader, name)
