"""``magbench console``: the technicians' console.

Every screen has the status panel on top, then Start, the progress bar and STOP ALL on one
line, a message line, the pane (run, history or results) and the footer.  The console owns
the bench session (``session.BenchSession``): the status panel reads the same device
connections the runs use.  STOP ALL (F9) is a priority binding of the app, so neither a text
field nor a dialog can take the key: it sends the turntable's stop-all from the console's
own thread at once, then sets the run's stop signal (the engine records it aborted) and
closes any open question.  It is a software stop: the hardware e-stop is the safety
function, and the panel shows its input.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import signal
import threading
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import (
    Button,
    ContentSwitcher,
    DataTable,
    Footer,
    Input,
    RichLog,
    Static,
)

from bench.app.bench_factory import SIM_SPEED, BenchHandles, sim_operator
from bench.app.console.bench_session import BenchSession
from bench.app.console.dialogs import (
    AskScreen,
    CertificateScreen,
    ConfirmScreen,
    ConsoleOperator,
)
from bench.app.console.history import (
    HistoryTable,
    ResultsView,
    load_results,
    load_runs,
    write_report,
)
from bench.app.console.launcher import LauncherForm
from bench.app.console.live_plot import LivePlot, PlotFeed
from bench.app.console.progress import ProgressModel, ProgressPanel
from bench.app.console.status_panel import StatusPanel
from bench.app.console.telemetry import Telemetry, sample_tap
from bench.app.runner import execute_on
from bench.config import BenchConfig
from bench.errors import UserInputError
from bench.integrity.chain import Sealer
from bench.outcomes import RunStatus, Verdict
from bench.run import records as rec
from bench.run.engine import RunSummary
from bench.store import Store
from procedures import registry

TICK_S = 0.1  # the status panel and the progress redraw at 10 Hz (the panel asks >= 5)
PLOT_TICK_S = 0.5


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class MagbenchConsole(App):
    TITLE = "magbench"
    CSS = """
    #controls { height: 1; }
    #controls Button { height: 1; border: none; min-width: 12; margin: 0 1 0 0; }
    #start { width: 13; }
    #stop-all { width: 14; margin: 0 0 0 1; text-style: bold; }
    #message { height: auto; max-height: 4; }
    #main { height: 1fr; }
    #run-pane { height: 1fr; }
    #run-right { width: 1fr; }
    #log { height: 5; }
    """
    BINDINGS = [
        Binding("f9", "stop_all", "STOP ALL", priority=True, key_display="F9"),
        Binding("f5", "start", "Start", key_display="F5"),
        Binding("f2", "pane('run-pane')", "Run", key_display="F2"),
        Binding("f3", "pane('history-pane')", "History", key_display="F3"),
        Binding("f4", "pane('results-pane')", "Results", key_display="F4"),
    ]

    def __init__(self, config: BenchConfig | None = None, sim: bool = True,
                 speed: float = SIM_SPEED, lockstep: bool = False,
                 autostart: bool = True, report_dir: Path | None = None,
                 subscribers: Sequence[rec.Subscriber] = (),
                 sealer: Sealer | None = None) -> None:
        """``subscribers`` get every run's records too (a test holds a run at a point);
        ``sealer`` (the bench key) seals every run at its end."""
        super().__init__()
        self.subscribers = list(subscribers)
        self.sealer = sealer
        self.config = config or BenchConfig()
        self.procedures = registry()
        self.telemetry = Telemetry()
        self.session = BenchSession(self.config, sim=sim, speed=speed, lockstep=lockstep,
                                    telemetry=self.telemetry)
        self.autostart = autostart
        self.report_dir = report_dir or Path.cwd()
        self.stop_signal = threading.Event()
        # the simulator runs ``speed`` times faster than the host's (wall) clock, except in
        # lock-step, where they share one clock: the plan's device seconds become the host's
        self.progress = ProgressModel(speed=speed if sim and not lockstep else 1.0)
        self.plot_feed = PlotFeed()
        self.last_summary: RunSummary | None = None
        self.stop_sent_at: float | None = None  # bench clock time of the last STOP ALL
        self.selected_run: str | None = None
        self._log_lines: deque[str] = deque(maxlen=500)
        self._ui_calls: deque[tuple[Any, tuple[Any, ...]]] = deque()
        self._message = Text("opening the bench …")
        self._quit_after_run = False
        self._session_reported = False
        self.terminated = False  # ended by SIGTERM: the CLI exits 143

    # --- layout ------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield StatusPanel(id="status-panel")
        with Horizontal(id="controls"):
            yield Button("F5 Start", id="start", variant="success")
            yield ProgressPanel(id="progress-panel")
            yield Button("F9 STOP ALL", id="stop-all", variant="error")
        yield Static("", id="message", markup=False)
        with ContentSwitcher(initial="run-pane", id="main"):
            with Horizontal(id="run-pane"):
                yield LauncherForm(self.procedures, id="launcher")
                with Vertical(id="run-right"):
                    yield LivePlot(self.plot_feed, id="plot")
                    yield RichLog(id="log", wrap=True, markup=False, max_lines=500)
            with Vertical(id="history-pane"):
                yield HistoryTable(id="history")
            with Vertical(id="results-pane"):
                yield ResultsView(id="results")
        yield Footer()

    def on_mount(self) -> None:
        for button in self.main("#controls").query(Button):
            button.can_focus = False  # F5 and F9 are the keys; Tab stays in the form
        if self.autostart:
            self.session.start()
        self.set_interval(TICK_S, self._tick)
        self.set_interval(PLOT_TICK_S, self._plot_tick)
        self.main("#results", ResultsView).show(Text("pick a run in History (F3) and "
                                                          "press Enter"))
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            # SIGTERM (a service stop, a closed session) is Quit: abort the run, then exit
            asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, self.terminate)
        self.main("#operator").focus()

    def main(self, selector: Any, expect: Any = None) -> Any:
        """A widget of the console's own screen (``App.query_one`` looks at the top one,
        which is a dialog while one is open)."""
        return self.screen_stack[0].query_one(selector, expect)

    def terminate(self) -> None:
        self.terminated = True
        self.action_quit()

    # --- the tick: everything live is drawn from the models here --------------------------
    def _tick(self) -> None:
        if not self.screen_stack or not self.screen_stack[0].query("#status-panel"):
            return  # starting up or closing: nothing to draw on
        while self._ui_calls:
            fn, args = self._ui_calls.popleft()
            fn(*args)
        now = self.session.now()
        self.main(StatusPanel).show(self.telemetry.snapshot(), now)
        self.main(ProgressPanel).show(self.progress.state, now, self.progress.wall())
        self._report_session()
        log = self.main("#log", RichLog)
        while self._log_lines:
            log.write(Text(self._log_lines.popleft()))
        self.main("#message", Static).update(self._message)
        self.main("#start", Button).disabled = self.session.busy

    def _plot_tick(self) -> None:
        if self.screen_stack:
            for plot in self.screen_stack[0].query(LivePlot):
                plot.refresh_from_feed()

    def _report_session(self) -> None:
        if self._session_reported or not self.session.ready.is_set():
            return
        self._session_reported = True
        if self.session.error is not None:
            self.say(f"cannot open the bench: {self.session.error}", "bold red")
            self._log_lines.append(f"cannot open the bench: {self.session.error}")
        else:
            where = "simulated bench" if self.session.sim else "bench hardware"
            self.say(f"{where} connected; fill the form and press F5 to start")
        self._log_lines.extend(self.session.notes)

    def say(self, text: str, style: str = "") -> None:
        """The message line (whole, wrapped over up to four lines)."""
        self._message = Text(text, style=style)
        with contextlib.suppress(Exception):
            self.main("#message", Static).update(self._message)

    # --- actions ---------------------------------------------------------------------------
    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "start":
            self.action_start()
        elif event.button.id == "stop-all":
            self.action_stop_all()

    def action_pane(self, pane: str) -> None:
        self.main("#main", ContentSwitcher).current = pane
        if pane == "history-pane":
            self._refresh_history()
            self.main("#history", HistoryTable).focus()
        elif pane == "results-pane":
            self.main("#results", ResultsView).focus()
        else:
            self.main("#procedures").focus()

    def action_start(self) -> None:
        if self.session.busy:
            self.say("a run is going on: STOP ALL (F9) ends it")
            return
        if not self.session.open:
            if self.session.ready.is_set():  # it failed or closed: try again
                self._session_reported = False
                self.say("opening the bench again …")
                self.session.start()
            else:
                self.say("the bench is still opening …")
            return
        try:
            procedure, params, operator = self.main(LauncherForm).resolve()
        except UserInputError as exc:
            self.say(f"cannot start: {exc}", "bold red")
            return

        def confirmed(ok: bool | None) -> None:
            if ok:
                self._launch(procedure, params, operator)
            else:
                self.say("not started")

        given = ", ".join(self.main(LauncherForm).overrides()) or "defaults"
        self.push_screen(ConfirmScreen(f"Start {procedure.name} ({given})."), confirmed)

    def _launch(self, procedure: Any, params: dict[str, Any], operator: str) -> None:
        self.stop_signal.clear()
        self.stop_sent_at = None
        self.last_summary = None
        stop = self.stop_signal

        def job(bench: BenchHandles, store: Store) -> None:
            self._run_job(bench, store, procedure, params, operator, stop)

        if self.session.submit(job):
            self.say(f"running {procedure.name} — F9 stops the table at any time")
            self.main("#start", Button).disabled = True
        else:
            self.say("the bench is busy or not open")

    def action_stop_all(self) -> None:
        """Stop the table first, from this thread, then abort the run."""
        error = self.session.stop_all()
        self.stop_sent_at = self.session.now()
        running = self.session.busy
        self.stop_signal.set()
        for screen in list(self.screen_stack):
            if isinstance(screen, AskScreen | ConfirmScreen):
                screen.dismiss(None)
        if error is not None:
            self.say(f"STOP ALL: the stop command failed ({error}); the device watchdog "
                     "stops the table within its timeout — use the hardware e-stop",
                     "bold white on red")
        else:
            self.say("STOP ALL sent: table stopping" +
                     ("; aborting the run …" if running else ""), "bold white on red")
        self._log_lines.append("STOP ALL sent" + (f" (failed: {error})" if error else ""))

    def action_quit(self) -> None:
        if self.session.busy:
            self._quit_after_run = True
            self.action_stop_all()
        else:
            self.exit()

    def on_unmount(self) -> None:
        """Closing the console ends a run still going and stops the table."""
        self.stop_signal.set()
        self.session.stop_all()
        self.session.close()

    # --- the run (session thread) -----------------------------------------------------------
    def _run_job(self, bench: BenchHandles, store: Store, procedure: Any,
                 params: dict[str, Any], operator: str, stop: threading.Event) -> None:
        effects = sim_operator(bench.sim) if bench.sim is not None else None
        try:
            if getattr(bench.sensor, "link_lost", False):
                bench.sensor.reconnect()
            summary = execute_on(
                bench, procedure, params, store, self.config.reference_field(),
                ConsoleOperator(self, effects, stop), operator, self._progress_line,
                stop=stop, subscribers=[self.progress, sample_tap(self.telemetry),
                                        self.plot_feed, self._event_line,
                                        *self.subscribers], sealer=self.sealer)
            self.last_summary = summary
            verdict = f" {summary.verdict.upper()}" if summary.verdict != Verdict.NONE else ""
            style = "" if summary.status == RunStatus.FINISHED else "bold white on red"
            self._from_worker(self.say, f"run {summary.run.uid}: {summary.status}{verdict} "
                              f"— {summary.outcome}", style)
            self.selected_run = summary.run.uid
        except Exception as exc:  # a device that did not answer, a full disk: one line
            self._from_worker(self.say, f"cannot run: {one_line(exc)}", "bold red")
        finally:
            self._from_worker(self._run_ended)

    def _from_worker(self, fn: Any, *args: Any) -> None:
        """Queue ``fn(*args)`` for the UI thread's next tick: never blocks, so a run ending
        while the console closes cannot wait on a UI that is gone."""
        self._ui_calls.append((fn, args))

    def _progress_line(self, message: str, fraction: float | None) -> None:
        done = "" if fraction is None else f"{100 * fraction:3.0f}% "
        self._log_lines.append(f"{done}{message}")

    def _event_line(self, record: rec.Record) -> None:
        match record:
            case rec.Prompted(message=message):
                self._log_lines.append(f"asked: {message}")
            case rec.Faulted(step=step, message=message):
                self._log_lines.append(f"FAULT in {step}: {message}")
            case rec.MeasurementTaken(name=n, value=v, unit=u, verdict=verdict):
                self._log_lines.append(f"{n} = {v:.4g} {u}: {verdict}")
            case rec.RunEnded(status=status, outcome=outcome):
                self._log_lines.append(f"run {status}: {outcome}")

    def _run_ended(self) -> None:
        self.main("#start", Button).disabled = False
        self._refresh_history()
        if self._quit_after_run:
            self.exit()

    # --- history and results ------------------------------------------------------------
    def _refresh_history(self) -> None:
        try:
            runs = load_runs(Path(self.config.store.path))
        except Exception as exc:
            self.say(f"cannot read the store: {one_line(exc)}", "bold red")
            return
        self.main("#history", HistoryTable).show_runs(runs)

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        uid = event.row_key.value
        if uid is not None:
            self.show_results(str(uid))

    def show_results(self, uid: str) -> None:
        try:
            _, text = load_results(Path(self.config.store.path), uid)
        except Exception as exc:
            self.say(f"cannot show {uid}: {one_line(exc)}", "bold red")
            return
        self.selected_run = uid
        self.main("#results", ResultsView).show(text)
        self.action_pane("results-pane")

    def on_key(self, event: Any) -> None:
        """w, c, l and r act on the run shown in Results (only there: elsewhere they are
        text)."""
        if self.main("#main", ContentSwitcher).current != "results-pane" or \
                self.screen is not self.screen_stack[0]:
            return
        actions = {"w": self.action_write_report, "c": self.action_certificate,
                   "l": self.action_tool_load, "r": self.action_tool_read}
        if event.key in actions:
            actions[event.key]()

    # --- the calibration in the sub (tool_commands: the CLI's own code) -----------------------
    def action_tool_load(self) -> None:
        """``magbench tool load`` of the run shown, after a confirmation, on the session's
        bench; the operator is the Run form's."""
        uid = self.selected_run
        if uid is None:
            return
        operator = self.main("#operator", Input).value.strip()
        if not operator:
            self.say("tool load: type your name in the Run form (F2) first: the tool-load "
                     "run names its operator", "bold red")
            return

        def confirmed(ok: bool | None) -> None:
            if ok:
                self._submit_tool_job("tool load", lambda b, s: self._tool_load(b, s, uid,
                                                                               operator))
            else:
                self.say("not loaded")

        self.push_screen(ConfirmScreen(f"Load calibration {uid} into the sensor sub."),
                         confirmed)

    def action_tool_read(self) -> None:
        self._submit_tool_job("tool read", lambda bench, store: self._tool_read(bench))

    def _submit_tool_job(self, label: str, job: Any) -> None:
        if not self.session.submit(lambda b, s: self._tool_job(label, job, b, s)):
            self.say(f"{label}: the bench is busy or not open", "bold red")
            return
        self.main("#start", Button).disabled = True
        self.say(f"{label} …")

    def _tool_job(self, label: str, job: Any, bench: BenchHandles, store: Store) -> None:
        """Session thread: the job's line, or its refusal as one line."""
        try:
            text, style = job(bench, store)
        except Exception as exc:
            text, style = f"{label}: {one_line(exc)}", "bold red"
        self._from_worker(self.say, text, style)
        self._from_worker(self._run_ended)

    def _tool_load(self, bench: BenchHandles, store: Store, uid: str,
                   operator: str) -> tuple[str, str]:
        from bench.app import tool_commands as tc

        block = tc.block_from_source(store, uid)
        summary = tc.load_into(bench, store, block, uid, operator, sealer=self.sealer,
                               subscribers=[self._event_line])
        self.last_summary = summary
        return tc.load_line(block, summary), "" if tc.loaded(summary) else "bold white on red"

    def _tool_read(self, bench: BenchHandles) -> tuple[str, str]:
        from bench.app import tool_commands as tc

        text, invalid = tc.read_block(bench.sensor)
        lines = text.splitlines()
        self._log_lines.extend(lines)  # K, b and their hex: the message line holds four
        more = " (the block's K and b in the log, F2)" if len(lines) > 1 else ""
        return lines[0] + more, "bold red" if invalid else ""

    def action_write_report(self) -> None:
        if self.selected_run is None:
            return
        try:
            out = write_report(Path(self.config.store.path), self.selected_run,
                               self.report_dir)
        except Exception as exc:
            self.say(f"report: {one_line(exc)}", "bold red")
            return
        self.say(f"report written: {out}")

    def action_certificate(self) -> None:
        uid = self.selected_run
        if uid is None:
            return

        def issue(answer: dict | None) -> None:
            if answer:
                self._issue_certificate(uid, answer)

        self.push_screen(CertificateScreen(uid), issue)

    def _issue_certificate(self, uid: str, answer: dict) -> None:
        try:
            from bench.app.certificate_commands import issue
            try:
                received = dt.date.fromisoformat(answer["received"])
            except ValueError:
                raise UserInputError(f"received {answer['received']!r}: write the date as "
                                     "YYYY-MM-DD") from None
            with Store.open(self.config.store.path) as store:
                cert, files = issue(store, self.config, uid, customer=answer["customer"],
                                    received=received, as_found=None, out=self.report_dir)
        except Exception as exc:
            self.say(f"certificate: {one_line(exc)}", "bold red")
            return
        self.say(f"certificate {cert.number} written: "
                 + ", ".join(str(p) for p in files.values()))
        self.show_results(uid)
