"""``reports.plots`` on plain data: each figure is a print-sized PNG, a figure that does not
apply is not drawn, and drawing needs neither pyplot nor a display (so it is safe from
threads: the same data give the same bytes in parallel as in sequence)."""

from __future__ import annotations

import io
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from PIL import Image

from bench.outcomes import Measurement
from reports import plots

F, DIP = 52.9, 53.9


@pytest.fixture(scope="module")
def sweep():
    """A sub turning about its z axis: raw readings with a hard-iron offset."""
    rng = np.random.default_rng(0)
    angles = np.radians(np.arange(0.0, 720.0, 0.5))
    H, Z = F * np.cos(np.radians(DIP)), F * np.sin(np.radians(DIP))
    B = np.column_stack([H * np.cos(-angles), H * np.sin(-angles), np.full_like(angles, Z)])
    b = np.array([12.0, -20.0, 5.0])
    m = B + b + rng.normal(0, 0.05, B.shape)
    t = np.arange(len(m)) * 0.05
    t[len(t) // 2:] += 30.0  # a pause between the two revolutions
    good = plots.Fit("lm", np.eye(3), b)
    bad = plots.Fit("pso", np.diag([1.05, 0.95, 1.0]), b + [1.0, 0, 0])
    return t, m, angles, [good, bad]


def size(png: bytes) -> tuple[int, int]:
    assert png.startswith(b"\x89PNG")
    image = Image.open(io.BytesIO(png))
    image.load()
    return image.size


@pytest.mark.slow  # six print-size figures: 1.1 CPU-s idle, 2.1 on a loaded machine
def test_each_figure_is_a_print_sized_png(sweep):
    t, m, angles, fits = sweep
    outer = np.degrees(angles)
    half = len(outer) // 2
    pngs = {
        "circle": plots.horizontal_circle(m, fits, F, DIP),
        "field": plots.field_error(t, m, fits, F, limit_uT=0.3),
        "heading": plots.heading_error([outer[:half], outer[half:]],
                                       {"lm": [np.zeros(half), np.zeros(half)],
                                        "pso": [np.sin(angles[:half]), np.sin(angles[half:])]}),
        "convergence": plots.convergence({"pso": np.geomspace(1e7, 1e3, 50),
                                          "iso": np.geomspace(1e7, 1e2, 50)}),
        "coverage": plots.coverage(m),
        "verification": plots.verification([
            Measurement("total field error", 12.0, "nT", -300, 300, "pass", "inc 30 az 0"),
            Measurement("total field error", 420.0, "nT", -300, 300, "fail", "inc 60 az 0"),
            Measurement("azimuth error", 0.1, "deg", -0.5, 0.5, "pass", "inc 30 az 0"),
            Measurement("azimuth error", -0.2, "deg", -0.5, 0.5, "pass", "inc 60 az 0")]),
    }
    for name, png in pngs.items():
        assert png is not None, name
        width, height = size(png)
        assert width == round(plots.WIDTH_IN * plots.DPI), name  # 7 in on paper
        assert 2.0 * plots.DPI < height < 10.5 * plots.DPI, name  # fits an A4 page


def test_a_figure_that_does_not_apply_is_not_drawn(sweep):
    t, m, _, fits = sweep
    assert plots.convergence({}) is None
    assert plots.convergence({"pso": np.array([])}) is None
    assert plots.verification([]) is None
    assert plots.heading_error([], {}) is None
    assert plots.field_error(t, m, [], F) is None
    assert plots.horizontal_circle(np.empty((0, 3)), fits, F, DIP) is None
    assert plots.coverage(m[:1]) is None


@pytest.mark.subprocess
def test_drawing_needs_no_pyplot_and_no_display():
    code = ("import os, sys; os.environ.pop('DISPLAY', None); import numpy as np;"
            "from reports import plots;"
            "png = plots.convergence({'so': np.geomspace(1e6, 1.0, 20)});"
            "assert png.startswith(b'\\x89PNG');"
            "print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_same_data_give_the_same_bytes_from_threads(sweep):
    t, m, _, fits = sweep

    def draw(i: int) -> bytes | None:
        return plots.field_error(t, m, fits[i % 2:i % 2 + 1], F) if i % 3 else \
            plots.horizontal_circle(m, fits, F, DIP)

    sequential = [draw(i) for i in range(3)]  # a circle, then both fits' field errors
    with ThreadPoolExecutor(max_workers=3) as pool:
        parallel = list(pool.map(draw, range(3)))
    assert parallel == sequential


def test_method_colours_are_the_same_in_every_figure():
    assert plots.colour("lm") == plots.colour("lm#2") != plots.colour("iso")
    assert plots.colour("unknown") == "tab:gray"


def test_a_long_trace_is_thinned_without_losing_its_spikes_or_gaps():
    from reports.plots import _envelope

    y = np.random.default_rng(2).normal(0.0, 0.05, 400_000)
    y[123_457] = 9.0  # one disturbed sample
    y[300_000] = np.nan  # a gap between revolutions
    keep = _envelope(y, cap=20_000)
    assert len(keep) <= 20_100 and np.all(np.diff(keep) > 0)
    assert 123_457 in keep and 300_000 in keep
    assert np.nanmax(y[keep]) == 9.0 and np.nanmin(y[keep]) == np.nanmin(y)
    assert list(_envelope(y[:100], cap=20_000)) == list(range(100))
