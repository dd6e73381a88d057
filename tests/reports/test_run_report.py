"""``magbench report``: a run as one self-contained HTML file, checked against the store.

Real lock-step runs (a short azimuth sweep; a multi-position calibration and a verification
of it) are made once for the module; every number the report shows is compared with what
the store holds, every image is decoded, and the command's file handling (no overwrite
without --force, atomic write, one-line errors) is driven through ``cli.main``.
"""

from __future__ import annotations

import base64
import html
import io
import re
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import run
from helpers.lab_runs import SHORT_CALIBRATION
from PIL import Image

from bench.app import cli
from bench.app.bench_factory import open_bench
from bench.config import BenchConfig, StoreConfig
from bench.reference import survey
from bench.reference.coverage import field_direction_coverage, visited_sections
from bench.reference.samples import SampleSet
from bench.store import Store
from reports import plots
from reports.html_report import completed_segments, render_run_report

SWEEP_FIGURES = {"circle", "field", "heading", "convergence", "coverage"}
MP_FIGURES = {"field", "coverage"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Iterator[SimpleNamespace]:
    """A sweep, a multi-position run and its verification, in one store."""
    folder = tmp_path_factory.mktemp("report")
    path = folder / "store.sqlite"
    config = BenchConfig(store=StoreConfig(path=str(path)))
    with Store.open(path) as store:
        with open_bench(config, sim=True, lockstep=True) as bench:
            sweep = run(bench, store, "azimuth-sweep", "magnet_positions=1",
                        "methods=lm,pso,auto", "iterations=30", "rate_deg_s=30")
            mp = run(bench, store, "multi-position", *SHORT_CALIBRATION)
            check = run(bench, store, "verification", "tilts_deg=30,90",
                        "azimuths_deg=0,180", "samples_per_station=5")
        for summary in (sweep, mp, check):
            assert summary.status == "finished", summary.outcome
        cfg = folder / "bench.toml"
        cfg.write_text(f'[store]\npath = "{path}"\n')
        yield SimpleNamespace(store=store, sweep=sweep, mp=mp, check=check, config=cfg)


def images(text: str) -> dict[str, bytes]:
    """Each figure's PNG, by its key (``<figure id="fig-KEY"><img src="data:...">``)."""
    found = re.findall(r'<figure id="fig-([a-z]+)"><img src="data:image/png;base64,'
                       r'([A-Za-z0-9+/=]+)"', text)
    return {key: base64.b64decode(data, validate=True) for key, data in found}


def assert_self_contained(text: str) -> None:
    refs = re.findall(r'(?:src|href)\s*=\s*["\']?([^"\' >]+)', text, flags=re.I)
    assert refs and all(r.startswith("data:image/png;base64,") for r in refs), refs[:3]
    assert not re.search(r"https?://", text.replace("http://www.w3.org", ""))
    for tag in ("<script", "<link", "<iframe", "@import", "url("):
        assert tag not in text.lower()


def assert_print_sized_png(png: bytes) -> None:
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    image = Image.open(io.BytesIO(png))
    image.load()
    assert image.size[0] == round(plots.WIDTH_IN * plots.DPI)  # 7 in wide on paper
    assert 300 < image.size[1] < 12 * plots.DPI


def stored_parameters(text: str) -> dict[tuple[str, str], tuple[float, str]]:
    cells = re.findall(r'<td class="num" data-method="([^"]+)" data-param="([^"]+)" '
                       r'data-value="([^"]+)" title="[^"]+">([^<]+)</td>', text)
    return {(m, p): (float(v), shown) for m, p, v, shown in cells}


@pytest.mark.slow  # five figures drawn
def test_the_sweep_report_shows_the_stored_results_its_figures_and_events(runs):
    store, sweep = runs.store, runs.sweep
    text = render_run_report(store, sweep.run.uid)
    assert_self_contained(text)
    figures = images(text)
    assert set(figures) == SWEEP_FIGURES  # no verification stations in a sweep
    for png in figures.values():
        assert_print_sized_png(png)
    # K and b of every method exactly as stored, and shown to 6 and 4 decimals
    shown = stored_parameters(text)
    results = store.results(sweep.run)
    assert [r.method for r in results] == ["lm", "pso", "auto"]
    for r in results:
        for i, name in enumerate(("K11", "K12", "K13", "K21", "K22", "K23", "K31", "K32",
                                  "K33")):
            value, cell = shown[(r.method, name)]
            assert value == r.K.reshape(-1)[i] and cell == f"{r.K.reshape(-1)[i]:.6f}"
        for i, name in enumerate(("bx", "by", "bz")):
            value, cell = shown[(r.method, name)]
            assert value == r.b[i] and cell == f"{r.b[i]:.4f}"
        assert f"{r.metrics['field_error_rms_uT']:.4f}" in text
        assert f"{r.runtime_s:.4f}" in text
        # the heading against the encoder is the number the procedure logged
        heading = sweep.results[r.method]["heading_vs_encoder_rms_deg"]
        assert f"<td class=\"num\">{heading:.3f}</td>" in text
    assert "NOT identified" in text  # single-axis data: observability says so
    assert html.escape(results[0].observability["unobservable"][0]) in text
    for note in results[-1].notes:
        assert html.escape(note) in text
    events = store.events(sweep.run)
    assert f"Events ({len(events)}," in text
    for e in events:
        assert html.escape(e.message) in text


def test_multi_position_and_verification_reports(runs):
    store, mp, check = runs.store, runs.mp, runs.check
    text = render_run_report(store, mp.run.id)
    assert_self_contained(text)
    stored = store.results(mp.run)
    expected = MP_FIGURES | ({"convergence"} if any(r.history is not None for r in stored)
                             else set())
    assert set(images(text)) == expected  # full attitude: no circle, no encoder heading
    auto = next(r for r in stored if r.method == "auto")
    value, cell = stored_parameters(text)[("auto", "K22")]
    assert value == auto.K[1, 1] and cell == f"{auto.K[1, 1]:.6f}"
    assert "identified: rank 12/12" in text
    coverage = field_direction_coverage(store.samples(mp.run, store.segments(mp.run)))
    assert mp.results["coverage"] == pytest.approx(coverage)

    text = render_run_report(store, check.run.uid)
    assert_self_contained(text)
    figures = images(text)
    assert set(figures) == {"verification"}  # no results: no calibration figures
    assert_print_sized_png(figures["verification"])
    assert '<span class="badge pass">PASS</span>' in text
    measurements = store.measurements(check.run)
    assert len(measurements) == 4 * 4
    for m in measurements:
        assert f"{m.value:+.3f} <span class=\"v\">{m.verdict}</span>" in text
    assert "±300 nT" in text and "±0.5 deg" in text  # the limits, once per column
    assert "Methods compared" not in text


def test_text_from_the_store_is_escaped_and_a_bare_run_has_no_figures(tmp_path):
    with Store.open(tmp_path / "s.sqlite") as store:
        ref = store.create_run("azimuth-sweep", "1.0", {"note": "<b>"}, {},
                               {"sensor": {"serial": "<SN&1>"}}, "<img src=x onerror=y>")
        store.add_event(ref, "fault", "table said <stop> & \"halt\"")
        store.finish_run(ref, "failed", "<script>alert(1)</script>")
        text = render_run_report(store, ref.uid)
    assert "<script" not in text and "<img src=x" not in text and "<b>" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "&lt;SN&amp;1&gt;" in text and "&lt;stop&gt; &amp; &quot;halt&quot;" in text
    assert images(text) == {} and "<figure" not in text
    assert '<tr class="bad">' in text  # a fault stands out


def test_completed_segments_keep_only_the_last_attempt():
    assert completed_segments(["rev 1", "rev 1 (attempt 2)", "rev 2", "rev 3",
                               "rev 3 (attempt 2)", "rev 3 (attempt 3)"]) == \
        ["rev 1 (attempt 2)", "rev 2", "rev 3 (attempt 3)"]
    assert completed_segments(["roll 0 tilt 0", "roll 90 tilt 45"]) == \
        ["roll 0 tilt 0", "roll 90 tilt 45"]


def test_heading_against_the_encoder_and_coverage_live_in_the_core():
    """The functions the procedures and the report share, on data with a known answer."""
    angles = np.radians(np.arange(0.0, 360.0, 2.0))
    H = 30.0
    m = np.column_stack([H * np.sin(-angles + 0.3), H * np.cos(-angles + 0.3),
                         np.full_like(angles, 40.0)])
    rev = SampleSet(np.arange(len(angles)) * 0.05, np.tile([0, 0, 9.81], (len(angles), 1)),
                    m, outer_deg=np.degrees(angles), inner_deg=np.zeros(len(angles)))
    errors = survey.heading_vs_encoder_deg([rev], np.eye(3), np.zeros(3))
    assert len(errors) == 1 and np.max(np.abs(errors[0])) < 1e-9
    assert survey.heading_vs_encoder_rms([rev], np.eye(3), [0.0, 0.0, 0.0]) < 1e-9
    # an uncompensated offset shows as a once-per-turn heading error
    assert survey.heading_vs_encoder_rms([rev], np.eye(3), [5.0, 0.0, 0.0]) > 5.0
    hit = visited_sections(m)
    assert hit.dtype == bool and 0 < hit.sum() < 40  # one band of the sphere
    assert field_direction_coverage(rev) == hit.mean()


# --- the command -----------------------------------------------------------------------
def report(runs, *args: str) -> int:
    return cli.main(["report", *args, "--config", str(runs.config)])


def no_part_files(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".part")]


def test_report_writes_once_and_overwrites_only_with_force(runs, tmp_path, capsys,
                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    uid = runs.check.run.uid  # the verification's report: one figure to draw, not five
    assert report(runs, uid) == 0
    default = tmp_path / f"{uid}.html"
    out, err = capsys.readouterr()
    assert out.strip() == f"{uid}.html" and err == ""
    first = default.read_text(encoding="utf-8")
    assert first.startswith("<!DOCTYPE html>") and uid in first

    target = tmp_path / "r.html"
    target.write_text("an older report\n")
    assert report(runs, str(runs.mp.run.id), "--out", str(target)) == 2
    _, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "--force" in err
    assert err.startswith("magbench: error:")
    assert target.read_text() == "an older report\n"  # untouched

    assert report(runs, str(runs.check.run.id), "--out", str(target), "--force") == 0
    assert capsys.readouterr().out.strip() == str(target)
    assert uid in target.read_text(encoding="utf-8")
    assert no_part_files(tmp_path)


@pytest.mark.parametrize("bad", ["R-20990101-0001", "9999", "nonsense"])
def test_a_bad_run_is_one_line_and_exit_2(runs, tmp_path, capsys, monkeypatch, bad):
    monkeypatch.chdir(tmp_path)
    assert report(runs, bad) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith("magbench: error:") and "no run" in err
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_leaves_no_part_file_and_the_old_report(runs, tmp_path, capsys,
                                                                monkeypatch):
    import bench.app.report_commands as rc

    target = tmp_path / "r.html"
    target.write_text("kept\n")

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rc.os, "replace", full_disk)
    assert report(runs, runs.check.run.uid, "--out", str(target), "--force") == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "No space left" in err
    assert target.read_text() == "kept\n" and no_part_files(tmp_path)

    missing = tmp_path / "no such folder" / "r.html"
    assert report(runs, runs.check.run.uid, "--out", str(missing)) == 2
    assert "does not exist" in capsys.readouterr().err
