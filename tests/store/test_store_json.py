"""``magbench runs --json`` and ``show --json``: one contract with ``schema_version``, every
run field the store holds, each result the object ``calibrate --json`` writes, strict JSON
(no NaN), for real runs of the simulated bench in lock-step."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import run

from bench.app import cli
from bench.calibration import calibrate
from bench.store import Run, Store
from reports.run_report import result_json
from sim_drivers.datasets import full_attitude

RUN_KEYS = {f.name for f in dataclasses.fields(Run)} | {"state", "sensor_serial", "station_code",
                                                  "store_uid", "synced"}
SHOW_KEYS = {"schema_version", "read_only", "run", "results", "measurements", "events",
             "certificates", "integrity"}


def strict(text: str) -> Any:
    """JSON as a strict parser reads it: NaN or Infinity is an error."""
    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")
    return json.loads(text, parse_constant=refuse)


def magbench_json(capsys, *args: str) -> Any:
    capsys.readouterr()
    assert cli.main(list(args)) == 0
    out, err = capsys.readouterr()
    assert err == ""
    return strict(out)


@pytest.fixture
def cfg(tmp_path: Path, store: Store) -> str:
    path = tmp_path / "bench.toml"
    path.write_text(f'[store]\npath = "{store.path}"\n')
    return str(path)


@pytest.mark.slow  # a lock-step drilling run, its export and a calibration
def test_show_json_of_a_calibration_run_gives_calibrate_json_per_method(
        bench, store: Store, cfg: str, tmp_path: Path, capsys) -> None:
    summary = run(bench, store, "drilling-sim", "duration_s=2", "methods=lm,auto")
    assert summary.status == "finished", summary.outcome
    uid = summary.run.uid
    doc = magbench_json(capsys, "show", uid, "--json", "--config", cfg)
    assert set(doc) == SHOW_KEYS and doc["schema_version"] == 1 and doc["read_only"] is False
    assert doc["integrity"]["state"] == "unsealed"  # no bench key beside this store
    assert doc["integrity"]["verified"] == doc["integrity"]["records"] > 3

    record = doc["run"]
    assert set(record) == RUN_KEYS
    stored = store.get_run(uid)
    assert (record["uid"], record["procedure"], record["status"], record["verdict"]) == \
        (uid, "drilling-sim", "finished", "none")
    assert record["sample_count"] == stored.sample_count > 0
    assert record["sensor_serial"] == stored.devices["sensor"]["serial"]
    assert record["bench_config"] == stored.bench_config and record["state"] == "finished"

    # the calibrate --json object of the same method, from the run's own samples
    csv, out = tmp_path / "run.csv", tmp_path / "lm.json"
    assert cli.main(["export", uid, "--csv", str(csv), "--config", cfg]) == 0
    lm = doc["results"]["lm"]
    assert cli.main(["calibrate", str(csv), "--method", "lm", "--field",
                     str(lm["field_ref_uT"]), "--dip", str(lm["dip_ref_deg"]),
                     "--json", str(out)]) == 0
    expected_keys = set(strict(out.read_text()))
    assert set(doc["results"]) == {"lm", "auto"}
    for method, result in doc["results"].items():
        assert set(result) == expected_keys, method
        assert result["method"] == method
    by_method = {r.method: r for r in store.results(uid)}
    assert np.allclose(lm["K"], by_method["lm"].K) and np.allclose(lm["b"], by_method["lm"].b)
    reference = bench.config.reference_field()  # what the run was fitted to
    assert lm["reference_source"] == reference.source
    assert math.isclose(lm["declination_deg"], reference.declination_deg)
    assert stored.bench_config["reference_used"]["source"] == reference.source
    # a run stored before runs recorded the resolved reference: rebuilt from its config
    older = dataclasses.replace(stored, bench_config={
        k: v for k, v in stored.bench_config.items() if k != "reference_used"})
    rebuilt = result_json(older, by_method["lm"])
    assert (rebuilt["reference_source"], rebuilt["declination_deg"]) == \
        (lm["reference_source"], lm["declination_deg"])

    events = doc["events"]
    assert [e["message"] for e in events] == [e.message for e in store.events(uid)]
    assert set(events[0]) == {"id", "run_id", "t", "kind", "level", "message", "data"}
    assert doc["measurements"] == []


def test_show_json_of_a_check_gives_its_measurements_and_verdict(bench, store: Store,
                                                                 cfg: str, capsys) -> None:
    summary = run(bench, store, "noise-check", "samples=20")
    doc = magbench_json(capsys, "show", summary.run.uid, "--json", "--config", cfg)
    assert doc["run"]["verdict"] == "pass" and doc["run"]["state"] == "finished PASS"
    assert doc["results"] == {}
    checks = doc["measurements"]
    assert len(checks) == 3 and {c["verdict"] for c in checks} == {"pass"}
    assert set(checks[0]) == {"id", "run_id", "name", "value", "unit", "low", "high",
                              "verdict", "station", "t"}


def test_runs_json_lists_every_field_newest_first(bench, store: Store, cfg: str,
                                                  capsys) -> None:
    assert magbench_json(capsys, "runs", "--json", "--config", cfg) == \
        {"schema_version": 1, "read_only": False, "runs": []}
    first = run(bench, store, "noise-check", "samples=20")
    second = run(bench, store, "noise-check", "samples=20", "limit_uT=0.001")
    doc = magbench_json(capsys, "runs", "--json", "--config", cfg)
    assert doc["schema_version"] == 1
    assert [r["uid"] for r in doc["runs"]] == [second.run.uid, first.run.uid]
    assert all(set(r) == RUN_KEYS for r in doc["runs"])
    assert [(r["status"], r["verdict"], r["state"]) for r in doc["runs"]] == [
        ("finished", "fail", "finished FAIL"), ("finished", "pass", "finished PASS")]
    assert [r["sample_count"] for r in doc["runs"]] == \
        [store.get_run(s.run).sample_count for s in (second, first)]
    limited = magbench_json(capsys, "runs", "--json", "--limit", "1", "--config", cfg)
    assert [r["uid"] for r in limited["runs"]] == [second.run.uid]


def test_numbers_that_are_not_finite_become_null(store: Store, cfg: str, capsys) -> None:
    ref = store.create_run("multi-position", "1", {"x": float("nan")}, {}, {}, "op")
    store.add_event(ref, "info", "odd values", {"nan": float("nan"), "inf": [float("inf")]})
    data = full_attitude(n=200, seed=3)
    result = calibrate(data.samples, "lm", field_uT=data.field_uT, dip_deg=data.dip_deg)
    store.add_result(ref, dataclasses.replace(
        result, metrics={**result.metrics, "field_error_rms_uT": float("nan")}))
    store.add_result(ref, result)  # the same method twice: both kept
    doc = magbench_json(capsys, "show", ref.uid, "--json", "--config", cfg)
    assert doc["run"]["parameters"] == {"x": None}
    assert doc["events"][0]["data"] == {"nan": None, "inf": [None]}
    assert set(doc["results"]) == {"lm", "lm#2"}
    assert doc["results"]["lm"]["metrics"]["field_error_rms_uT"] is None
    assert doc["results"]["lm#2"]["metrics"]["field_error_rms_uT"] == \
        result.metrics["field_error_rms_uT"]
    # a run with no configuration snapshot: the reference cannot be rebuilt, so null
    assert doc["results"]["lm"]["reference_source"] is None
