"""A demo lab for the web pages as a lab has it: the approval lab's three sealed lock-step
runs (``helpers.approval_lab``), one certificate approved by Dr Ada Lane through the CLI and
one draft waiting, and nightly trends.  ``web_lab`` is a module-scoped fixture."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from bench.store import Store
from bench.store.schema import TrendRow
from helpers.approval_lab import ADA, ADA_PW, issue_draft, lab, magbench  # noqa: F401


@pytest.fixture(scope="module")
def web_lab(lab: dict[str, Any]) -> Iterator[dict[str, Any]]:  # noqa: F811
    out = lab["folder"] / "certificates"
    approved = issue_draft(lab, out)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MAGBENCH_KEY_PASSPHRASE", ADA_PW)
        code, _, err = magbench("certificate", "approve", approved, "--approver", ADA,
                                "--config", str(lab["config"]), "--out", str(out))
    assert code == 0, err
    draft = issue_draft(lab, out)
    with Store.open(lab["store"]) as store:
        store.add_trends(TrendRow(f"2026-12-{d:02d}", "nightly", case, metric,
                                  value * (1 + 0.05 * (d % 3)), "deg", "lower", "0.1.0")
                         for d in range(1, 11)
                         for case in ("azimuth-sweep/seed-1", "drilling-sim/seed-2")
                         for metric, value in (("auto.azimuth_deg", 0.02),
                                               ("floor.azimuth_deg", 0.015),
                                               ("auto.field_rms_nT", 12.0),
                                               ("floor.field_rms_nT", 9.0),
                                               ("auto.solve_s", 0.3),
                                               ("link.frames_lost", 1.0)))
    yield {**lab, "approved": approved, "draft": draft}
