"""Four snapshots of the console at 80 × 24 (pytest-textual-snapshot): the run screen with
the status panel, the progress and the plot, History, Results and the start confirmation.

No bench is opened (``autostart=False``): every screen is drawn from fixed state (the
telemetry, the progress model, the plot's feed, runs and results built here) on a frozen
clock, so the SVG is the same on any machine.  Update with ``--snapshot-update`` and look
at the result (``tests/app/__snapshots__/``) before committing it.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from textual.widgets import Input

from bench.app.console.app import MagbenchConsole
from bench.app.console.dialogs import ConfirmScreen
from bench.app.console.history import HistoryTable, ResultsView, render_results
from bench.app.console.progress import ProgressState
from bench.config import BenchConfig, StoreConfig
from bench.ports import Axis, AxisStatus, Sample, TurntableStatus
from bench.run import records as rec

# The screens are drawn by the console's wall-clock timers (its ticks): beside a parallel
# worker one tick too few or too many before the snapshot moved the progress bar by half a
# cell once (test_start_confirmation, in a fresh clone's `make test`), so they run in the
# serial part, where the machine is quiet.
pytestmark = pytest.mark.realtime

NOW = 125.0  # the frozen bench clock
SIZE = (80, 24)


def axis(which: Axis, position: float, rate: float) -> AxisStatus:
    return AxisStatus(which, position, rate, enabled=True, moving=rate != 0.0,
                      in_position=rate == 0.0, at_rate=False, homed=True, homing=False,
                      at_limit=False, at_min_limit=False, at_max_limit=False, faulted=False,
                      fault_code=0, rejected=False, reject_reason=0,
                      active_mode="relative" if rate else "absolute", cmd_seq=7, cmd_ack=7,
                      rate_limit_deg_s=30.0, accel_limit_deg_s2=60.0, following_error_deg=0.0,
                      soft_min_deg=None, soft_max_deg=None)


def table() -> TurntableStatus:
    return TurntableStatus(ready=True, all_enabled=True, fault=False, estop_open=False,
                           estop_pressed=False, interlock_open=False, remote=True,
                           watchdog_tripped=False, all_homed=True, moving=True, fault_code=0,
                           fault_axis=None, heartbeat=1, uptime_s=300.0, watchdog_ms=1000,
                           outer=axis(Axis.OUTER, 137.25, 30.0),
                           inner=axis(Axis.INNER, 45.0, 0.0))


def circle(n: int = 240) -> list[Sample]:
    """The raw horizontal field of one turn, offset and stretched (hard and soft iron)."""
    return [Sample(i / 20, i / 20, i, (0.0, 0.0, 9.81),
                   (12.0 + 19.0 * math.cos(2 * math.pi * i / n),
                    -4.0 + 16.0 * math.sin(2 * math.pi * i / n), 44.0), 24.5)
            for i in range(n)]


def app_at(tmp_path: Path) -> MagbenchConsole:
    config = BenchConfig(store=StoreConfig(path=str(tmp_path / "none.sqlite")))
    app = MagbenchConsole(config, autostart=False, report_dir=tmp_path)
    app.session.now = lambda: NOW  # type: ignore[method-assign]
    app.progress.wall = lambda: 0.0
    return app


def fixed_run_state(app: MagbenchConsole) -> None:
    samples = circle()
    app.telemetry.update(now=NOW, table=table(), table_t=NOW - 0.1, sensor_serial="SIM-0001",
                         link={"frames_lost": 0, "rejected_crc": 1}, link_t=NOW - 0.1,
                         sample=samples[-1], sample_t=NOW - 0.05, frame_rate_hz=20.0,
                         polls=600)
    app.plot_feed(rec.RunStarted("R", 0.0, "multi-position", "1.0", {}, "s", "op", {}, {},
                                 "v"))
    app.plot_feed(rec.SampleBatch("R", NOW, tuple(samples)))
    app.progress.state = ProgressState(
        running=True, fraction=0.42, step="roll 0 tilt 45: one revolution at 30°/s",
        started_t=0.0, last_t=NOW, planned=True, motion_after_s=96.5, step_planned_s=12.5,
        step_started_t=NOW - 4.5)
    app.say("running multi-position — F9 stops the table at any time")
    for field in app.query(Input):
        field.cursor_blink = False


def run_of(uid: str, procedure: str, state: str, day: int, operator: str, n: int) -> Any:
    return SimpleNamespace(uid=uid, procedure=procedure, procedure_version="1.0", state=state,
                           started_at=f"2026-12-{day:02d}T09:{day:02d}:00+00:00",
                           operator=operator, sample_count=n, outcome="completed")


RUNS = [run_of("R-20261214-0004", "verification", "finished PASS", 14, "Ada Lane", 480),
        run_of("R-20261214-0003", "multi-position", "finished", 14, "Ada Lane", 4920),
        run_of("R-20261213-0002", "azimuth-sweep", "aborted", 13, "B. Okafor", 1310),
        run_of("R-20261212-0001", "noise-check", "finished FAIL", 12, "[lab] tech", 100)]


def results_text() -> Any:
    auto = SimpleNamespace(
        method="auto", model="full", runtime_s=0.41, evaluations=1234,
        metrics={"field_error_rms_uT": 0.052, "field_error_max_uT": 0.171,
                 "dip_error_rms_deg": 0.011},
        observability={"identifiable": True, "rank": 12, "unobservable": []},
        K=[[1.0213, 0.0041, -0.0012], [0.0, 0.9874, 0.0032], [0.0, 0.0, 1.0051]],
        b=[2.314, -1.072, 0.508], notes=["robust re-weighting: 12 samples left out [x]"],
        warnings=[])
    check = SimpleNamespace(name="azimuth error", station="inc 45 az 90", value=0.123,
                            unit="deg", low=-0.5, high=0.5, verdict="pass")
    return render_results(RUNS[1], [auto], [check])


def test_run_screen(snap_compare: Any, tmp_path: Path) -> None:
    async def before(pilot: Any) -> None:
        fixed_run_state(pilot.app)
        await pilot.pause(0.3)  # a few ticks draw the panel, the bar and the plot

    assert snap_compare(app_at(tmp_path), terminal_size=SIZE, run_before=before)


def test_history_screen(snap_compare: Any, tmp_path: Path) -> None:
    async def before(pilot: Any) -> None:
        fixed_run_state(pilot.app)
        pilot.app.action_pane("history-pane")
        pilot.app.main("#history", HistoryTable).show_runs(RUNS)
        await pilot.pause(0.3)

    assert snap_compare(app_at(tmp_path), terminal_size=SIZE, run_before=before)


def test_results_screen(snap_compare: Any, tmp_path: Path) -> None:
    async def before(pilot: Any) -> None:
        fixed_run_state(pilot.app)
        pilot.app.action_pane("results-pane")
        pilot.app.main("#results", ResultsView).show(results_text())
        await pilot.pause(0.3)

    assert snap_compare(app_at(tmp_path), terminal_size=SIZE, run_before=before)


def test_start_confirmation(snap_compare: Any, tmp_path: Path) -> None:
    async def before(pilot: Any) -> None:
        fixed_run_state(pilot.app)
        pilot.app.push_screen(ConfirmScreen("Start multi-position (rate_deg_s=30)."))
        await pilot.pause(0.3)

    assert snap_compare(app_at(tmp_path), terminal_size=SIZE, run_before=before)
