"""Driving the console as a technician would, on the simulated bench in lock-step: an app
(ended after its test, whatever happened), waits on state, the form filled and started,
prompts answered.  ``no_bench_outlives_its_test`` is an autouse fixture: a test module
that makes apps imports it."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from textual.widgets import Button, Input

from bench.app.console.app import MagbenchConsole
from bench.app.console.dialogs import AskScreen, ConfirmScreen
from bench.config import BenchConfig, StoreConfig

FAST_SWEEP = {"magnet_positions": "1", "methods": "lm", "rate_deg_s": "30"}
WHOLE_SWEEP = {**FAST_SWEEP, "rate_deg_s": "60"}  # for a run to its end: a 7 s revolution


OPEN_APPS: list[MagbenchConsole] = []


def make_app(tmp_path: Path, **kwargs: Any) -> MagbenchConsole:
    config = kwargs.pop("config", None) or BenchConfig(
        store=StoreConfig(path=str(tmp_path / "s.sqlite")))
    app = MagbenchConsole(config, sim=kwargs.pop("sim", True), lockstep=True,
                          report_dir=tmp_path, **kwargs)
    OPEN_APPS.append(app)
    return app


@pytest.fixture(autouse=True)
def no_bench_outlives_its_test() -> Iterator[None]:
    """A test that fails or times out mid-run may leave its console's lock-step bench
    running, which would then take a core from every later test: end it here."""
    yield
    while OPEN_APPS:
        app = OPEN_APPS.pop()
        app.stop_signal.set()
        app.session.stop_all()
        app.session.close(timeout_s=30.0)


async def wait_for(pilot: Any, condition: Callable[[], object], timeout_s: float = 60.0
                   ) -> None:
    """Poll ``condition`` while the app runs; the timeout only turns a hang into a failure."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        await pilot.pause(0.02)


def scenario(coro: Callable[[], Any], timeout_s: float = 150.0) -> None:
    asyncio.run(asyncio.wait_for(coro(), timeout_s))  # a hang fails, it never blocks CI


async def start_sweep(pilot: Any, app: MagbenchConsole, **values: str) -> None:
    """Fill the form, press F5, confirm."""
    await wait_for(pilot, lambda: app.session.open)
    form = main(app, "#launcher")
    main(app, "#operator", Input).value = "Ada Lane"
    form.select("azimuth-sweep")
    await pilot.pause()
    for name, value in values.items():
        form.set_value(name, value)
    await pilot.press("f5")
    await wait_for(pilot, lambda: isinstance(app.screen, ConfirmScreen)
                   and bool(app.screen.query("#confirm")))
    app.screen.query_one("#confirm", Button).press()
    await wait_for(pilot, lambda: app.session.busy)


def main(app: MagbenchConsole, selector: str, expect: Any = None) -> Any:
    """A widget of the console's screen, also while a dialog is on top."""
    return app.main(selector, expect)


def dialog_open(app: MagbenchConsole) -> bool:
    return isinstance(app.screen, AskScreen) and bool(app.screen.query("#answer-0"))


async def answer(pilot: Any, app: MagbenchConsole) -> None:
    await wait_for(pilot, lambda: dialog_open(app))
    dialog = app.screen
    dialog.query_one("#answer-0", Button).press()
    await wait_for(pilot, lambda: app.screen is not dialog)
