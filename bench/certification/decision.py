"""Decision rules for statements of conformity (ISO/IEC 17025 §7.8.6, ILAC-G8:09/2019).

A check's error e, its limit L (|e| ≤ L conforms) and the expanded uncertainty U (k = 2):

* **simple acceptance** (ILAC-G8 §4.2.1, guard band w = 0): pass if |e| ≤ L, else fail;
  it is only meaningful when U is small against L, so where U exceeds
  ``max_u_fraction`` · L the check is *undecided* (no verdict can be claimed);
* **guard band** (§4.2.2, w = ``guard_band`` · U): pass if |e| ≤ L − w, fail if
  |e| > L + w, undecided in between.

An undecided check is stated as such, never rounded to a pass or a fail.
"""

from __future__ import annotations

from dataclasses import dataclass

from bench.outcomes import Verdict

SIMPLE, GUARD_BAND = "simple", "guard-band"
PASS, FAIL, UNDECIDED = Verdict.PASS, Verdict.FAIL, Verdict.UNDECIDED


@dataclass(frozen=True)
class Rule:
    rule: str = SIMPLE
    guard_band: float = 1.0  # w as a multiple of U
    max_u_fraction: float = 0.5  # simple acceptance needs U ≤ this · L

    def verdict(self, error: float, limit: float, U: float | None) -> Verdict:
        e = abs(error)
        if U is None:  # no uncertainty evaluated (as found): the value against the limit
            return PASS if e <= limit else FAIL
        if self.rule == SIMPLE:
            if U / limit > self.max_u_fraction:
                return UNDECIDED
            return PASS if e <= limit else FAIL
        w = self.guard_band * U
        if e <= limit - w:
            return PASS
        return FAIL if e > limit + w else UNDECIDED

    def statement(self) -> str:
        if self.rule == SIMPLE:
            return ("Simple acceptance (ILAC-G8:09/2019 §4.2.1, no guard band): a check "
                    "conforms if its error lies within the limit; where the expanded "
                    f"uncertainty U exceeds {self.max_u_fraction:g} × the limit no statement "
                    "of conformity is made (undecided).")
        return (f"Guard band w = {self.guard_band:g} U (ILAC-G8:09/2019 §4.2.2): a check "
                "conforms if |error| ≤ limit − w, does not conform if |error| > limit + w, "
                "and is undecided in between.")

