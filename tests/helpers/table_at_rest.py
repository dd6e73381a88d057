"""Whether the simulated table moves, read from the simulator itself (the truth, not the
driver): now, and at the instant a run is recorded ended."""

from __future__ import annotations

from bench.app.bench_factory import BenchHandles
from bench.run import records as rec


def sim_moving(bench: BenchHandles) -> bool:
    snap = bench.sim.motion.snapshot()
    return any(ax.moving for ax in (snap.outer, snap.inner))


class AtTheEnd:
    """A subscriber that reads the simulated table as the run is recorded ended."""

    def __init__(self, bench: BenchHandles) -> None:
        self.bench = bench
        self.ended: rec.RunEnded | None = None
        self.moving: bool | None = None

    def __call__(self, record: rec.Record) -> None:
        if isinstance(record, rec.RunEnded):
            self.ended, self.moving = record, sim_moving(self.bench)
