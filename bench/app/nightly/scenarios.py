"""Nightly scenario files: a simulated-bench scenario plus a ``[nightly]`` table that says
which procedure runs, what outcome is expected and which checks (with limits) apply.

    [nightly]
    procedure = "multi-position"
    summary = "clean MEMS sensor"
    parameters = { methods = ["lm", "auto"] }       # the procedure's --set values
    expect = { status = "finished", verdict = "none" }
    link = { byte_drop_probability = 0.001 }        # sensor line faults the scenario lacks
    [[nightly.inject]]                              # CRC-valid frames the sub did not sample
    after_samples = 300                             # … once this many samples were recorded
    frames = 5
    seq_offset = 7
    [[nightly.checks]]
    metric = "auto.azimuth_vs_floor"                # a figure of the case (nightly.case)
    max = 1.5                                       # or min; a number or "tolerance.<key>"
    [[nightly.before]]                              # runs first, in order, on the same bench
    procedure = "multi-position"                    # and store (a case of several runs)
    parameters = { methods = ["auto"] }
    expect = { status = "finished" }                # default; the case stops if it is not met
    [[nightly.before]]
    procedure = "tool-load"                         # `magbench tool load` of the latest
    attempts = 2                                    # calibration before it; a run that ends
                                                    # otherwise than expected is repeated, up
                                                    # to this many runs (default 1)

The procedure, its expectation, checks and injections are of the last run, the one judged;
the runs ``before`` it are checks of their own (``before <n> <procedure>: status``).
The rest of the file is an ordinary scenario (``sim_drivers/scenario.py``); its ``seed`` is
the base seed, seed N of the campaign adds N to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.errors import UserInputError
from bench.outcomes import END_STATUSES, RUN_VERDICTS
from procedures import get_procedure

DEFAULT_DIR = Path(__file__).resolve().parents[3] / "sim_drivers" / "scenarios" / "nightly"
_NIGHTLY = {"procedure", "summary", "parameters", "expect", "link", "inject", "checks",
            "before"}
_BEFORE = {"procedure", "parameters", "expect", "attempts"}
TOOL_LOAD = "tool-load"  # not a registered procedure: the block comes from the run before
_CHECK = {"metric", "max", "min", "name"}
_INJECT = {"after_samples", "frames", "seq_offset", "t_offset_us", "m_uT"}
_LINK = {"byte_drop_probability"}


@dataclass(frozen=True)
class Check:
    """One check of a case: ``metric`` against ``limit`` (``op`` is <= or >=)."""

    name: str
    metric: str
    op: str
    limit: float | str  # a number, or "tolerance.<key>" of the bench configuration


@dataclass(frozen=True)
class Injection:
    after_samples: int
    frames: int = 1
    seq_offset: int = 0
    t_offset_us: int = 0
    m_uT: tuple[float, float, float] = (20.0, -2.0, 45.0)


@dataclass(frozen=True)
class Step:
    """A run before the judged one: ``attempts`` runs at most until it ends as expected."""

    procedure: str
    parameters: dict[str, Any]
    expect_status: str = "finished"
    expect_verdict: str | None = None
    attempts: int = 1

    def overrides(self, seed: int) -> list[str]:
        return _overrides(self.procedure, self.parameters, seed)


@dataclass(frozen=True)
class NightlyScenario:
    name: str  # the file's stem
    path: Path
    summary: str
    procedure: str
    parameters: dict[str, Any]
    expect_status: str
    expect_verdict: str | None
    scenario: dict[str, Any]  # the simulated bench's part, for scenario_from_dict
    checks: tuple[Check, ...] = ()
    injections: tuple[Injection, ...] = ()
    byte_drop_probability: float = 0.0
    base_seed: int = field(default=0)
    before: tuple[Step, ...] = ()

    def overrides(self, seed: int) -> list[str]:
        """The procedure's ``key=value`` strings for campaign seed ``seed``."""
        return _overrides(self.procedure, self.parameters, seed)


def _overrides(procedure: str, parameters: dict[str, Any], seed: int) -> list[str]:
    params = dict(parameters)
    fields = get_procedure(procedure).Parameters.model_fields
    if "seed" in fields and "seed" not in params:
        params["seed"] = seed
    return [f"{k}={','.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in params.items()]


def load_dir(directory: Path, only: str | None = None) -> list[NightlyScenario]:
    """Every ``*.toml`` of ``directory`` (sorted by name), or the one named ``only``."""
    if not directory.is_dir():
        raise UserInputError(f"{directory}: no such scenario directory")
    files = sorted(directory.glob("*.toml"))
    if only is not None:
        files = [f for f in files if f.stem == only]
        if not files:
            names = ", ".join(f.stem for f in sorted(directory.glob("*.toml")))
            raise UserInputError(f"--only {only}: no such nightly scenario; choose one of "
                                 f"{names}")
    if not files:
        raise UserInputError(f"{directory}: no nightly scenario files (*.toml)")
    return [load(f) for f in files]


def load(path: Path) -> NightlyScenario:
    """One nightly scenario file; a mistake raises one UserInputError naming the key."""
    from sim_drivers.scenario import read_toml

    doc = read_toml(path)
    try:
        return _parse(path, doc)
    except KeyError as exc:
        raise UserInputError(f"{path}: [nightly] missing key {exc}") from None
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"{path}: {exc}") from None


def _parse(path: Path, doc: dict[str, Any]) -> NightlyScenario:
    from sim_drivers.scenario import scenario_from_dict

    nightly = doc.pop("nightly", None)
    if not isinstance(nightly, dict):
        raise ValueError("a nightly scenario needs a [nightly] table")
    _keys(nightly, _NIGHTLY, "[nightly]")
    scenario_from_dict(dict(doc))  # the simulated part must be valid on its own
    procedure = get_procedure(str(nightly["procedure"]))
    params = dict(nightly.get("parameters", {}))
    procedure.resolve(NightlyScenario(path.stem, path, "", procedure.name, params, "finished",
                                      None, doc).overrides(0))
    status, verdict = _expect(nightly, "[nightly]")
    link = dict(nightly.get("link", {}))
    _keys(link, _LINK, "[nightly] link")
    p_drop = float(link.get("byte_drop_probability", 0.0))
    if not 0.0 <= p_drop <= 1.0:
        raise ValueError("[nightly] link.byte_drop_probability must lie in [0, 1]")
    checks = tuple(_check(item, i) for i, item in enumerate(nightly.get("checks", [])))
    injections = []
    for i, item in enumerate(nightly.get("inject", [])):
        _keys(item, _INJECT, f"[[nightly.inject]] #{i}")
        injections.append(Injection(int(item["after_samples"]), int(item.get("frames", 1)),
                                    int(item.get("seq_offset", 0)),
                                    int(item.get("t_offset_us", 0)),
                                    tuple(item.get("m_uT", Injection.m_uT))))
    before = tuple(_step(item, i) for i, item in enumerate(nightly.get("before", [])))
    for i, step in enumerate(before):
        if step.procedure == TOOL_LOAD and \
                not any(s.procedure == "multi-position" for s in before[:i]):
            raise ValueError(f"[[nightly.before]] #{i}: tool-load loads the calibration of a "
                             "multi-position step before it; there is none")
    return NightlyScenario(path.stem, path, str(nightly.get("summary", path.stem)),
                           procedure.name, params, status, verdict, doc, checks,
                           tuple(injections), p_drop, int(doc.get("seed", 0)), before)


def _expect(section: dict[str, Any], where: str) -> tuple[str, str | None]:
    expect = dict(section.get("expect", {}))
    _keys(expect, {"status", "verdict"}, f"{where} expect")
    status = str(expect.get("status", "finished"))
    verdict = expect.get("verdict")
    if status not in END_STATUSES:
        raise ValueError(f"{where} expect.status must be one of {', '.join(END_STATUSES)}")
    if verdict is not None and verdict not in RUN_VERDICTS:
        raise ValueError(f"{where} expect.verdict must be one of {', '.join(RUN_VERDICTS)}")
    return status, verdict


def _step(item: dict[str, Any], i: int) -> Step:
    where = f"[[nightly.before]] #{i}"
    _keys(item, _BEFORE, where)
    name, params = str(item["procedure"]), dict(item.get("parameters", {}))
    if name == TOOL_LOAD:
        if params:
            raise ValueError(f"{where}: tool-load takes no parameters (it loads the latest "
                             "calibration run before it)")
    else:
        get_procedure(name).resolve(_overrides(name, params, 0))
        name = get_procedure(name).name
    attempts = item.get("attempts", 1)
    if isinstance(attempts, bool) or not isinstance(attempts, int) or not 1 <= attempts <= 5:
        raise ValueError(f"{where}: attempts must be a whole number from 1 to 5")
    return Step(name, params, *_expect(item, where), attempts)


def _check(item: dict[str, Any], i: int) -> Check:
    _keys(item, _CHECK, f"[[nightly.checks]] #{i}")
    if ("max" in item) == ("min" in item):
        raise ValueError(f"[[nightly.checks]] #{i}: give exactly one of max or min")
    op, limit = ("<=", item["max"]) if "max" in item else (">=", item["min"])
    if isinstance(limit, str):
        if not limit.startswith("tolerance."):
            raise ValueError(f"[[nightly.checks]] #{i}: a limit is a number or "
                             "'tolerance.<key>'")
    elif isinstance(limit, bool) or not isinstance(limit, int | float) or \
            not math.isfinite(limit):
        raise ValueError(f"[[nightly.checks]] #{i}: the limit must be a finite number")
    metric = str(item["metric"])
    name = str(item.get("name", f"{metric} {op} {limit}"))
    return Check(name, metric, op, limit if isinstance(limit, str) else float(limit))


def _keys(section: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(section) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}; allowed: "
                         f"{', '.join(sorted(allowed))}")
