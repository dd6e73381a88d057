"""The console offers ``tool load`` and ``tool read`` on a calibration in Results (issue 23),
through the CLI's own code (``bench.app.tool_commands``): the same lines, the same
refusals as one line.  Driven with Textual's pilot on the simulated bench in lock-step."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from helpers.console_pilot import make_app, no_bench_outlives_its_test, scenario, wait_for  # noqa: F401
from textual.widgets import Button, Input

from bench.app import cli
from bench.app.console.dialogs import ConfirmScreen

SHORT_CALIBRATION = ["--set", "tilts_deg=0,90", "--set", "reclamp_rolls_deg=90", "--set",
                     "reclamp_tilts_deg=45", "--set", "rate_deg_s=120"]


def message(app: Any) -> str:
    return app._message.plain


async def press_in_results(pilot: Any, app: Any, uid: str, key: str) -> None:
    app.show_results(uid)
    await pilot.pause()
    before = message(app)
    await pilot.press(key)
    if key == "l" and app.main("#operator", Input).value:
        await wait_for(pilot, lambda: isinstance(app.screen, ConfirmScreen)
                       and bool(app.screen.query("#confirm")))
        app.screen.query_one("#confirm", Button).press()
    await wait_for(pilot, lambda: message(app) != before and not message(app).endswith("…")
                   and not app.session.busy)


@pytest.mark.slow
def test_results_offers_tool_load_and_read_through_the_cli_code(tmp_path: Path,
                                                                capsys) -> None:
    store = tmp_path / "s.sqlite"
    config = tmp_path / "bench.toml"
    config.write_text(f'[store]\npath = "{store}"\n')
    assert cli.main(["run", "multi-position", "--sim", "--lockstep", "--config", str(config),
                     "--operator", "t", *SHORT_CALIBRATION]) == 0
    calibration = re.search(r"run (R-\d{8}-\d{4}): finished", capsys.readouterr().out)[1]

    async def run() -> None:
        app = make_app(tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await wait_for(pilot, lambda: app.session.open)
            await press_in_results(pilot, app, calibration, "r")
            assert message(app) == "sub SIM-000000: no calibration block (none was ever " \
                                   "committed)"
            await press_in_results(pilot, app, calibration, "l")  # no operator yet
            assert message(app).startswith("tool load: type your name in the Run form")
            app.main("#operator", Input).value = "Ada Lane"
            await press_in_results(pilot, app, calibration, "l")
            loaded = message(app)
            assert loaded.startswith(f"loaded calibration {calibration} into sub "
                                     "SIM-000000: block CRC-32 ")
            assert "read back bit for bit; run " in loaded
            crc = re.search(r"CRC-32 ([0-9A-F]{8})", loaded)[1]
            load_run = re.search(r"; run (R-\d{8}-\d{4})$", loaded)[1]
            await press_in_results(pilot, app, calibration, "r")
            assert message(app) == f"sub SIM-000000: calibration block CRC-32 {crc} (the " \
                                   "block's K and b in the log, F2)"
            await press_in_results(pilot, app, load_run, "l")  # not a calibration
            refused = message(app)
            assert not app.main("#start", Button).disabled
            return refused, load_run

    refused, load_run = asyncio_result(run)
    assert cli.main(["tool", "load", load_run, "--operator", "t", "--sim", "--config",
                     str(config)]) == 2
    err = capsys.readouterr().err.strip()
    assert refused == "tool load: " + err.removeprefix("magbench: error: ")  # the CLI's line
    assert "tool-load run" in refused and "\n" not in refused


def asyncio_result(coro: Any) -> Any:
    box: list[Any] = []

    async def keep() -> None:
        box.append(await coro())

    scenario(keep)
    return box[0]
