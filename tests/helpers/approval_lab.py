"""A certification lab for the approval tests and those built on them: keys with two approvers
(one of them the runs' operator), three sealed lock-step runs, the CLI in-process, a draft
issued.  ``lab`` is a module-scoped fixture: a test module imports it to use it."""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.app import cli
from bench.config import load_config
from bench.integrity.keys import KeyStore
from helpers.lab_runs import lab_runs, write_config

CA_PW, BENCH_PW, ADA_PW, TESTER_PW = "ca-secret", "bench-secret", "ada-secret", "t-secret"
ADA = "Dr Ada Lane"


def magbench(*args: str) -> tuple[int, str, str]:
    """The CLI in-process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(args))
    return code, out.getvalue(), err.getvalue()


def issue_draft(lab: dict[str, Any], out: Path, config: Path | None = None) -> str:
    out.mkdir(exist_ok=True)
    code, text, err = magbench("certificate", "issue", lab["runs"]["as_left"], "--customer",
                               "Drillco Ltd", "--received", dt.date.today().isoformat(),
                               "--config", str(config or lab["config"]), "--out", str(out))
    assert code == 0, err
    return re.search(r"certificate (TCL-\d{4}-\d{4})", text).group(1)


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Keys, two approvers (one of them the operator), three sealed runs."""
    folder = tmp_path_factory.mktemp("lab")
    config_path = write_config(folder)
    config = load_config(config_path)
    keys = KeyStore(folder / "keys")
    keys.init_lab(CA_PW, "Test calibration lab", "bench-1", BENCH_PW)
    keys.add_approver(ADA, "Technical manager", CA_PW, ADA_PW)
    keys.add_approver("tester", "Technician", CA_PW, TESTER_PW)  # also the runs' operator
    runs = lab_runs(config_path, keys.bench_signer(BENCH_PW))
    yield {"folder": folder, "config": config_path, "keys": keys, "runs": runs,
           "store": Path(config.store.path)}


def verify(pdf: Path, config: Path, keys: Path, *extra: str) -> tuple[int, str, str]:
    return magbench("certificate", "verify", str(pdf), "--config", str(config),
                    "--keys", str(keys), *extra)
