"""The run report as the run page shows it, rendered once per run state and kept.

A report of a long run reads every sample and draws its figures (seconds for 600 000
samples); it changes only while the run is being recorded, so it is kept under the run's
store, id, status and sample count and rendered again when any of them moves.  One render a
key at a time: a second request for the same run waits for the first's result."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable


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
