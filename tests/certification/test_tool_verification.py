"""Verification of the tool's own corrected output (issue 23, item 4) and the full loop in
lock-step: calibrate → tool load → verification source=tool → certificate.

The simulator's physics is tapped for the raw reading behind every frame (keyed by the
sub's own timestamp, as ``sim_drivers.truth_tap`` does), so each corrected sample the sub
sent can be compared with the bench's arithmetic K(m − b) on that sample's raw reading.
"""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.tool_loop import RawTap

from bench.app import cli
from bench.run.calibrations import CalibrationSource, applied_calibration, auto_result

SHORT_CALIBRATION = ["--set", "tilts_deg=0,90", "--set", "reclamp_rolls_deg=90", "--set",
                     "reclamp_tilts_deg=45", "--set", "rate_deg_s=120"]
TOOL_STATIONS = ["source=tool", "tilts_deg=30,90", "azimuths_deg=0,180",
                 "samples_per_station=10"]


def bench_config(folder: Path) -> Path:
    path = folder / "bench.toml"
    path.write_text(f'[store]\npath = "{folder / "store.sqlite"}"\n')
    return path


def magbench(capsys: Any, *args: str) -> tuple[int, str, str]:
    code = cli.main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_source_tool_is_refused_before_anything_moves_without_a_block(tmp_path: Path,
                                                                      capsys) -> None:
    config = str(bench_config(tmp_path))
    code, _, err = magbench(capsys, "run", "verification", "--sim", "--lockstep", "--config",
                            config, "--operator", "t", "--set", "source=tool")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "holds no calibration block" in err and "magbench tool load" in err
    code, _, err = magbench(capsys, "run", "verification", "--sim", "--lockstep", "--config",
                            config, "--operator", "t", "--set", "source=tool", "--set",
                            "calibration=none")
    assert code == 2 and "calibration=none" in err
    code, out, _ = magbench(capsys, "runs", "--config", config)
    assert "verification" not in out  # nothing recorded


@pytest.mark.slow
def test_calibrate_load_verify_the_tool_and_certify(tmp_path: Path, capsys) -> None:
    from bench.app.bench_factory import open_bench, sim_operator
    from bench.app.certificate_commands import issue
    from bench.app.runner import execute_on
    from bench.certification.builder import certificate_runs
    from bench.config import load_config
    from bench.store import Store
    from procedures import get_procedure
    from reports.dcc import validate_dcc

    config_path = bench_config(tmp_path)
    config = str(config_path)
    code, out, _ = magbench(capsys, "run", "multi-position", "--sim", "--lockstep",
                            "--config", config, "--operator", "t", *SHORT_CALIBRATION)
    assert code == 0, out
    calibration = re.search(r"run (R-\d{8}-\d{4}): finished", out)[1]
    code, out, err = magbench(capsys, "tool", "load", calibration, "--operator", "t", "--sim",
                              "--config", config)
    assert code == 0, err
    load_run = re.search(r"; run (R-\d{8}-\d{4})", out)[1]

    cfg = load_config(config_path)
    procedure = get_procedure("verification")
    with Store.open(cfg.store.path) as store, \
            open_bench(cfg, sim=True, lockstep=True) as bench:
        tap = RawTap(bench.sim)
        summary = execute_on(bench, procedure, procedure.resolve(TOOL_STATIONS), store,
                             cfg.reference_field(), sim_operator(bench.sim), "t",
                             lambda message, fraction: None)
        assert (summary.status, summary.verdict) == ("finished", "pass"), summary.outcome
        assert not bench.sim.sensor.corrected  # back to raw at the end
        vrun = store.get_run(summary.run.uid)
        applied = applied_calibration(store, vrun)
        assert (applied.source, applied.run, applied.load_run) == \
            (CalibrationSource.TOOL, calibration, load_run)
        auto = auto_result(store, store.get_run(calibration))
        K, b = np.asarray(auto.K), np.asarray(auto.b)
        assert np.array_equal(np.asarray(applied.K), K)  # binary64: bit for bit
        deviations = []
        for station in {m.station for m in store.measurements(vrun)}:
            rows = store.sample_rows(vrun, [f"station {station}"])
            assert len(rows) == 10
            for s in rows:
                expected = K @ (tap.of(s.device_time_s) - b)  # the bench's arithmetic
                deviations.append(np.abs(np.asarray(s.m_uT) - expected).max())
        worst = max(deviations)
        print(f"max per-axis |tool - bench| over {len(deviations)} samples: "
              f"{worst * 1e3:.4f} nT")
        assert worst <= 0.5e-3 + 1e-9  # the output's 1 nT count, and the arithmetic

        cert, paths = issue(store, cfg, vrun.uid, customer="Drillco Ltd",
                            received=dt.date.fromisoformat(vrun.started_at[:10]),
                            as_found=None, out=tmp_path)
    assert cert.tool is not None and cert.tool.load_run == load_run
    assert "loaded into the instrument" in cert.tool.statement
    assert "verified on its own corrected output" in cert.tool.statement
    # the model reference's U leaves conformity undecided, as for the bench's arithmetic
    assert cert.calibration_run == calibration and cert.as_left.verdict != "fail"
    assert ("tool load", load_run) in certificate_runs(cert)
    dcc = paths[f"{cert.number}.dcc.xml"].read_bytes()
    validate_dcc(dcc)
    assert load_run.encode() in dcc and b"magbench_instrumentLoaded" in dcc
