"""The decision rules (ILAC-G8) worked by hand at their boundaries."""

from __future__ import annotations

import pytest

from bench.certification.decision import FAIL, GUARD_BAND, PASS, UNDECIDED, Rule
from bench.outcomes import overall


@pytest.mark.parametrize("error, U, verdict", [
    (0.0, 0.1, PASS), (-0.3, 0.1, PASS), (0.31, 0.1, FAIL), (-0.31, 0.1, FAIL),
    (0.0, 0.16, UNDECIDED),  # U > 0.5 × 0.3: no statement under simple acceptance
    (0.2, None, PASS), (0.4, None, FAIL),  # as found: no U, the value alone
])
def test_simple_acceptance(error: float, U: float | None, verdict: str) -> None:
    assert Rule().verdict(error, 0.3, U) == verdict


@pytest.mark.parametrize("error, verdict", [  # limit 0.5, U 0.25: exact in binary
    (0.24, PASS), (0.25, PASS), (0.26, UNDECIDED), (0.75, UNDECIDED), (0.76, FAIL),
    (-0.76, FAIL)])
def test_guard_band_of_one_U(error: float, verdict: str) -> None:
    assert Rule(GUARD_BAND, guard_band=1.0).verdict(error, 0.5, 0.25) == verdict


def test_the_statement_names_the_rule_and_the_overall_verdict_is_the_worst() -> None:
    assert "§4.2.1" in Rule().statement() and "0.5" in Rule().statement()
    assert "w = 2 U" in Rule(GUARD_BAND, 2.0).statement()
    assert overall([PASS, UNDECIDED, PASS]) == UNDECIDED
    assert overall([PASS, UNDECIDED, FAIL]) == FAIL
    assert overall([PASS]) == PASS
