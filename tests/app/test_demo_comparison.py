"""The demo's method comparison (issue 20, slow): the demo's own azimuth sweep on the
lock-step bench, every method within 2 × lm's heading error or warned."""

from __future__ import annotations

import pytest


@pytest.mark.slow
def test_the_demo_comparison_every_method_within_twice_lm_or_warned(tmp_path):
    """The demo's azimuth sweep (its default parameters: three revolutions with a magnet
    about, every method) on the lock-step bench: each method's heading against the
    encoder is within 2 × lm's, or the result is warned."""
    from bench.app.bench_factory import open_bench, sim_operator
    from bench.app.demo import METHODS, _sweep_results
    from bench.app.runner import execute_on
    from bench.config import BenchConfig, StoreConfig
    from bench.store import Store
    from procedures import get_procedure

    config = BenchConfig(store=StoreConfig(path=str(tmp_path / "store.sqlite")))
    procedure = get_procedure("azimuth-sweep")
    params = procedure.resolve([])  # the demo's plan: the defaults
    assert tuple(params["methods"]) == METHODS
    with Store.open(config.store.path) as store, open_bench(config, sim=True,
                                                           lockstep=True) as bench:
        summary = execute_on(bench, procedure, params, store, config.reference_field(),
                             sim_operator(bench.sim), "test", lambda m, f: None)
        stored = _sweep_results(store, [("azimuth-sweep", summary)])
    results = summary.results
    lm = results["lm"]["heading_vs_encoder_rms_deg"]
    for method in METHODS:
        heading = results[method]["heading_vs_encoder_rms_deg"]
        assert heading <= 2.0 * lm or stored[method].warnings, (method, heading, lm)
        assert results[method]["model"] == "planar"
