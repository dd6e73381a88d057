"""The verification pass's station arithmetic, as one pure function.

At a station the table holds a tilt (inner angle) and an outer angle; the sub's samples are
averaged and calibrated.  The four checks compare, against the encoders and the reference
field (see ``docs/conventions.md``):

* total field error   ``‖B‖ − F_ref``                                  (nT)
* dip error           ``dip(g, B) − I_ref``                            (deg)
* inclination error   ``inclination(g) − |tilt|``                      (deg)
* azimuth error       ``azimuth(g, B) − expected``, wrapped to [−180, 180)  (deg)

with the expected magnetic azimuth ``bearing + outer (+ 180° for a negative tilt) − D``: the
outer axis's zero points to the true ``bearing``, a negative tilt points the tool the other
way, and survey azimuths are magnetic.

Everything broadcasts (``g``, ``B`` as ``(..., 3)``, the rest as ``(...)``), so the same
function serves one station in ``procedures/verification.py``, all stations at once, and
thousands of Monte Carlo draws (``bench.certification.uncertainty``): one formula, not three copies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bench.reference import survey

Array = NDArray[np.float64]

def station_name(tilt_deg: float, outer_deg: float) -> str:
    """A verification station's name, as the procedure records it and a certificate finds
    it (its samples are the segment ``station NAME``)."""
    return f"inc {tilt_deg:g} az {outer_deg:g}"


class Check(NamedTuple):
    """One check of a verification station, the one place its name is spelled: the
    procedure measures it under ``name``, the certificate states its ``quantity``, and
    ``attribute`` names both its ``StationErrors`` field and its tolerance in the bench
    configuration (``[tolerances]``)."""

    name: str  # the measurement's name: "dip error"
    unit: str

    @property
    def quantity(self) -> str:
        return self.name.removesuffix(" error")

    @property
    def attribute(self) -> str:
        return f"{self.quantity.replace(' ', '_')}_{self.unit}"


# The checks of a station, in the order of ``StationErrors.stacked``.
CHECKS = (Check("total field error", "nT"), Check("dip error", "deg"),
          Check("inclination error", "deg"), Check("azimuth error", "deg"))


@dataclass(frozen=True)
class StationErrors:
    """The four errors of a station (or of stations, draws: any common shape)."""

    total_field_nT: Array
    dip_deg: Array
    inclination_deg: Array
    azimuth_deg: Array

    def stacked(self) -> Array:
        """The four errors along a new last axis, in the order of ``CHECKS``."""
        return np.stack([getattr(self, c.attribute) for c in CHECKS], axis=-1)


def expected_attitude(tilt_deg: ArrayLike, outer_deg: ArrayLike, bearing_deg: ArrayLike,
                      declination_deg: ArrayLike) -> tuple[Array, Array]:
    """(inclination, magnetic azimuth) the encoders give for the tool axis, in degrees.

    The inner axis tilts the sub from vertical by ``tilt``: inclination ``|tilt|``, and a
    negative tilt leans it towards the opposite azimuth (+180°).  The outer angle adds to
    the axis's surveyed true bearing at zero; subtracting the declination makes the
    azimuth magnetic, as ``survey.azimuth_deg`` measures it.
    """
    tilt = np.asarray(tilt_deg, float)
    inclination = np.abs(tilt)
    azimuth = np.mod(np.asarray(bearing_deg, float) + np.asarray(outer_deg, float)
                     + np.where(tilt < 0, 180.0, 0.0) - np.asarray(declination_deg, float),
                     360.0)
    return inclination, azimuth


def station_errors(g: ArrayLike, B: ArrayLike, tilt_deg: ArrayLike, outer_deg: ArrayLike,
                   total_uT: ArrayLike, dip_deg: ArrayLike, declination_deg: ArrayLike,
                   bearing_deg: ArrayLike = 0.0) -> StationErrors:
    """The four verification errors from the mean gravity ``g`` (m/s²), the calibrated mean
    field ``B`` (µT), the encoders' tilt and outer angle (deg) and the reference field
    (total µT, dip and declination deg) and the outer axis's zero bearing (deg, true)."""
    g, B = np.asarray(g, float), np.asarray(B, float)
    expected_inc, expected_az = expected_attitude(tilt_deg, outer_deg, bearing_deg,
                                                  declination_deg)
    return StationErrors(
        total_field_nT=(survey.total(B) - np.asarray(total_uT, float)) * 1000.0,
        dip_deg=survey.dip_deg(g, B) - np.asarray(dip_deg, float),
        inclination_deg=survey.inclination_deg(g) - expected_inc,
        azimuth_deg=survey.angle_diff_deg(survey.azimuth_deg(g, B), expected_az),
    )


__all__ = ["CHECKS", "Check", "StationErrors", "expected_attitude", "station_errors"]
