"""A run started from the console is sealed by the bench key the console was given (else it
could never be approved)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.console_pilot import (
    WHOLE_SWEEP,
    answer,
    dialog_open,
    make_app,
    no_bench_outlives_its_test,  # noqa: F401 (an autouse fixture: ends a bench left running)
    scenario,
    start_sweep,
    wait_for,
)

from bench.integrity.keys import KeyStore
from bench.integrity.verification import verify_run
from bench.store import Store


@pytest.mark.slow
def test_a_console_run_is_sealed_by_the_bench_key(tmp_path: Path) -> None:
    keys = KeyStore(tmp_path / "keys")
    keys.init_lab("ca-secret", "Lab", "bench-9", "bench-secret")

    async def run() -> None:
        app = make_app(tmp_path, sealer=keys.bench_signer("bench-secret"))
        async with app.run_test(size=(80, 24)) as pilot:
            await start_sweep(pilot, app, **WHOLE_SWEEP)
            while app.last_summary is None:
                await wait_for(pilot, lambda: dialog_open(app) or app.last_summary is not None)
                if app.last_summary is None:
                    await answer(pilot, app)
            assert app.last_summary.status == "finished", app.last_summary.outcome

    scenario(run)
    with Store.open(tmp_path / "s.sqlite") as store:
        run_ = store.list_runs(1)[0]
        status = verify_run(store, run_, keys.trust_at)
    assert status.ok and status.describe() == "chain intact, sealed by bench-9"
