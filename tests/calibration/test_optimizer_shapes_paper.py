"""Issue 20's check for ``--search paper`` (slow): the paper's search as printed may miss,
but never silently — 30 coupled sensors × 4 shapes × pso, so, iso at 20 × 600.
"""

from __future__ import annotations

import pytest
from helpers.optimizer_shapes import scores


@pytest.fixture(scope="module")
def scores_paper():
    return scores("paper")


@pytest.mark.slow
def test_no_silent_miss_in_the_paper_search(scores_paper):
    assert [r for r in scores_paper if r.silent_miss] == []
    # the paper's search does miss (that is what the warning is for)
    assert any(r.warned for r in scores_paper)
