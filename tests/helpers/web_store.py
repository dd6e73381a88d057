"""A store for the web pages' tests, built by hand in a fraction of a second: runs of two
procedures on two subs with every state, samples on one, a draft, an approved and a
withdrawn certificate (files made up, not rendered), nightly trends, and text with markup in
it where a page must escape it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from bench.outcomes import Measurement, Verdict
from bench.reference.samples import SampleSet
from bench.store import Store
from bench.store.schema import TrendRow
from helpers.store_content import rows_of, write

SCRIPT = "<script>alert(1)</script>"


def document(number: str, run_uid: str, serial: str, *, undecided: bool = False) -> dict:
    checks = [{"station": f"S{i:02d}", "quantity": "azimuth", "unit": "deg", "error": 0.1,
               "limit": 0.5, "U": 0.1, "verdict": "pass"} for i in range(1, 4)]
    if undecided:
        checks.append({"station": "S04", "quantity": "dip", "unit": "deg", "error": 0.24,
                       "limit": 0.25, "U": 0.05, "verdict": "undecided"})
    return {"number": number, "customer": f"Drillco Ltd {SCRIPT}\n1 Rig Road",
            "item": {"serial": serial}, "as_left": {"run": run_uid, "checks": checks},
            "coefficients": {"notes": ["thermal model off: the run spans 0.4 K"]},
            "conformity": "conforms", "recommendation": None}


def files(number: str) -> dict[str, bytes]:
    return {f"{number}.pdf": b"%PDF-1.7 draft", f"{number}.dcc.xml": b"<dcc/>",
            f"{number}.coefficients.json": b"{}"}


def build(path: Path) -> dict[str, Any]:
    """The store at ``path``; what the tests look for in it."""
    uids: dict[str, str] = {}
    with Store.open(path, actor="tester") as store:
        for i in range(7):
            procedure = "verification" if i % 2 else "multi-position"
            serial = "SN-100" if i < 4 else "SN-200"
            run = store.create_run(procedure, "1", {"i": i},
                                   {"station": {"code": "B2", "name": "bay 2"}},
                                   {"sensor": {"serial": serial}}, "alice" if i else SCRIPT)
            uids[f"run{i}"] = run.uid
            if i == 0:
                samples = _samples(300)
                write(store, run, rows_of(samples, "rev 1"))
                store.add_event(run, "log", f"operator note {SCRIPT}", level="info")
            if i == 1:
                store.add_measurement(run, Measurement.taken("azimuth", 0.12, "deg", -0.5,
                                                             0.5, "S01"))
            if i < 6:  # run6 stays running
                status = "aborted" if i == 5 else "finished"
                verdict = Verdict.FAIL if i == 3 else Verdict.PASS if status == "finished" \
                    else Verdict.NONE
                store.finish_run(run, status, "done", verdict)
        draft = store.add_certificate("TCL-2026-0001", uids["run1"],
                                      document("TCL-2026-0001", uids["run1"], "SN-100",
                                               undecided=True), files("TCL-2026-0001"))
        store.add_certificate("TCL-2026-0002", uids["run3"],
                              document("TCL-2026-0002", uids["run3"], "SN-100"),
                              files("TCL-2026-0002"))
        store.add_certificate_action("TCL-2026-0002", "approve", data={"pdf_sha256": "0" * 64},
                                     files={"approved/TCL-2026-0002.pdf": b"%PDF-1.7 signed",
                                            "approved/TCL-2026-0002.dcc.xml": b"<dcc/>"},
                                     actor="Dr Ada Lane")
        store.add_certificate("TCL-2026-0003", uids["run5"],
                              document("TCL-2026-0003", uids["run5"], "SN-200"),
                              files("TCL-2026-0003"))
        store.add_certificate_action("TCL-2026-0003", "withdraw", reason="wrong customer")
        store.add_trends(TrendRow(f"2026-12-{d:02d}", "nightly", "azimuth-sweep/seed-1",
                                  metric, value, "deg", "lower", "0.1.0")
                         for d in range(1, 8)
                         for metric, value in (("auto.azimuth_deg", 0.01 if d < 7 else 0.2),
                                               ("floor.azimuth_deg", 0.008)))
    return {"path": path, "uids": uids, "draft": draft.number}


def _samples(n: int) -> SampleSet:
    rng = np.random.default_rng(7)
    t = np.arange(n) * 0.01
    m = rng.normal(0, 1, (n, 3))
    m = 50.0 * m / np.linalg.norm(m, axis=1, keepdims=True)
    g = np.tile([0.0, 0.0, 9.81], (n, 1))
    return SampleSet(t, g, m)
