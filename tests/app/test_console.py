"""The console driven as a technician would, on the simulated bench in lock-step: the form,
the prompts, the progress, STOP ALL from a text field and from a dialog, a pulled sensor
cable, the layout at 80 × 24.  Waits are on state (with generous timeouts that only turn a
hang into a failure), never on sleeps; times compared are the bench clock's."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from helpers.console_pilot import (
    FAST_SWEEP,
    WHOLE_SWEEP,
    answer,
    dialog_open,
    main,
    make_app,
    no_bench_outlives_its_test,  # noqa: F401 (an autouse fixture: ends a bench left running)
    scenario,
    start_sweep,
    wait_for,
)
from textual.widgets import Input

from bench.app.console.app import MagbenchConsole
from bench.app.console.dialogs import AskScreen, CertificateScreen, ConfirmScreen
from bench.app.console.telemetry import POLL_S
from bench.config import BenchConfig, StoreConfig, TurntableConfig
from bench.run import records as rec
from bench.store import Store


def mid_revolution(app: MagbenchConsole) -> bool:
    bench = app.session.bench
    if bench is None:
        return False
    outer = bench.sim.motion.snapshot().outer
    sampling = app.telemetry.snapshot().sample is not None
    return outer.moving and abs(outer.rate_deg_s) > 1.0 and sampling


def stored_run(tmp_path: Path) -> Any:
    with Store.open(tmp_path / "s.sqlite") as store:
        return store.list_runs(1)[0]


@pytest.mark.slow
def test_a_sweep_launched_from_the_form_answers_its_prompts_and_the_bar_advances(
        tmp_path: Path) -> None:
    async def run() -> None:
        app = make_app(tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await start_sweep(pilot, app, **WHOLE_SWEEP)
            seen = []
            prompts = 0
            while app.last_summary is None:
                await wait_for(pilot, lambda: dialog_open(app) or app.last_summary is not None)
                seen.append(main(app, "#progress").progress)
                if app.last_summary is None:
                    await answer(pilot, app)
                    prompts += 1
            await wait_for(pilot, lambda: not main(app, "#start").disabled)
            await pilot.pause(0.2)
            seen.append(main(app, "#progress").progress)
            assert prompts == 2  # place the magnet, then take it away
            assert app.last_summary.status == "finished", app.last_summary.outcome
            assert seen == sorted(seen) and seen[0] < 50 and 50 in seen and seen[-1] == 100
            assert "finished" in str(main(app, "#message").render())
        run_ = stored_run(tmp_path)
        assert run_.status == "finished" and run_.operator == "Ada Lane"
        assert run_.parameters["rate_deg_s"] == 60.0

    scenario(run)


def message(app: Any) -> str:
    """The console's message line as shown."""
    return str(main(app, "#message").render())


@pytest.mark.slow
def test_the_form_refuses_a_bad_value_and_a_missing_operator_before_anything_moves(
        tmp_path: Path) -> None:
    async def run() -> None:
        app = make_app(tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            # the bench's "connected" line comes after the session is open: wait for it, or
            # it overwrites the refusal below
            await wait_for(pilot, lambda: app.session.open and "connected" in message(app))
            form = main(app, "#launcher")
            form.select("azimuth-sweep")
            await pilot.pause()
            await pilot.press("f5")
            await wait_for(pilot, lambda: "operator: type your name" in message(app))
            main(app, "#operator", Input).value = "Ada"
            form.set_value("rate_deg_s", "nan")
            await pilot.pause()
            assert main(app, "#param-rate_deg_s").has_class("-invalid")
            await pilot.press("f5")
            await wait_for(pilot, lambda: "rate_deg_s=nan: must be a finite number"
                           in message(app))
            assert not isinstance(app.screen, ConfirmScreen) and not app.session.busy
            assert not Path(tmp_path / "s.sqlite").exists() or not Store.open(
                tmp_path / "s.sqlite").list_runs(1)

    scenario(run)


class HoldAt:
    """A run-record subscriber that holds the acquisition's thread once ``n`` samples of
    ``segment`` were handed on: in lock-step the bench's time stands still there (mid-
    revolution) until ``release``, whatever the machine's load."""

    def __init__(self, segment: str = "rev 1", n: int = 40) -> None:
        self.segment, self.n, self.seen = segment, n, 0
        self.reached, self.released = threading.Event(), threading.Event()

    def __call__(self, record: Any) -> None:
        if isinstance(record, rec.SampleBatch) and not self.reached.is_set():
            self.seen += sum(s.segment == self.segment for s in record.samples)
            if self.seen >= self.n:
                self.reached.set()
                self.released.wait(60)

    def release(self) -> None:
        self.released.set()


async def stop_all_mid_revolution(tmp_path: Path, pilot: Any, app: MagbenchConsole,
                                  before: Callable[[], Any]) -> float:
    """Start a sweep, wait until the table turns with samples coming, run ``before`` (set
    the focus, open a dialog), press F9; returns the bench-clock time from STOP ALL to the
    first status poll that read the outer axis at rest."""
    polls: list[tuple[float, float, bool]] = []
    update = app.telemetry.update

    def logged(**fields: Any) -> None:
        update(**fields)
        if fields.get("table") is not None:
            polls.append((fields["table_t"], fields["table"].outer.rate_deg_s,
                          fields["table"].moving))
    app.telemetry.update = logged  # type: ignore[method-assign]
    await start_sweep(pilot, app, **FAST_SWEEP)
    await answer(pilot, app)  # the magnet is placed: the revolution starts
    hold = app.subscribers[0]
    await wait_for(pilot, hold.reached.is_set)
    assert mid_revolution(app)
    sim = app.session.bench.sim
    await before()
    await pilot.press("f9")
    hold.release()
    sent = app.stop_sent_at
    assert sent is not None
    said = str(main(app, "#message").render())
    assert "STOP ALL sent" in said or "aborted" in said, said  # the screen says so at once
    await wait_for(pilot, lambda: app.last_summary is not None)

    def at_rest() -> bool:  # read from the simulator itself
        snap = sim.motion.snapshot()
        return snap.outer.rate_deg_s == 0.0 and not snap.outer.moving and \
            not snap.inner.moving
    await wait_for(pilot, at_rest)
    assert app.last_summary.status == "aborted"
    assert "operator abort" in app.last_summary.outcome
    await wait_for(pilot, lambda: "aborted" in str(main(app, "#message").render()))

    def polls_at_rest() -> list[float]:  # the console's own polls (5 Hz of bench time)
        return [t for t, rate, moving in polls if t >= sent and rate == 0 and not moving]
    # the poller is a background thread of the lock-step clock: once the run has ended it
    # keeps the wall clock's pace, so its first poll at rest may still be on its way
    await wait_for(pilot, polls_at_rest)
    at_rest = polls_at_rest()[0]
    run_ = stored_run(tmp_path)
    assert run_.status == "aborted"
    return at_rest - sent


@pytest.mark.slow
def test_stop_all_from_a_text_field_stops_the_table_and_aborts_the_run(tmp_path: Path
                                                                        ) -> None:
    async def run() -> None:
        app = make_app(tmp_path, subscribers=[HoldAt()])
        async with app.run_test(size=(80, 24)) as pilot:
            async def focus_text() -> None:
                field = main(app, "#param-seed", Input)
                field.focus()
                await pilot.pause()
                assert app.focused is field

            latency = await stop_all_mid_revolution(tmp_path, pilot, app, focus_text)
            assert main(app, "#param-seed", Input).value == ""  # F9 was not typed
            assert latency <= 1.0, latency  # 30°/s at 60°/s² stops in 0.5 s

    scenario(run)


@pytest.mark.slow
def test_stop_all_with_a_dialog_open_stops_the_table_and_aborts_the_run(tmp_path: Path
                                                                         ) -> None:
    async def run() -> None:
        app = make_app(tmp_path, subscribers=[HoldAt()])
        async with app.run_test(size=(80, 24)) as pilot:
            async def open_dialog() -> None:
                app.push_screen(CertificateScreen("R-test"))
                await wait_for(pilot, lambda: bool(app.screen.query("#customer")))
                app.screen.query_one("#customer", Input).focus()
                await pilot.pause()

            latency = await stop_all_mid_revolution(tmp_path, pilot, app, open_dialog)
            assert latency <= 1.0, latency
            assert isinstance(app.screen, CertificateScreen)  # not the run's: it stays
            assert app.screen.query_one("#customer", Input).value == ""

    scenario(run)


@pytest.mark.slow
def test_stop_all_while_a_question_is_open_closes_it_and_aborts(tmp_path: Path) -> None:
    async def run() -> None:
        app = make_app(tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await start_sweep(pilot, app, **FAST_SWEEP)
            await wait_for(pilot, lambda: dialog_open(app))
            await pilot.press("f9")
            await wait_for(pilot, lambda: app.last_summary is not None)
            assert app.last_summary.status == "aborted"
            await wait_for(pilot, lambda: not isinstance(app.screen, AskScreen))
            assert "stop failed" not in "\n".join(
                e.message for e in Store.open(tmp_path / "s.sqlite").events(
                    app.last_summary.run))

    scenario(run)


@pytest.mark.slow
def test_a_pulled_sensor_cable_shows_link_lost_within_a_second(tmp_path: Path) -> None:
    async def run() -> None:
        hold = HoldAt()
        app = make_app(tmp_path, subscribers=[hold])
        async with app.run_test(size=(80, 24)) as pilot:
            await start_sweep(pilot, app, **FAST_SWEEP)
            await answer(pilot, app)
            await wait_for(pilot, hold.reached.is_set)
            bench = app.session.bench
            bench.sim.sensor.unplug()
            hold.release()
            await wait_for(pilot, lambda: bench.sensor.link_lost)
            lost_at = bench.clock.now()  # the driver knows: from here the panel must say it
            await wait_for(pilot, lambda: "SUB   LINK LOST" in str(
                main(app, "#status-panel").render()))
            seen_at = app.telemetry.snapshot().sensor_lost_since  # the poll the panel drew
            assert seen_at is not None and seen_at - lost_at <= 1.0
            await wait_for(pilot, lambda: app.last_summary is not None)
            assert app.last_summary.status == "failed"
            assert "lost link" in app.last_summary.outcome
            assert not bench.sim.motion.snapshot().outer.moving

    scenario(run)


# slow: the session's opening and 4 s of bench time, which an idle lock-step bench keeps at
# the wall clock's pace while the screen redraws at 10 Hz: 1.5-2.5 CPU-s by the machine
@pytest.mark.slow
def test_the_status_panel_polls_at_5_hz_of_bench_time(tmp_path: Path) -> None:
    async def run() -> None:
        app = make_app(tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await wait_for(pilot, lambda: app.telemetry.snapshot().polls >= 20)
            s = app.telemetry.snapshot()
            assert s.table_t is not None and s.link_t is not None
            rate = (s.polls - 1) / s.now  # the first poll is at the session's start
            assert rate >= 1 / POLL_S * 0.95, rate
            def panel_shows_all() -> bool:  # one redraw with all three (each is re-read)
                panel = str(main(app, "#status-panel").render())
                return all(w in panel for w in ("TABLE ok", "e-stop ok", "SN SIM-"))
            await wait_for(pilot, panel_shows_all)

    scenario(run)


@pytest.mark.parametrize("pane", ["run-pane", "history-pane", "results-pane"])
def test_at_80_by_24_every_pane_shows_start_progress_status_and_stop_all(
        tmp_path: Path, pane: str) -> None:
    async def run() -> None:
        app = make_app(tmp_path, autostart=False)
        async with app.run_test(size=(80, 24)) as pilot:
            app.action_pane(pane)
            await pilot.pause()
            screen = app.screen.region
            for selector in ("#status-panel", "#start", "#progress", "#stop-all",
                             "#message", f"#{pane}"):
                region = app.query_one(selector).region
                assert region.area > 0 and screen.contains_region(region), selector
            footer = app.screen.query_one("Footer")
            assert screen.contains_region(footer.region)
            keys = [b.description for _, b, *_ in app.active_bindings.values()]
            assert "STOP ALL" in keys and "Start" in keys
            for widget in app.screen.query("*"):
                assert not widget.show_horizontal_scrollbar, widget

    scenario(run, 60)


def test_hardware_errors_are_shown_whole_with_their_brackets(tmp_path: Path) -> None:
    async def run() -> None:
        config = BenchConfig(store=StoreConfig(path=str(tmp_path / "s.sqlite")),
                             turntable=TurntableConfig(transport="tcp", host="127.0.0.1",
                                                       port=9, timeout_s=0.2, retries=0))
        app = MagbenchConsole(config, sim=False)
        async with app.run_test(size=(80, 24)) as pilot:
            await wait_for(pilot, lambda: app.session.ready.is_set())
            await pilot.pause(0.3)
            text = str(main(app, "#message").render())
            assert "cannot open the bench: turntable at" in text
            assert "[turntable] in the configuration" in text

    scenario(run, 60)


def test_a_refused_value_stays_readable_in_its_focused_field(tmp_path: Path) -> None:
    """Textual's own style for a focused invalid Input (a tall border) hid the text of a
    one-line field: seen under tmux, the form's style now wins."""
    async def run() -> None:
        app = make_app(tmp_path, autostart=False)
        async with app.run_test(size=(80, 24)) as pilot:
            form = main(app, "#launcher")
            form.select("azimuth-sweep")
            await pilot.pause()
            field = main(app, "#param-magnet_positions", Input)
            field.focus()
            form.set_value("magnet_positions", "30")
            await pilot.pause()
            assert field.has_class("-invalid") and app.focused is field
            assert field.region.height == 1 and field.styles.border_top[0] in ("", "none")
            assert "30" in str(field.render_line(0).text)

    scenario(run, 60)
