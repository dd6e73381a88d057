"""The nightly campaign end to end, reduced: one short full-attitude scenario (with a
population method at a tiny size) and a deliberately degraded noise check, through
``magbench nightly`` on the local pool, then the same cases on a Dask LocalCluster, then
the history rule on the stored results (``--resume`` re-judges without running again)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from bench.app.cli import main
from bench.app.nightly import execution as ex
from bench.app.nightly.case import CaseSpec, is_timing
from bench.app.nightly.scenarios import DEFAULT_DIR, load_dir
from bench.store import Store
from bench.store.schema import TrendRow

SHORT = """
seed = 10
[nightly]
procedure = "multi-position"
summary = "a short full-attitude plan"
expect = { status = "finished", verdict = "none" }
[nightly.parameters]
methods = ["pso", "lm", "auto"]
population = 8
iterations = 20
# 3 revolutions at 120°/s (azimuth 0.8-0.85 × the floor; 5.8 CPU-s a case, 14.5 for the 5
# at 60°/s this had been)
tilts_deg = [0.0, 90.0]
reclamp_rolls_deg = [90.0]
reclamp_tilts_deg = [45.0]
rate_deg_s = 120.0
[[nightly.checks]]
metric = "auto.azimuth_vs_floor"
max = 1.5
[[nightly.checks]]
metric = "auto.field_rms_nT"
max = "tolerance.total_field_nT"
"""

NOISY = """
# degraded on purpose: 0.5 µT of noise against the noise check's 0.2 µT limit
seed = 20
[sensor]
mag_noise_uT = 0.5
[nightly]
procedure = "noise-check"
summary = "a noisy sensor"
parameters = { samples = 40 }
expect = { status = "finished", verdict = "pass" }
[[nightly.checks]]
metric = "measure.magnetometer_noise_x"
max = 0.2
"""

CLEAN = "short.multi-position.seed1"


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("scenarios")
    (d / "short.toml").write_text(SHORT, encoding="utf-8")
    (d / "noisy.toml").write_text(NOISY, encoding="utf-8")
    return d


@pytest.fixture(scope="module")
def night(scenarios: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """Two seeds of both scenarios on the local pool (4 cases, 2 workers), the folders given
    relative to the current one (the cases' processes run elsewhere).  The pool runs each
    case in a process of its own, so every test that reads the night is marked
    ``subprocess``: the night then runs once, in the serial part of ``make test``."""
    out = tmp_path_factory.mktemp("night") / "out"
    with contextlib.chdir(out.parent):
        code = main(["nightly", "--scenarios", os.path.relpath(scenarios), "--seeds", "2",
                     "--workers", "2", "--out", "out", "--history", "history.sqlite"])
    return out, code


def _cases(out: Path) -> dict[str, dict]:
    doc = json.loads((out / "nightly.json").read_text(encoding="utf-8"))
    return {c["case_id"]: c for c in doc["cases"]}


@pytest.mark.subprocess
def test_the_degraded_case_fails_and_the_night_exits_1(night) -> None:
    out, code = night
    assert code == 1
    cases = _cases(out)
    assert sorted(cases) == ["noisy.noise-check.seed1", "noisy.noise-check.seed2",
                             "short.multi-position.seed1", "short.multi-position.seed2"]
    assert all(cases[c]["passed"] for c in cases if c.startswith("short."))
    noisy = cases["noisy.noise-check.seed1"]
    assert not noisy["passed"] and noisy["verdict"] == "fail"
    kept = {Path(p).name for p in noisy["kept"]}
    assert {"store.sqlite", "samples.csv", "report.html"} <= kept
    assert not (out / "cases" / CLEAN).exists()  # a passing case's store is not kept


@pytest.mark.subprocess
def test_junit_names_the_cases_and_a_failure_carries_value_and_limit(night) -> None:
    out, _ = night
    suite = ET.parse(out / "junit.xml").getroot()
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["software_version"] and props["git_sha"]
    names = {(tc.get("classname"), tc.get("name")) for tc in suite.iter("testcase")}
    assert ("nightly.short.multi-position", "seed 1: status") in names
    assert ("nightly.short.multi-position", "seed 2: auto.azimuth_vs_floor <= 1.5") in names
    failures = {tc.get("name"): tc.find("failure") for tc in suite.iter("testcase")
                if tc.get("classname") == "nightly.noisy.noise-check"
                and tc.find("failure") is not None}
    failure = failures["seed 1: measure.magnetometer_noise_x <= 0.2"]
    assert re.fullmatch(r"measured 0\.\d+, limit <= 0\.2", failure.get("message"))
    assert "seed 1: verdict" in failures
    assert int(suite.get("failures")) == len(failures) == 4


@pytest.mark.subprocess
def test_json_and_report_carry_every_figure(night) -> None:
    out, _ = night
    doc = json.loads((out / "nightly.json").read_text(encoding="utf-8"))
    assert doc["schema_version"] == 1 and doc["summary"]["cases"] == 4
    figs = _cases(out)[CLEAN]["figures"]
    for name in ("floor.azimuth_deg", "auto.azimuth_deg", "pso.azimuth_deg", "lm.solve_s",
                 "link.frames_lost", "link.frames_rejected", "cpu_s"):
        assert figs[name]["value"] is not None, name
    assert 0 < figs["floor.azimuth_deg"]["value"] < 0.5
    html = (out / "report.html").read_text(encoding="utf-8")
    assert CLEAN in html and "data:image/png;base64," in html


@pytest.mark.cluster
@pytest.mark.subprocess
def test_a_dask_cluster_gives_the_figures_of_the_local_pool(night, scenarios, tmp_path
                                                            ) -> None:
    """The same 4 cases (one with PSO) through ``--scheduler`` on a LocalCluster of 2
    worker processes: the same figures as the local pool, timings excluded."""
    from distributed import LocalCluster

    out, _ = night
    pool = _cases(out)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        code = main(["nightly", "--scenarios", str(scenarios), "--seeds", "2",
                     "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "d"),
                     "--history", str(tmp_path / "h.sqlite")])
    assert code == 1  # the degraded case, as on the pool
    cluster_docs = _cases(tmp_path / "d")
    assert sorted(cluster_docs) == sorted(pool) and len(pool) == 4
    assert len({d["dask_worker"] for d in cluster_docs.values()}) == 2  # both took cases
    for cid, doc in cluster_docs.items():
        mine = {k: v["value"] for k, v in pool[cid]["figures"].items() if not is_timing(k)}
        theirs = {k: v["value"] for k, v in doc["figures"].items() if not is_timing(k)}
        assert theirs == mine, cid  # exact: both run one BLAS thread (nightly.execution.CASE_ENV)
    assert "pso.azimuth_deg" in cluster_docs[CLEAN]["figures"]


@pytest.mark.subprocess
def test_resume_runs_only_the_cases_a_killed_night_did_not_finish(night, scenarios,
                                                                  tmp_path, capsys) -> None:
    out, _ = night
    d = tmp_path / "killed"
    (d / "results").mkdir(parents=True)
    shutil.copy(out / "results" / "noisy.noise-check.seed1.json", d / "results")
    (d / "campaign.json").write_text(json.dumps(
        {"night": "2000-02-01T02:00:00Z", "seeds": 2, "only": "noisy",
         "scenarios": str(scenarios)}), encoding="utf-8")
    capsys.readouterr()
    assert main(["nightly", "--resume", str(d), "--history", str(tmp_path / "h.sqlite")]) == 1
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert len(lines) == 2
    assert "noisy.noise-check.seed1" in lines[0] and "(resumed)" in lines[0]
    assert "noisy.noise-check.seed2" in lines[1] and "(resumed)" not in lines[1]
    assert sorted(_cases(d)) == ["noisy.noise-check.seed1", "noisy.noise-check.seed2"]


def test_a_worker_of_another_build_is_refused() -> None:
    class Cluster:
        def run(self, fn):
            return {"tcp://10.0.0.9:4000": ("0.0.1", "0" * 40)}

    with pytest.raises(ex.InfrastructureError, match="another|same build"):
        ex.check_workers(Cluster())


def _history(path: Path, values: list[float], metric: str = "auto.azimuth_deg") -> None:
    with Store.open(path) as store:
        store.add_trends(TrendRow(f"2000-01-{i + 1:02d}T02:00:00Z", "nightly", CLEAN, metric,
                                  v, "deg", "lower", "0.1.0") for i, v in enumerate(values))


def _rejudge(night, tmp_path: Path, scenarios: Path) -> Path:
    """A new DIR holding tonight's clean result, to be resumed (nothing runs again)."""
    out, _ = night
    d = tmp_path / "again"
    (d / "results").mkdir(parents=True)
    shutil.copy(out / "results" / f"{CLEAN}.json", d / "results")
    (d / "campaign.json").write_text(json.dumps(
        {"night": "2000-02-01T02:00:00Z", "seeds": 1, "only": "short",
         "scenarios": str(scenarios)}), encoding="utf-8")
    return d


@pytest.mark.parametrize(("shape", "code"), [("jump", 5), ("scatter", 0), ("mad0", 0),
                                             ("short", 0)])
@pytest.mark.subprocess
def test_history_jump_flags_scatter_and_mad0_do_not(night, scenarios, tmp_path, shape,
                                                    code) -> None:
    tonight = _cases(night[0])[CLEAN]["figures"]["auto.azimuth_deg"]["value"]
    past = {"jump": [tonight / 2] * 10,
            "scatter": [tonight * (1 + 0.01 * d) for d in (-2, 1, 0, 3, -1, 2, -3, 1)],
            "mad0": [tonight - 1e-12] * 10,
            "short": [tonight / 2] * 4}[shape]  # 4 nights: no baseline yet
    hist = tmp_path / "history.sqlite"
    _history(hist, past)
    d = _rejudge(night, tmp_path, scenarios)
    assert main(["nightly", "--resume", str(d), "--history", str(hist)]) == code
    doc = json.loads((d / "nightly.json").read_text(encoding="utf-8"))
    judged = {j["metric"]: j for j in doc["judgements"]}["auto.azimuth_deg"]
    assert judged["status"] == {"jump": "regression", "scatter": "ok", "mad0": "ok",
                                "short": "no baseline"}[shape]
    if shape == "jump":
        suite = ET.parse(d / "junit.xml").getroot()
        assert any(tc.get("name") == "seed 1: regression auto.azimuth_deg"
                   for tc in suite.iter("testcase"))
    with Store.open(hist) as store:  # tonight's figures were appended
        assert store.trends(CLEAN, "auto.azimuth_deg")[-1].value == tonight


@pytest.mark.parametrize("argv", [["--seeds", "0"], ["--seeds", "nan"], ["--only", "nope"],
                                  ["--scheduler", "localhost:8786"], ["--timeout", "-1"]])
def test_bad_input_is_one_line_and_writes_nothing(argv, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["nightly", "--out", str(out), "--history", str(tmp_path / "h.sqlite"),
                 *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("magbench: error: ")
    assert not out.exists()


def test_the_default_set_has_the_scenarios_the_issue_asks_for() -> None:
    names = {s.name: s for s in load_dir(DEFAULT_DIR)}
    assert {"clean-mems", "soft-iron", "magnet-sweep", "thermal-drift", "serial-corruption",
            "link-drop", "turntable-stall"} <= set(names)
    assert names["link-drop"].expect_status == "failed"
    assert any(s.injections for s in names.values())  # CRC-valid garbage
    assert any(set(s.parameters.get("methods", ())) & {"pso", "so", "iso"}
               for s in names.values())


@pytest.mark.subprocess
def test_a_case_past_its_timeout_is_an_infrastructure_error(scenarios, tmp_path) -> None:
    out = tmp_path / "out"
    assert main(["nightly", "--scenarios", str(scenarios), "--only", "noisy", "--seeds", "1",
                 "--timeout", "0.001", "--out", str(out), "--history",
                 str(tmp_path / "h.sqlite")]) == 4
    [case] = json.loads((out / "nightly.json").read_text(encoding="utf-8"))["cases"]
    assert "longer than" in case["error"]


@pytest.mark.subprocess
def test_a_hung_worker_is_killed_at_the_hard_timeout(scenarios, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(ex, "HARD_GRACE_S", 0.0)
    spec = CaseSpec(str(scenarios / "short.toml"), 1, str(tmp_path), timeout_s=0.2)
    [doc] = list(ex.run_local([spec], 1))
    assert doc["error"].startswith("killed after") and not doc["passed"]
