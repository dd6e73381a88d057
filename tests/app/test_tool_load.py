"""``magbench tool load`` end to end on the simulated sub (issue 23): every calibration fault
the simulator can be given (scenario ``[faults] cal_*``) with its one line and exit code, a
re-flash from an approved certificate (and the refusal of a draft, a replaced and a
withdrawn one), and the whole loop with the sub storing binary32.

One lab for the module (keys, sealed as-found, calibration and as-left runs); a test that
loads works on a copy of its store, whose simulated sub keeps its memory beside the copy."""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.approval_lab import (  # noqa: F401 (the module's lab fixture)
    ADA_PW,
    BENCH_PW,
    issue_draft,
    lab,
    magbench,
)
from helpers.tool_loop import RawTap

from bench.store import Store
from drivers import sensor_calblock as cb

pytestmark = pytest.mark.slow  # the module's lab: four lock-step procedure runs

LOADED = re.compile(r"^loaded calibration (R-\d{8}-\d{4}) .*; run (R-\d{8}-\d{4})$")


@pytest.fixture
def copy(lab: dict[str, Any], tmp_path: Path) -> dict[str, Any]:  # noqa: F811
    """The lab's store copied (no keys beside it: its runs are recorded unsealed)."""
    store = tmp_path / "store.sqlite"
    with sqlite3.connect(lab["store"]) as src, sqlite3.connect(store) as dst:
        src.backup(dst)
    config = tmp_path / "bench.toml"
    config.write_text(lab["config"].read_text().replace(str(lab["store"]), str(store)))
    return {"store": store, "config": str(config), "folder": tmp_path,
            "calibration": lab["runs"]["calibration"]}


def scenario(folder: Path, text: str) -> str:
    path = folder / "sub.toml"
    path.write_text(text)
    return str(path)


def tool(config: str, *args: str) -> tuple[int, str, str]:
    return magbench("tool", *args, "--sim", "--config", config)


@pytest.mark.parametrize(("faults", "words"), [
    ("cal_power_loss_after_chunks = 2", "the sub lost the staged block before the commit"),
    ("cal_power_loss_before_commit = true", "the sub lost the staged block before the commit"),
])
def test_a_power_loss_during_a_load_is_exit_1_one_line_and_nothing_loaded(
        copy: dict[str, Any], faults: str, words: str) -> None:
    config, sub = copy["config"], scenario(copy["folder"], f"[faults]\n{faults}\n")
    code, out, err = tool(config, "load", copy["calibration"], "--operator", "t",
                          "--scenario", sub)
    line = out.splitlines()[0]
    assert code == 1 and not err
    assert line.startswith("NOT loaded: device fault: ") and words in line
    assert "nothing was loaded, its active calibration is still none; load again" in line
    assert line.endswith("recorded failed")
    failed = re.search(r"run (R-\d{8}-\d{4}) recorded failed", line)[1]
    with Store.open(copy["store"]) as store:
        assert store.get_run(failed).status == "failed"
    assert tool(config, "read")[:2] == (0, "sub SIM-000000: no calibration block (none was "
                                           "ever committed)\n")
    code, out, _ = tool(config, "load", copy["calibration"], "--operator", "t")  # again
    assert code == 0 and LOADED.match(out.splitlines()[0])


def test_a_chunk_stored_corrupted_is_written_again_and_the_load_succeeds(
        copy: dict[str, Any]) -> None:
    sub = scenario(copy["folder"], "[faults]\ncal_corrupt_chunk = true\n")
    code, out, _ = tool(copy["config"], "load", copy["calibration"], "--operator", "t",
                        "--scenario", sub)
    assert code == 0 and "read back bit for bit" in out
    load_run = LOADED.match(out.splitlines()[0])[2]
    with Store.open(copy["store"]) as store:
        data = [e.data for e in store.events(store.get_run(load_run))
                if isinstance(e.data, dict) and "chunks_rewritten" in e.data]
    assert data[-1]["chunks_rewritten"] == 1


def test_a_worn_eeprom_cell_is_a_read_back_mismatch_exit_1_and_an_invalid_block(
        copy: dict[str, Any]) -> None:
    config = copy["config"]
    sub = scenario(copy["folder"], "[faults]\ncal_worn_cell = 60\n")
    code, out, err = tool(config, "load", copy["calibration"], "--operator", "t",
                          "--scenario", sub)
    line = out.splitlines()[0]
    assert code == 1 and not err
    assert line.startswith("NOT loaded: device fault: read-back mismatch: the block read back "
                           "from the sub is not the one committed (")
    assert "its block is unusable" in line and line.endswith("recorded failed")
    failed = re.search(r"run (R-\d{8}-\d{4}) recorded failed", line)[1]
    with Store.open(copy["store"]) as store:
        run = store.get_run(failed)
        assert (run.status, run.verdict) == ("failed", "none")
        assert not [e for e in store.events(run)
                    if isinstance(e.data, dict) and "block_crc" in e.data]  # never reported
    code, out, _ = tool(config, "read", "--scenario", sub)  # the same sub, powered up again
    assert code == 1 and "calibration block INVALID" in out
    code, _, err = magbench("run", "verification", "--sim", "--lockstep", "--config", config,
                            "--operator", "t", "--set", "source=tool", "--scenario", sub)
    assert code == 2 and len(err.splitlines()) == 1  # nothing verified on a bad block


def state(lab: dict[str, Any], number: str) -> str:  # noqa: F811
    with Store.open(lab["store"]) as store:
        return store.certificate(number).state


def test_a_reflash_from_an_approved_certificate_only(lab: dict[str, Any], tmp_path: Path,  # noqa: F811
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    config = str(lab["config"])
    calibration = lab["runs"]["calibration"]

    def load(number: str) -> tuple[int, str, str]:
        monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", BENCH_PW)  # the bench seals the load
        return tool(config, "load", number, "--operator", "t")

    def approve(number: str) -> None:
        monkeypatch.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
        code, _, err = magbench("certificate", "approve", number, "--approver", "Dr Ada Lane",
                                "--config", config, "--out", str(tmp_path))
        assert code == 0, err

    number = issue_draft(lab, tmp_path)
    code, _, err = load(number)
    assert code == 2 and err.strip() == (f"magbench: error: certificate {number} is draft; "
                                         "only an approved certificate can be loaded")
    approve(number)
    code, out, err = load(number)
    assert code == 0, err
    first = out.splitlines()[0]
    assert first.startswith(f"loaded calibration {calibration} (certificate {number}) into "
                            "sub SIM-000000: block CRC-32 ")
    assert "read back bit for bit" in first and "sealed by bench-1" in out
    code, out, _ = tool(config, "read")
    assert code == 0 and f"calibration run {calibration}, certificate {number}" in out
    with Store.open(lab["store"]) as store:
        cert = store.certificate(number).document
    K = np.array(cert["coefficients"]["K"], float).reshape(9)
    hexed = re.search(r"binary64 hex: ([0-9a-f]+)", out)[1]
    assert bytes.fromhex(hexed)[:72] == K.astype("<f8").tobytes()  # exactly as certified

    code, text, err = magbench("certificate", "amend", number, "--reason", "address",
                               "--customer", "Drillco Ltd, 7 Rig Street", "--config", config,
                               "--out", str(tmp_path))
    assert code == 0, err
    amended = re.search(r"certificate (TCL-\d{4}-\d{4}) replaces", text)[1]
    assert state(lab, number) == "replaced"
    code, _, err = load(number)
    assert code == 2 and f"certificate {number} is replaced" in err
    approve(amended)
    code, _, err = magbench("certificate", "withdraw", amended, "--reason", "wrong sub",
                            "--config", config)
    assert code == 0, err
    code, _, err = load(amended)
    assert code == 2 and f"certificate {amended} is withdrawn" in err
    assert len(err.splitlines()) == 1


def test_the_loop_with_binary32_storage_is_the_bench_arithmetic_plus_its_rounding(
        copy: dict[str, Any]) -> None:
    from bench.app.bench_factory import open_bench, sim_operator
    from bench.app.runner import execute_on
    from bench.config import load_config
    from bench.run.calibrations import applied_calibration, auto_result
    from procedures import get_procedure
    from sim_drivers.scenario import load_scenario

    sub = scenario(copy["folder"], '[sensor]\ncal_storage = "binary32"\n')
    code, out, _ = tool(copy["config"], "load", copy["calibration"], "--operator", "t",
                        "--scenario", sub)
    assert code == 0 and "within binary32 rounding (the sub stores binary32)" in out
    cfg = load_config(Path(copy["config"]))
    procedure = get_procedure("verification")
    stations = ["source=tool", "tilts_deg=30,90", "azimuths_deg=0,180", "samples_per_station=10"]
    with Store.open(cfg.store.path) as store, \
            open_bench(cfg, sim=True, lockstep=True, scenario=load_scenario(sub)) as bench:
        tap = RawTap(bench.sim)
        summary = execute_on(bench, procedure, procedure.resolve(stations), store,
                             cfg.reference_field(), sim_operator(bench.sim), "t",
                             lambda message, fraction: None)
        assert (summary.status, summary.verdict) == ("finished", "pass"), summary.outcome
        vrun = store.get_run(summary.run.uid)
        applied = applied_calibration(store, vrun)
        assert applied.binary32
        auto = auto_result(store, store.get_run(copy["calibration"]))
        K, b = np.asarray(auto.K), np.asarray(auto.b)  # binary64, as the bench computes
        assert not np.array_equal(np.asarray(applied.K), K)  # the sub's own are rounded
        excess, deviation, bound = [], [], []
        for station in {m.station for m in store.measurements(vrun)}:
            for s in store.sample_rows(vrun, [f"station {station}"]):
                m = tap.of(s.device_time_s)
                expected = K @ (m - b)  # the bench's arithmetic
                # binary32 rounding as stated: each stored value within 2^-24 of itself
                rounding = cb.BINARY32_REL * (np.abs(K) @ (np.abs(m - b) + np.abs(b)))
                off = np.abs(np.asarray(s.m_uT) - expected)
                excess.append(np.max(off - rounding))
                deviation.append(off.max())
                bound.append(rounding.max())
    assert len(excess) == 40
    print(f"binary32: max per-axis |tool - bench| {max(deviation) * 1e3:.4f} nT, binary32 "
          f"bound <= {max(bound) * 1e3:.4f} nT, excess over it {max(excess) * 1e3:.4f} nT")
    assert max(excess) <= 0.5e-3 + 1e-9  # half the output's 1 nT count
