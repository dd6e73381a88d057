"""A run's chain and seal check for its page, kept and redone in the background.

Checking a chain recomputes the digest of every row it covers: a second for 40 000
samples, a quarter of a minute for 600 000 on this machine.  A run page must not wait for
that, nor redo it on every view.  So a run up to ``SYNC_SAMPLES`` is checked while the
page is made; a longer one in a background thread, the page saying so (and reloading)
until the result is there.  A result is kept under the run's record count, seal and status
and checked again once it is ``MAX_AGE_S`` old (the page shows the last result and when it
was made meanwhile): a forger's edit after a check shows within that time."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

SYNC_SAMPLES = 50_000
MAX_AGE_S = 600.0
DEFER_S = 2.0  # a long check starts after the page and its report are served (one GIL)


@dataclass(frozen=True)
class Checked:
    status: Any  # ChainStatus
    at: float  # time.time() of the check


class IntegrityChecks:
    def __init__(self) -> None:
        self._kept: dict[Hashable, Checked] = {}
        self._running: dict[Hashable, threading.Thread] = {}
        self._lock = threading.Lock()

    def get(self, key: Hashable, samples: int, check: Callable[[], Any]) -> Checked | None:
        """The kept result (starting a fresh check when it is old), the result of a check
        made now (a short run), or None while a long run's first check runs."""
        with self._lock:
            kept = self._kept.get(key)
        if kept is not None and time.time() - kept.at < MAX_AGE_S:
            return kept
        if samples <= SYNC_SAMPLES:
            return self._store(key, check)
        with self._lock:
            if key not in self._running:
                thread = threading.Thread(target=self._background, args=(key, check),
                                          daemon=True, name="magbench-web-check")
                self._running[key] = thread
                thread.start()
        return kept

    def _store(self, key: Hashable, check: Callable[[], Any]) -> Checked:
        result = Checked(check(), time.time())
        with self._lock:
            self._kept[key] = result
        return result

    def _background(self, key: Hashable, check: Callable[[], Any]) -> None:
        time.sleep(DEFER_S)
        try:
            self._store(key, check)
        finally:
            with self._lock:
                self._running.pop(key, None)

    def wait(self, timeout_s: float = 600.0) -> None:
        """Until the background checks running now have ended (the tests, the benchmark)."""
        with self._lock:
            threads = list(self._running.values())
        for thread in threads:
            thread.join(timeout_s)
