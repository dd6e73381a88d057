"""How much of the sphere of directions a run's field readings visited.

In the core (not in a procedure) so that the multi-position procedure's coverage check and
the report's coverage figure count the same sections the same way.  The sphere is cut into
``sections`` equal-area cells around a Fibonacci lattice of centres (ArduPilot's calibrator
uses 80); a reading visits the cell of its nearest centre.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from bench.reference.samples import SampleSet

Array = NDArray[np.float64]
SECTIONS = 80  # sphere sections for the coverage check (as ArduPilot's calibrator)


def section_centres(sections: int = SECTIONS) -> Array:
    """Unit vectors (sections×3) of the cells' centres, a Fibonacci lattice."""
    k = np.arange(sections) + 0.5
    z = 1 - 2 * k / sections
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def field_directions(m: ArrayLike) -> Array:
    """Raw readings (N×3) as unit vectors about their mean, a good enough centre for
    coverage (no calibration needed: coverage is checked before solving)."""
    d = np.asarray(m, float) - np.asarray(m, float).mean(axis=0)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def visited_sections(m: ArrayLike, sections: int = SECTIONS) -> NDArray[np.bool_]:
    """Which of the ``sections`` cells the field direction visited (a bool per cell)."""
    hit = np.zeros(sections, bool)
    hit[np.argmax(field_directions(m) @ section_centres(sections).T, axis=1)] = True
    return hit


def field_direction_coverage(samples: SampleSet, sections: int = SECTIONS) -> float:
    """Fraction of ``sections`` equal-area sphere sections that the raw field direction
    visited (readings centred on their mean, a good enough centre for coverage)."""
    return float(np.count_nonzero(visited_sections(samples.m, sections))) / sections
