"""The store's file on a bad day: empty, foreign, on a disk that fills, on read-only media,
and exports that fail half way.

A full disk is SQLite's own SQLITE_FULL, made with ``PRAGMA max_page_count`` on the
connection that writes (a cap on the file's size: every write that needs a new page fails
as it would on a full disk), on real runs of the simulated bench in lock-step.  A full
file system for an export is ``/dev/full``.  Read-only media: a copy of a store in a
folder chmod 0o555 (file 0o444); as root that does not stop writes, so the command then
runs as an unprivileged user, and the read-only open is also tested in-process by its own
switch, whoever runs the tests.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import run, when_recorded

import bench.store.files as store_module
from bench.app import cli
from bench.app.bench_factory import table_at_rest
from bench.errors import StoreWriteError, UserInputError
from bench.ports import Sample
from bench.reference.samples import load_csv
from bench.run.records import RunEnded, RunStarted
from bench.run.store_subscriber import StoreSubscriber, is_full
from bench.store import FREE_SPACE_MARGIN_BYTES, RunRef, Store
from sim_drivers.datasets import full_attitude

REPO = Path(__file__).resolve().parents[2]
MAGBENCH = [sys.executable, "-m", "bench.app.cli"]


def magbench(*args: str, cwd: Path, as_user: tuple[str, ...] = ()
             ) -> subprocess.CompletedProcess:
    """``as_user``: a command prefix that runs magbench as another user."""
    return subprocess.run([*as_user, *MAGBENCH, *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("magbench: error:"), err
    assert "Traceback" not in err
    return lines[0]


def new_run(store: Store) -> RunRef:
    return store.create_run("noise-check", "1", {}, {}, {"sensor": {"serial": "SN-1"}}, "op")


def add_samples(store: Store, run: RunRef, n: int = 40, segment: str = "rev 1") -> None:
    data = full_attitude(n=n).samples
    with store.sample_writer(run) as writer:
        writer.add([Sample(1000.0 + t, t, i, tuple(map(float, data.g[i])),
                           tuple(map(float, data.m[i])), 20.0, 0, 0.0, 0.0, 1e-3, segment)
                    for i, t in enumerate(map(float, data.t_s))])


def cap(store: Store) -> None:
    """The store's file may not grow any more: the next write needing a page fails with
    SQLITE_FULL, as on a full disk."""
    with store._lock:
        pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
        store._conn.execute(f"PRAGMA max_page_count = {pages}")


def fill(store: Store, table: str = "audit") -> None:
    """Cap the file, then fill the free room of ``table``'s pages, so that the next row
    written there fails."""
    cap(store)
    with store._lock:
        for _ in range(100_000):
            try:
                store._conn.execute(f"INSERT INTO {table} (t, actor, action) VALUES ('t', 'x', "
                                    "'fill')" if table == "audit" else
                                    f"INSERT INTO {table} (run_id, t, kind, message) VALUES "
                                    "(1, 't', 'info', 'x')")
            except sqlite3.OperationalError as exc:
                assert is_full(exc), exc
                return
    raise AssertionError(f"{table} never filled up")


def config_for(tmp_path: Path, store_path: Path) -> Path:
    cfg = tmp_path / "bench.toml"
    cfg.write_text(f'[store]\npath = "{store_path}"\n')
    return cfg


# --- empty and foreign files ---------------------------------------------------------------
def test_an_empty_file_is_refused_and_left_as_it_is(tmp_path: Path, capsys) -> None:
    path = tmp_path / "magbench.sqlite"
    path.touch()
    for opener in (Store.open, Store.open_reader,
                   lambda p: Store.open(p, read_only=True, immutable=True)):
        with pytest.raises(UserInputError) as info:
            opener(path)
        assert str(path) in str(info.value) and "empty (0 bytes)" in str(info.value)
        assert "restore it from a backup" in str(info.value)
    assert path.stat().st_size == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["magbench.sqlite"]
    assert cli.main(["runs", "--config", str(config_for(tmp_path, path))]) == 2
    assert "empty (0 bytes)" in one_error_line(capsys.readouterr().err)
    assert path.stat().st_size == 0


def test_a_file_that_is_not_sqlite_is_one_line_naming_it(tmp_path: Path, capsys) -> None:
    path = tmp_path / "runs.sqlite"
    path.write_text("t_s,gx,gy,gz,mx,my,mz\n")
    assert cli.main(["runs", "--config", str(config_for(tmp_path, path))]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(path) in line and "not a magbench store" in line and "new file name" in line


def test_a_new_store_appears_complete_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    """It is built under another name and linked into place: opened at the same moment by
    several threads, each gets the one store, made once."""
    path = tmp_path / "data" / "magbench.sqlite"
    start = threading.Barrier(4)
    errors: list[BaseException] = []

    def opener() -> None:
        start.wait()
        try:
            Store.open(path).close()
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=opener) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert [p.name for p in path.parent.iterdir()] == ["magbench.sqlite"]
    with Store.open(path) as store:
        assert [e.action for e in store.audit()] == ["store.create"]


# --- free space -------------------------------------------------------------------------------
def test_the_free_space_check_names_the_space_the_margin_and_the_folder(store: Store) -> None:
    assert store.check_free_space(margin_bytes=0) == store.free_bytes()
    with pytest.raises(UserInputError) as info:
        store.check_free_space(margin_bytes=store.free_bytes() * 2 + 1)
    assert str(store.path.resolve().parent) in str(info.value)
    assert "free" in str(info.value) and "[store] path" in str(info.value)
    assert FREE_SPACE_MARGIN_BYTES == 200 * 2**20


@pytest.mark.slow
def test_a_run_is_refused_before_anything_is_recorded_when_space_is_short(
        bench, store: Store, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Store, "free_bytes", lambda self: 50 * 2**20)
    with pytest.raises(UserInputError) as info:
        run(bench, store, "noise-check", "samples=20")
    message = str(info.value)
    assert message.startswith("only 50 MB free in ") and "below the 200 MB a run needs" \
        in message and str(store.path.resolve().parent) in message
    assert store.list_runs() == []
    monkeypatch.undo()
    assert run(bench, store, "noise-check", "samples=20").status == "finished"


def ended_as_the_message_says(message: str, status: str) -> None:
    """The disk fills while the run writes, and its end needs a page or two more (the audit
    row and the chain link of ``run.end``): whether the room left after the last batch that
    fit holds them depends on the batch sizes, i.e. on how much bench time passed per 0.5 s
    commit of wall time — on the machine's load.  Both endings are the documented ones: the
    end recorded failed, or not recorded and said so (the next start marks it interrupted)."""
    if "recorded failed" in message:
        assert status == "failed", (status, message)
    else:
        assert "its end could not be recorded (the next start marks it interrupted)" in message
        assert status == "running", (status, message)


# --- the disk fills during a run --------------------------------------------------------------
@pytest.mark.slow
def test_a_disk_full_mid_run_fails_the_run_keeps_its_samples_and_stops_the_table(
        bench, store: Store) -> None:
    committed: list[int] = []

    def disk_full() -> None:
        for writer in list(store._writers):
            writer.flush()  # what was taken so far is on disk ...
        committed.append(store.list_runs(1)[0].sample_count)
        cap(store)  # ... and then the disk is full

    with pytest.raises(StoreWriteError) as info:
        # the paper's 60 s revolution: the writer meets the full disk on its next commit (0.5 s
        # of wall time later), which must come well before the revolution's end
        run(bench, store, "azimuth-sweep", "magnet_positions=1", "methods=lm",
            subscribers=[when_recorded("rev 1", 200, disk_full)])
    message = str(info.value)
    assert "\n" not in message
    assert "store full: database or disk is full" in message and str(store.path) in message
    assert "the table is stopped" in message, message
    stored = store.list_runs(1)[0]
    ended_as_the_message_says(message, stored.status)
    if stored.status == "failed":
        assert stored.verdict == "none"
        assert stored.outcome == "store full: database or disk is full"
    assert committed[0] >= 200 and stored.sample_count >= committed[0]
    assert f"the {stored.sample_count} samples committed before it are kept" in message
    assert len(store.sample_rows(stored.ref, ["rev 1"])) >= 200
    assert table_at_rest(bench)


def test_a_disk_full_from_the_first_record_still_ends_the_run_failed(store: Store) -> None:
    """The case that once left a run `running` with 0 samples: its very first event cannot
    be written; the end still is (it changes a row in place)."""
    sub = StoreSubscriber(store)
    ref = sub.open_run("noise-check", "1", {}, {}, {}, "op", "bay 1")
    fill(store, "events")
    with pytest.raises(StoreWriteError, match="store full"):
        sub(RunStarted(run=ref.uid, t_s=0.0, procedure="noise-check", procedure_version="1",
                       parameters={}, station="bay 1", operator="op", sensor={},
                       turntable={}, software_version="x"))
    sub(RunEnded(run=ref.uid, t_s=1.0, status="finished", outcome="completed",
                 verdict="pass"))  # never raises: the engine's teardown goes on
    stored = store.get_run(ref)
    assert (stored.status, stored.verdict) == ("failed", "none")
    assert stored.outcome == "store full: database or disk is full"
    error = sub.error()
    assert error is not None and "no samples were stored" in str(error) \
        and "recorded failed" in str(error)


@pytest.mark.slow
def test_a_disk_full_run_through_the_cli_is_one_line_and_exit_1(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """As the technician sees it (the CLI in-process): the store capped a few pages above
    its size at open."""
    _open = Store.open.__func__

    def capped(cls, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        s = _open(cls, *a, **k)
        n = s._conn.execute("PRAGMA page_count").fetchone()[0]
        s._conn.execute(f"PRAGMA max_page_count = {n + 8}")
        return s

    monkeypatch.chdir(tmp_path)
    with monkeypatch.context() as m:
        m.setattr(Store, "open", classmethod(capped))
        code = cli.main(["run", "azimuth-sweep", "--sim", "--lockstep", "--set", "methods=lm",
                         "--set", "magnet_positions=1"])  # 60 s: it fills mid-revolution
    out, err = capsys.readouterr()
    assert code == 1, out + err
    line = one_error_line(err)
    assert "store full: database or disk is full" in line, line
    with Store.open(tmp_path / "magbench-data" / "magbench.sqlite") as store:
        stored = store.list_runs(1)[0]
    ended_as_the_message_says(line, stored.status)
    assert cli.main(["runs"]) == 0
    assert f" {stored.status} " in capsys.readouterr().out
    if stored.status == "failed":
        assert stored.outcome.startswith("store full:")


# --- exports ----------------------------------------------------------------------------------
def test_an_export_onto_a_full_disk_leaves_neither_part_nor_half_file(store: Store,
                                                                       tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full (Linux) for a file system that is full")
    ref = new_run(store)
    add_samples(store, ref, n=2000)
    out = tmp_path / "run.csv"
    part = tmp_path / "run.csv.part"
    part.symlink_to("/dev/full")  # where save_csv writes first: every write is ENOSPC
    with pytest.raises(UserInputError, match="cannot write the CSV .*No space left"):
        store.export_csv(ref, out)
    assert not part.exists() and not part.is_symlink() and not out.exists()
    assert "export.csv" not in [e.action for e in store.audit(ref)]


def test_an_export_onto_a_folder_leaves_no_part_file(store: Store, tmp_path: Path) -> None:
    ref = new_run(store)
    add_samples(store, ref)
    out = tmp_path / "run.csv"
    out.mkdir()  # the rename at the end fails: the rows were written by then
    with pytest.raises(UserInputError, match="cannot write the CSV"):
        store.export_csv(ref, out)
    assert not (tmp_path / "run.csv.part").exists()
    assert out.is_dir() and list(out.iterdir()) == []


def test_an_export_the_store_cannot_audit_is_not_left_behind(store: Store,
                                                             tmp_path: Path) -> None:
    ref = new_run(store)
    add_samples(store, ref)
    fill(store, "audit")
    out = tmp_path / "run.csv"
    with pytest.raises(UserInputError, match="not exported: the store could not record"):
        store.export_csv(ref, out)
    assert not out.exists() and not (tmp_path / "run.csv.part").exists()


# --- read-only stores -------------------------------------------------------------------------
@pytest.fixture
def left_running(tmp_path: Path) -> Path:
    """A store with one finished run and one its (dead) process left running."""
    path = tmp_path / "made" / "magbench.sqlite"
    with Store.open(path) as store:
        done = new_run(store)
        add_samples(store, done)
        store.finish_run(done, "finished", "completed", "pass")
        left = new_run(store)
        add_samples(store, left, n=30)
    raw = sqlite3.connect(path)
    with raw:
        raw.execute("UPDATE runs SET pid = 2147483647 WHERE id = ?", (left.id,))
    raw.close()
    return path


def read_only_copy(source: Path, folder: Path) -> Path:
    folder.mkdir(parents=True)
    copy = folder / source.name
    shutil.copy(source, copy)
    copy.chmod(0o444)
    folder.chmod(0o555)
    return copy


def test_a_read_only_open_changes_nothing_and_leaves_running_runs_alone(
        left_running: Path, tmp_path: Path) -> None:
    copy = read_only_copy(left_running, tmp_path / "ro")
    before = copy.read_bytes()
    try:
        with Store.open(copy, read_only=True, immutable=True) as store:
            assert store.read_only and store.notes
            runs = store.list_runs()
            assert [r.status for r in runs] == ["running", "finished"]
            assert store.mark_interrupted() == []
            assert [r.sample_count for r in runs] == [30, 40]
            out = tmp_path / "out.csv"
            assert store.export_csv(runs[1].ref, out) == 40  # not audited: cannot be
            assert len(load_csv(out)) == 40
            with pytest.raises(sqlite3.OperationalError, match="readonly"):
                store.add_event(runs[0].ref, "info", "x")
        assert copy.read_bytes() == before
        assert [p.name for p in copy.parent.iterdir()] == [copy.name]  # no -wal, no -shm
    finally:
        copy.parent.chmod(0o755)


def test_a_read_only_open_reads_the_commits_still_in_the_wal(tmp_path: Path) -> None:
    """A store copied while it was being written: its last commits are in the -wal file,
    which an immutable open would not read; mode=ro does where the -shm is there."""
    path = tmp_path / "live" / "magbench.sqlite"
    folder = tmp_path / "copy"
    folder.mkdir()
    with Store.open(path) as store:
        store._conn.execute("PRAGMA wal_autocheckpoint = 0")
        ref = new_run(store)
        add_samples(store, ref)
        for suffix in ("", "-wal", "-shm"):
            shutil.copy(f"{path}{suffix}", folder / f"magbench.sqlite{suffix}")
    with Store.open(folder / "magbench.sqlite", read_only=True, immutable=True) as copy:
        assert [(r.uid, r.sample_count) for r in copy.list_runs()] == [(ref.uid, 40)]


def test_read_commands_fall_back_to_read_only_where_the_store_cannot_be_written(
        left_running: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """The commands' own choice, made here as a non-root user's kernel would make it for a
    folder 0o555 (root may write anywhere, so ``os.access`` says yes to root)."""
    copy = read_only_copy(left_running, tmp_path / "ro")
    try:
        monkeypatch.setattr(store_module, "_writable",
                            lambda p: bool(Path(p).stat().st_mode & 0o200))
        cfg = str(config_for(tmp_path, copy))
        assert cli.main(["runs", "--config", cfg]) == 0
        out, err = capsys.readouterr()
        lines = out.splitlines()
        assert lines[1].split()[2] == "running?" and lines[2].split()[2:4] == ["finished",
                                                                                "PASS"]
        assert err.startswith("magbench: note: ") and "read-only" in err
        uid = lines[1].split()[0]
        assert cli.main(["show", uid, "--config", cfg]) == 0
        assert "status running? " in capsys.readouterr().out
        out_csv = tmp_path / "left.csv"
        assert cli.main(["export", uid, "--csv", str(out_csv), "--config", cfg]) == 0
        assert "not in the audit trail" in capsys.readouterr().out
        assert len(load_csv(out_csv)) == 30
        assert [p.name for p in copy.parent.iterdir()] == [copy.name]
    finally:
        copy.parent.chmod(0o755)


@pytest.fixture
def world_readable_folder() -> Iterator[Path]:
    """A folder another user can reach (pytest's tmp_path is private to its user)."""
    folder = Path(tempfile.mkdtemp(prefix="magbench-ro-"))
    folder.chmod(0o755)
    try:
        yield folder
    finally:
        for p in [folder, *folder.rglob("*")]:
            if p.is_dir():
                p.chmod(0o755)
        shutil.rmtree(folder)


@pytest.mark.subprocess
def test_runs_show_export_read_a_store_in_a_read_only_folder(
        left_running: Path, world_readable_folder: Path) -> None:
    """The real thing: a store copied into a folder 0o555, read by a user who cannot write
    there (as root, user 65534 by ``setpriv``: root could write anyway)."""
    user: tuple[str, ...] = ()
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv to drop to another user; the "
                        "in-process test covers the read-only path")
        user = ("setpriv", "--reuid=65534", "--regid=65534", "--clear-groups")
        probe = magbench("--version", cwd=world_readable_folder, as_user=user)
        if probe.returncode != 0:
            pytest.skip("running as root and user 65534 cannot run magbench from here "
                        f"({probe.stderr.strip()[:200]}); the in-process test covers it")
    data = world_readable_folder / "bench"
    copy = read_only_copy(left_running, data / "magbench-data")
    data.chmod(0o555)
    out = magbench("runs", cwd=data, as_user=user)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[1].split()[2] == "running?"
    assert out.stderr.startswith("magbench: note:") and "Traceback" not in out.stderr
    uid = out.stdout.splitlines()[1].split()[0]
    show = magbench("show", uid, "--json", cwd=data, as_user=user)
    assert show.returncode == 0, show.stderr
    assert '"state": "running?"' in show.stdout and '"read_only": true' in show.stdout
    export = magbench("export", uid, "--csv", "x.csv", cwd=data, as_user=user)
    assert export.returncode == 2  # the folder is not writable for this user either
    assert "cannot write the CSV" in one_error_line(export.stderr.split("\n", 1)[1])
    assert sorted(p.name for p in data.iterdir()) == ["magbench-data"]
    assert sorted(p.name for p in copy.parent.iterdir()) == [copy.name]


# --- runs --limit -----------------------------------------------------------------------------
@pytest.mark.parametrize("limit", ["0", "-1"])
def test_runs_limit_below_one_is_refused(store: Store, tmp_path: Path, capsys,
                                         limit: str) -> None:
    new_run(store)
    cfg = str(config_for(tmp_path, store.path))
    assert cli.main(["runs", "--limit", limit, "--config", cfg]) == 2
    assert f"--limit must be ≥ 1 (got {limit})" in one_error_line(capsys.readouterr().err)
    assert cli.main(["runs", "--limit", "1", "--config", cfg]) == 0
    assert "no runs yet" not in capsys.readouterr().out
    with pytest.raises(ValueError, match="at least 1"):
        store.list_runs(0)
