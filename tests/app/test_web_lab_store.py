"""``magbench web --lab``: the pages over the lab store (a real PostgreSQL), two benches
synced into it, read through the reader protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from helpers.lab_bench import record_run, test_sealer, write_config
from helpers.web_store import document, files
from starlette.testclient import TestClient

from bench.app import cli
from bench.app.web.app import create_app
from bench.app.web.lab_source import LabSource
from bench.config import load_config
from bench.store import Store

pytestmark = pytest.mark.postgres


@pytest.fixture
def lab(tmp_path: Path, lab_url: str) -> dict[str, Any]:
    """B2 (two sealed runs, a draft certificate, a run left running) and B3 (one unsealed
    run), both registered and synced."""
    uids: dict[str, list[str]] = {}
    configs = {}
    for code in ("B2", "B3"):
        path = tmp_path / f"{code}.sqlite"
        with Store.open(path) as store:
            if code == "B2":
                sealer = test_sealer()
                uids[code] = [record_run(store, 40, code=code, sealer=sealer),
                              record_run(store, 20, code=code, sealer=sealer)]
                store.add_certificate("TCL-2026-0001", uids[code][1],
                                      document("TCL-2026-0001", uids[code][1], "SIM-1"),
                                      files("TCL-2026-0001"))
                record_run(store, 5, code=code, end=False)
            else:
                uids[code] = [record_run(store, 10, code=code)]
        configs[code] = write_config(tmp_path, path, code, lab_url)
        assert cli.main(["lab", "register", "--config", str(configs[code])]) == 0
        assert cli.main(["sync", "--once", "--config", str(configs[code])]) == 0
    return {"uids": uids, "config": configs["B2"]}


@pytest.fixture
def client(lab: dict[str, Any]):
    source = LabSource.connect(load_config(lab["config"]), None)
    with TestClient(create_app(source)) as c:
        yield c
    source.close()


def test_every_station_arrived_runs(client: TestClient, lab: dict[str, Any]) -> None:
    text = client.get("/runs").text
    for code, uids in lab["uids"].items():
        for uid in uids:
            assert f'href="/runs/{uid}"' in text, (code, uid)
    assert "3 runs" in text  # the running one has not arrived
    b3 = client.get("/runs?station=B3").text
    assert lab["uids"]["B3"][0] in b3 and lab["uids"]["B2"][0] not in b3


def test_filters_in_the_lab(client: TestClient, lab: dict[str, Any]) -> None:
    assert "2 runs" in client.get("/runs?station=B2&sub=SIM-1&verdict=pass").text
    assert "0 runs" in client.get("/runs?procedure=verification").text
    assert client.get("/runs?page=2").status_code == 404


def test_run_certificate_and_benches(client: TestClient, lab: dict[str, Any]) -> None:
    uid = lab["uids"]["B2"][1]
    run = client.get(f"/runs/{uid}").text
    assert "sealed by bench test key" in run and "TCL-2026-0001" in run
    assert client.get(f"/runs/{uid}/report").status_code == 200
    cert = client.get("/certificates/TCL-2026-0001").text
    assert f'href="/runs/{uid}"' in cert and "not approved yet" in cert
    assert client.get("/certificates/TCL-2026-0001/TCL-2026-0001.dcc.xml").content == b"<dcc/>"
    assert "TCL-2026-0001" in client.get("/approvals").text
    benches = client.get("/benches").text
    assert "B2" in benches and "B3" in benches and "Bench B3" in benches
    assert client.get("/runs/B2:R-20200101-0001").status_code == 404
    assert client.get("/nightly").status_code == 200


def test_the_session_cannot_write(client: TestClient) -> None:
    import psycopg

    source = client.app.state.web.source
    with pytest.raises(psycopg.errors.ReadOnlySqlTransaction):
        source.conn.execute("DELETE FROM heartbeats")
