"""The operator channel answered in the console: each ask is a modal dialog.

Procedures run in the session's thread; an ask pushes a dialog onto the app from that
thread and waits for the answer.  STOP ALL is the app's priority binding, so it reaches the
app with a dialog open; the app then closes the dialog and the waiting ask raises
``OperatorAbort``.  On the simulated bench the simulator's own operator effects (moving
the magnet, re-clamping) are applied once the person has answered.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Footer, Input, Label, Static

from bench.app.answerers import AutoOperator
from bench.run.operator import OperatorAbort

ABORT = "abort"
CONFIRM_TEXT = ("Before the table moves: is the sub clamped, its cable free, and is "
                "everyone clear of the table?")

# the app's F9 is a priority binding and works in a dialog, but a modal screen's footer
# lists only its own bindings: each dialog repeats it, so STOP ALL is labelled at all times
STOP_ALL = Binding("f9", "app.stop_all", "STOP ALL", priority=True, key_display="F9")

_DIALOG_CSS = """
{name} {{ align: center bottom; background: $background 40%; }}
{name} > Vertical {{ width: 76; max-width: 100%; height: auto; max-height: 16;
                    border: thick $accent; padding: 0 1; background: $surface;
                    margin-bottom: 1; }}
{name} Horizontal {{ height: auto; }}
{name} Button {{ margin-right: 1; min-width: 8; }}
"""


class AskScreen(ModalScreen[str]):
    """A question with one button per answer, and Abort; docked low, so the status panel
    and the progress stay in sight above it."""

    DEFAULT_CSS = _DIALOG_CSS.format(name="AskScreen")
    BINDINGS = [STOP_ALL]

    def __init__(self, message: str, answers: Sequence[str]) -> None:
        super().__init__()
        self.message, self.answers = message, list(answers)

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text(self.message), id="question", markup=False)
            with Horizontal():
                for i, answer in enumerate(self.answers):
                    yield Button(Text(answer), id=f"answer-{i}", variant="primary")
                yield Button("Abort run", id="abort", variant="error")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#answer-0", Button).focus()  # Enter answers, it never aborts

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "abort":
            self.dismiss(ABORT)
        else:
            self.dismiss(self.answers[int(str(event.button.id).split("-")[1])])


class ConfirmScreen(ModalScreen[bool]):
    """The confirmation before the first motion; Cancel has the focus."""

    DEFAULT_CSS = _DIALOG_CSS.format(name="ConfirmScreen")
    BINDINGS = [STOP_ALL, Binding("escape", "cancel", "Cancel")]

    def __init__(self, what: str) -> None:
        super().__init__()
        self.what = what

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text(f"{self.what}\n{CONFIRM_TEXT}"), markup=False)
            with Horizontal():
                yield Button("Cancel", id="cancel")
                yield Button("Clamped, clear: start", id="confirm", variant="warning")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#cancel", Button).focus()

    def action_cancel(self) -> None:
        self.dismiss(False)

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "confirm")


class CertificateScreen(ModalScreen[dict | None]):
    """Customer and date of receipt for ``certificate issue``."""

    DEFAULT_CSS = _DIALOG_CSS.format(name="CertificateScreen") + """
    CertificateScreen Input { width: 1fr; }
    CertificateScreen Label { width: 18; }
    """
    BINDINGS = [STOP_ALL, Binding("escape", "cancel", "Cancel")]

    def __init__(self, uid: str) -> None:
        super().__init__()
        self.uid = uid

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text(f"Certificate for {self.uid}"), markup=False)
            with Horizontal():
                yield Label("customer")
                yield Input(id="customer")
            with Horizontal():
                yield Label("received (date)")
                yield Input(placeholder="YYYY-MM-DD", id="received")
            with Horizontal():
                yield Button("Cancel", id="cancel")
                yield Button("Issue", id="issue", variant="primary")
        yield Footer()

    def action_cancel(self) -> None:
        self.dismiss(None)

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id != "issue":
            self.dismiss(None)
            return
        self.dismiss({"customer": self.query_one("#customer", Input).value,
                      "received": self.query_one("#received", Input).value.strip()})


class ConsoleOperator:
    def __init__(self, app: App, effects: AutoOperator | None = None,
                 stop: threading.Event | None = None) -> None:
        self.app, self.effects = app, effects
        self.stop = stop or threading.Event()  # set by STOP ALL or when the console closes

    def _ask(self, message: str, answers: Sequence[str]) -> str:
        done = threading.Event()
        box: dict[str, str] = {}

        def answered(answer: str | None) -> None:
            box["answer"] = answer or ABORT
            done.set()

        if self.stop.is_set():
            raise OperatorAbort("the console stopped the run")
        screen = AskScreen(message, answers)
        self._post(self.app.push_screen, screen, answered)
        while not done.wait(0.05):
            if self.stop.is_set():  # STOP ALL or the console closed: nobody will answer
                self._close(screen)
                raise OperatorAbort("the console stopped the run while a question was open")
        if box["answer"] == ABORT:
            raise OperatorAbort("aborted at a prompt in the console")
        return box["answer"]

    def _close(self, screen: AskScreen) -> None:
        def close() -> None:
            if screen.is_attached and screen in self.app.screen_stack:
                screen.dismiss(ABORT)
        self._post(close)

    def _post(self, fn: Any, *args: Any) -> None:
        """To the UI thread without blocking (the console's ``_from_worker`` queue when
        there is one), so a closing console never leaves the run waiting on it."""
        post = getattr(self.app, "_from_worker", None)
        if post is not None:
            post(fn, *args)
        else:
            with contextlib.suppress(RuntimeError):  # the app is gone already
                self.app.call_from_thread(fn, *args)

    def prompt(self, message: str, kind: str = "info", data: Mapping[str, Any] | None = None
               ) -> None:
        self._ask(message, ["Done"])
        if self.effects is not None:
            self.effects.prompt(message, kind, data)

    def choose(self, message: str, options: Sequence[str], kind: str = "choose",
               data: Mapping[str, Any] | None = None) -> str:
        answer = self._ask(message, options)
        if self.effects is not None:  # e.g. the simulated technician clears a fault
            self.effects.choose(message, [answer], kind, data)
        return answer
