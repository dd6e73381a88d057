"""The noise check on the simulated bench in lock-step: it passes on the simulator's MEMS
noise, and fails (stored `finished FAIL`) with a limit below it."""

from __future__ import annotations

from conftest import run


def test_noise_check_passes_at_the_simulated_noise_and_fails_below_it(bench, store):
    ok = run(bench, store, "noise-check", "samples=60")
    assert ok.status == "finished" and ok.verdict == "pass", ok.outcome
    noise = ok.results["noise_uT"]
    assert all(0.0 < v < 0.2 for v in noise)
    assert [m.verdict for m in store.measurements(ok.run)] == ["pass"] * 3

    strict = run(bench, store, "noise-check", "samples=60", f"limit_uT={min(noise) / 2:g}")
    assert strict.status == "finished" and strict.verdict == "fail"
    assert store.get_run(strict.run.uid).state == "finished FAIL"
