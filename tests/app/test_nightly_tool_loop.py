"""The nightly's sequence of runs (issue 23, item 5): a case that calibrates, loads the
calibration into the sub with a power loss injected during the first load (a scenario key
of the simulator), loads again, and verifies the sub's own output; every load checked
against the simulated sub's memory itself.  A worn EEPROM cell shows the checks catch a
load that leaves something else in the sub than what was written."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.app.nightly.case import CaseSpec, run_case
from bench.app.nightly.scenarios import DEFAULT_DIR, load
from bench.errors import UserInputError

TOOL_LOOP = DEFAULT_DIR / "tool-loop.toml"


def scenario_file(folder: Path, text: str) -> Path:
    path = folder / "case.toml"
    path.write_text(text)
    return path


BEFORE = """
[nightly]
procedure = "verification"
parameters = { source = "tool" }
[[nightly.before]]
procedure = "multi-position"
[[nightly.before]]
procedure = "tool-load"
attempts = 2
"""


def test_a_sequence_parses_into_steps_before_the_judged_run(tmp_path: Path) -> None:
    nsc = load(scenario_file(tmp_path, BEFORE))
    assert nsc.procedure == "verification"
    assert [(s.procedure, s.attempts, s.expect_status) for s in nsc.before] == \
        [("multi-position", 1, "finished"), ("tool-load", 2, "finished")]
    assert load(TOOL_LOOP).before[1].attempts == 2


@pytest.mark.parametrize(("edit", "words"), [
    (('procedure = "multi-position"\n[[', 'procedure = "noise-check"\n[['),
     "tool-load loads the calibration of a multi-position step before it"),
    (("attempts = 2", "attempts = 0"), "attempts must be a whole number from 1 to 5"),
    (("attempts = 2", "attempts = 2\nparameters = { a = 1 }"), "tool-load takes no parameters"),
    (("attempts = 2", "retries = 2"), "unknown key 'retries'"),
    (('procedure = "multi-position"', 'procedure = "multi-position"\nexpect = {status = "x"}'),
     "[[nightly.before]] #0 expect.status must be one of"),
])
def test_a_bad_step_is_one_line_naming_it(tmp_path: Path, edit: tuple[str, str],
                                          words: str) -> None:
    with pytest.raises(UserInputError) as err:
        load(scenario_file(tmp_path, BEFORE.replace(*edit, 1)))
    assert words in str(err.value) and "\n" not in str(err.value)


def by_name(doc: dict) -> dict[str, dict]:
    return {c["name"]: c for c in doc["checks"]}


@pytest.mark.slow
def test_the_tool_loop_case_repeats_the_interrupted_load_and_verifies_the_tool(
        tmp_path: Path) -> None:
    doc = run_case(CaseSpec(str(TOOL_LOOP), 0, str(tmp_path)))
    assert doc["error"] is None and doc["passed"], doc["checks"]
    assert (doc["case_id"], doc["procedure"]) == ("tool-loop.verification.seed0", "verification")
    steps = [(r["step"], r["attempt"], r["status"], r["verdict"]) for r in doc["runs"]]
    assert steps == [("before 1 multi-position", 1, "finished", "none"),
                     ("before 2 tool-load", 1, "failed", "none"),
                     ("before 2 tool-load", 2, "finished", "pass"),
                     ("verification (judged)", 1, "finished", "pass")]
    checks = by_name(doc)
    assert checks["before 1 multi-position: status"]["passed"]
    assert checks["before 2 tool-load: status"]["value"] == "finished"  # its last try
    lost = doc["runs"][1]["outcome"]
    assert "lost the staged block" in lost and "nothing was loaded" in lost
    assert "still none; load again" in lost
    assert doc["run_uid"] == doc["runs"][-1]["run_uid"]
    figures = {k: v["value"] for k, v in doc["figures"].items()}
    assert (figures["tool.loads"], figures["tool.loads_failed"]) == (2, 1)
    assert figures["tool.half_loaded_reported"] == 0
    assert figures["tool.failed_load_changed_block"] == 0
    assert figures["tool.active_is_loaded"] == 1
    assert figures["auto.azimuth_vs_floor"] <= 1.5  # the calibration's own figures kept
    assert "measure.azimuth_error" in figures  # and the judged verification's


@pytest.mark.slow
def test_a_worn_eeprom_cell_fails_the_case_on_the_sub_memory_itself(tmp_path: Path) -> None:
    text = TOOL_LOOP.read_text().replace("cal_power_loss_after_chunks = 2",
                                         "cal_worn_cell = 60")
    doc = run_case(CaseSpec(str(scenario_file(tmp_path, text)), 0, str(tmp_path)))
    assert doc["error"] is None and not doc["passed"]
    loads = [r for r in doc["runs"] if r["step"] == "before 2 tool-load"]
    assert [r["status"] for r in loads] == ["failed", "failed"]
    assert all("read-back mismatch" in r["outcome"] for r in loads)
    assert doc["status"] is None and doc["outcome"].startswith("not run: before 2 tool-load")
    checks = by_name(doc)
    assert not checks["status"]["passed"]
    assert not checks["before 2 tool-load: status"]["passed"]
    assert not checks["tool.failed_load_changed_block <= 0"]["passed"]  # the cell is worn
    assert not checks["the repeated load left its block active"]["passed"]
    assert checks["tool.half_loaded_reported <= 0"]["passed"]  # never reported as loaded
    assert doc["kept"]  # the failing case keeps its store and report
