"""A store's identity (its ``store_uid``, made once) and run uids with a station code."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from bench.config import RUN_UID_PATTERN, config_from_dict
from bench.store import Store
from drivers import sensor_calblock as cb

UUID4 = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")


def _run(store: Store, code: str | None = None) -> str:
    config = {"station": {"name": "Bench 2", "code": code}}
    return store.create_run("noise-check", "1", {}, config, {}, "op").uid


def test_a_store_gets_its_uid_once_and_a_copy_keeps_it(tmp_path: Path) -> None:
    with Store.open(tmp_path / "a.sqlite") as a:
        uid = a.store_uid()
    with Store.open(tmp_path / "a.sqlite") as a, Store.open(tmp_path / "b.sqlite") as b:
        assert a.store_uid() == uid and UUID4.match(uid)
        assert b.store_uid() != uid
    shutil.copy(tmp_path / "a.sqlite", tmp_path / "copy.sqlite")
    with Store.open(tmp_path / "copy.sqlite") as copy:
        assert copy.store_uid() == uid


def test_the_identity_cannot_be_changed(store: Store) -> None:
    with pytest.raises(Exception, match="append-only"), store._tx() as conn:
        conn.execute("UPDATE store_identity SET store_uid = 'x'")


def test_a_station_code_goes_into_new_run_uids_counted_apart(store: Store) -> None:
    coded = [_run(store, "B2"), _run(store, "B2")]
    plain = [_run(store), _run(store)]
    day = coded[0][2:10]
    assert coded == [f"R-{day}-B2-0001", f"R-{day}-B2-0002"]
    assert plain == [f"R-{day}-0001", f"R-{day}-0002"]
    assert _run(store, "12") == f"R-{day}-12-0001"  # an all-digit code counts apart too
    assert _run(store) == f"R-{day}-0003"
    assert all(re.fullmatch(RUN_UID_PATTERN, u) for u in coded + plain)
    assert store.get_run(coded[1].lower()).uid == coded[1]


def test_a_bad_station_code_is_one_line() -> None:
    with pytest.raises(ValueError, match=r"^\[station\] code = 'B-2': has the wrong form "
                                         r"\(1 to 6 capital letters or digits, e.g. B2\)$"):
        config_from_dict({"station": {"code": "B-2"}})


def test_a_coded_run_uid_fits_the_subs_calibration_block() -> None:
    block = cb.CalBlock(K=(1, 0, 0, 0, 1, 0, 0, 0, 1), b=(0, 0, 0), serial="SIM-1",
                        run_uid="R-20261222-B2-0001")
    assert cb.decode(block.encode()).run_uid == "R-20261222-B2-0001"
    plain = cb.CalBlock(**{**block.__dict__, "run_uid": "R-20261222-0001"})
    assert cb.decode(plain.encode()).run_uid == "R-20261222-0001"
    long = cb.CalBlock(**{**block.__dict__, "run_uid": "R-20261222-ABCD-0001"})
    with pytest.raises(cb.CalBlockError, match="longer than 16"):
        long.encode()
