"""The paper's reproduction page (issue 21), on a shortened reproduction: both experiments
through the real procedures in lock-step (one 60°/s revolution, a 5 s spin), one seed,
short searches.  The page must hold Table 2 in the paper's layout, Figs. 3, 5 and 6 as
embedded images, the summary with the noise floor, and nothing external."""

from __future__ import annotations

import base64
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

SHORT = dict(seeds=1, population=8, iterations=30,
             sweep=("rate_deg_s=60", "magnet_positions=1"), drilling=("duration_s=5",))


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    from paper_experiments import Plan, run_experiments

    work = tmp_path_factory.mktemp("paper")
    return work, run_experiments(Plan(**SHORT), work)


@pytest.fixture(scope="module")
def page(reproduction) -> str:
    from paper_reproduction import claims

    from reports.paper_page import TargetLine, render_page

    experiments = reproduction[1]
    lines = [TargetLine(*c, True) for c in claims(experiments["drilling"])]
    return render_page(experiments, lines, 1.0, "test")


@pytest.mark.slow
def test_the_page_holds_table2_in_the_papers_layout(page):
    from reports.paper import TABLE2

    table2 = page[page.index('id="table2"'):page.index("</section>", page.index('id="table2"'))]
    for k in range(1, 13):
        assert f'data-k="{k}"' in table2
    for method, result in TABLE2.items():
        assert method.upper() in table2
        assert f"{result.k[0]:.4f}" in table2 and f"{result.runtime_s:.2f} s" in table2
    # one-axis data: ours are the planar sub-model, its axial row held at prior values
    held = re.findall(r'<td class="num " data-k="(\d+)">—</td>', table2)
    assert set(held) == {"7", "8", "9"}
    assert "mean run time" in table2 and " ms<" in table2


@pytest.mark.slow
def test_the_page_embeds_figures_3_5_and_6(page):
    for key in ("fig3", "fig5", "fig6"):
        figure = re.search(rf'<figure id="fig-{key}"><img src="data:image/png;base64,'
                           r'([A-Za-z0-9+/=]+)"', page)
        assert figure, key
        assert base64.b64decode(figure[1])[:8] == b"\x89PNG\r\n\x1a\n"
    # self-contained: no resource from outside the file
    assert not re.search(r'(src|href)="(?!data:)', page)
    assert "<script" not in page and "<link" not in page


@pytest.mark.slow
def test_the_page_has_the_summary_the_floor_and_the_statements(page):
    summary = page[page.index('id="summary"'):page.index('id="statements"')]
    for experiment in ("drilling", "turntable"):
        assert f'data-experiment="{experiment}"' in summary
    assert summary.count("noise floor") == 2 and "Ranking as measured" in summary
    for label in ("pso --search paper", "iso --search data", "lm", "auto"):
        assert f'data-label="{label}"' in summary
    assert "PSO, paper" in summary and "12.98 s" in summary
    statements = page[page.index('id="statements"'):page.index('id="table2"')]
    assert "Not reproduced" in statements and "Azimuth convention" in statements
    assert 'id="targets"' in page and "paper_iso_field_range_uT" in page


@pytest.mark.slow
def test_the_drilling_runs_report_draws_the_same_figures_per_method(reproduction):
    """Item 3: the run report of the drilling run has Figs. 3, 5 and 6 (the azimuth error
    against the encoder, drawn by the same ``plots.azimuth_error``), one panel per method."""
    from bench.store import Store
    from reports.html_report import render_run_report

    work, experiments = reproduction
    with Store.open(work / "drilling" / "store.sqlite") as store:
        html = render_run_report(store, experiments["drilling"].run_uid)
    for key in ("circle", "field", "azimuth"):
        assert f'<figure id="fig-{key}"><img src="data:image/png;base64,' in html, key
    assert "time bound" in html
