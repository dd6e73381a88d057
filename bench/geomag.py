"""The reference field a calibration is fitted to: World Magnetic Model or a site survey.

The calibration needs the total field ‖B0‖ (µT) and the dip (deg) at the bench; the true
azimuth also needs the declination (deg, east positive).  They come from WMM2025 through
``pygeomag`` for a place and date, and a site survey given by hand overrides the model.

Units at this boundary: µT, degrees, metres.  ``pygeomag`` works in nT and km; the
conversions happen here and nowhere else.
"""

from __future__ import annotations

import datetime as dt
import numbers
from dataclasses import dataclass
from functools import cache

from pygeomag import GeoMag

from bench.errors import UserInputError

LAB_LAT_DEG = 35.0
LAB_LON_DEG = 113.0

FIELD_MIN_UT, FIELD_MAX_UT = 20.0, 70.0  # Earth's surface field lies in this range
ALT_MIN_M, ALT_MAX_M = -1000.0, 600_000.0
_SITE_SURVEY_FIX = "give a site survey with --field and --dip"


@dataclass(frozen=True)
class ReferenceField:
    """Total field (µT), dip (deg, positive down) and declination (deg, east positive)."""

    total_uT: float  # noqa: N815 - the unit suffix keeps µT apart from nT
    dip_deg: float
    declination_deg: float
    source: str


@cache
def _geomag() -> GeoMag:
    """The default (WMM2025) model, loaded once: reading the coefficients is slow-ish."""
    model = GeoMag()
    model.life_span  # noqa: B018 - the property loads the coefficients
    return model


def _model_name() -> str:
    return _geomag().model.replace("-", "")  # "WMM-2025" → "WMM2025"


def _today() -> dt.date:
    return dt.date.today()


def decimal_year(when: dt.date | float | None = None) -> float:
    """Decimal year of a date (days since 1 January / days in that year), as NOAA uses.

    A ``datetime`` counts its time of day too; a number is taken as a decimal year already;
    ``None`` means today.
    """
    if when is None:
        when = _today()
    if isinstance(when, bool):
        raise TypeError("when must be a date, a decimal year or None, not a bool")
    if isinstance(when, numbers.Real):
        return float(when)
    if isinstance(when, dt.datetime):
        start = dt.datetime(when.year, 1, 1, tzinfo=when.tzinfo)
        end = dt.datetime(when.year + 1, 1, 1, tzinfo=when.tzinfo)
        return when.year + (when - start) / (end - start)
    if isinstance(when, dt.date):
        days_in_year = (dt.date(when.year + 1, 1, 1) - dt.date(when.year, 1, 1)).days
        return when.year + (when.timetuple().tm_yday - 1) / days_in_year
    raise TypeError(f"when must be a date, a decimal year or None, not {type(when).__name__}")


def _when_text(when: dt.date | float) -> str:
    if isinstance(when, dt.datetime):
        return when.isoformat(sep=" ", timespec="minutes")
    if isinstance(when, dt.date):
        return when.isoformat()
    return f"{decimal_year(when):.3f}"


def _place_text(lat_deg: float, lon_deg: float, alt_m: float) -> str:
    lon = lon_deg - 360.0 if lon_deg >= 180.0 else lon_deg
    ns, ew = ("N" if lat_deg >= 0 else "S"), ("E" if lon >= 0 else "W")
    return f"{abs(lat_deg):.3f}°{ns} {abs(lon):.3f}°{ew}, {alt_m:.0f} m"


def _check_location(lat_deg: float, lon_deg: float, alt_m: float) -> None:
    if not -90.0 <= lat_deg <= 90.0:
        raise UserInputError(f"latitude {lat_deg:g}° is outside −90..90°; "
                             "give the geodetic latitude in degrees, north positive")
    if not -180.0 <= lon_deg < 360.0:
        raise UserInputError(f"longitude {lon_deg:g}° is outside [−180, 360)°; "
                             "give the longitude in degrees, east positive")
    if not ALT_MIN_M <= alt_m <= ALT_MAX_M:
        raise UserInputError(f"altitude {alt_m:g} m is outside −1000 m..600 km; "
                             "give the height above sea level in metres")


def _check_date(year: float, when_text: str, fix: str) -> None:
    lo, hi = _geomag().life_span
    if not lo <= year <= hi:
        raise UserInputError(f"date {when_text} is outside {_model_name()}'s validity "
                             f"({lo:.1f}–{hi:.1f}); {fix}")


def _evaluate(lat_deg: float, lon_deg: float, alt_m: float, when: dt.date | float | None,
              fix: str, place_note: str = "") -> ReferenceField:
    """The model at a place and date; ``fix`` is what the user is told if the date is out."""
    _check_location(lat_deg, lon_deg, alt_m)
    when = _today() if when is None else when
    year = decimal_year(when)
    when_text = _when_text(when)
    _check_date(year, when_text, fix)
    r = _geomag().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m / 1000.0, time=year)
    place = _place_text(lat_deg, lon_deg, alt_m) + place_note
    source = f"{_model_name()} (pygeomag) at {place}, {when_text}"
    return ReferenceField(total_uT=r.f / 1000.0, dip_deg=r.i, declination_deg=r.d,
                          source=source)


def model_field(lat_deg: float, lon_deg: float, alt_m: float = 0.0,
                when: dt.date | float | None = None) -> ReferenceField:
    """Reference field from WMM2025 at a place (deg, metres) and date (default today)."""
    return _evaluate(lat_deg, lon_deg, alt_m, when, _SITE_SURVEY_FIX)


def _check_field(field_uT: float) -> None:
    if FIELD_MIN_UT <= field_uT <= FIELD_MAX_UT:
        return
    if 1000.0 * FIELD_MIN_UT <= field_uT <= 1000.0 * FIELD_MAX_UT:
        raise UserInputError(f"--field {field_uT:g} looks like nT; give the total field in "
                             f"µT (e.g. {field_uT / 1000.0:.2f})")
    if FIELD_MIN_UT / 100.0 <= field_uT <= FIELD_MAX_UT / 100.0:
        raise UserInputError(f"--field {field_uT:g} looks like gauss; give the total field "
                             f"in µT (e.g. {field_uT * 100.0:.2f})")
    raise UserInputError(f"--field {field_uT:g} µT is outside Earth's {FIELD_MIN_UT:g}–"
                         f"{FIELD_MAX_UT:g} µT; give the site's total field in µT")


def _check_angle(name: str, value: float, limit: float, meaning: str) -> None:
    if not -limit <= value <= limit:
        raise UserInputError(f"--{name} {value:g}° is outside ±{limit:g}°; give {meaning}")


def _location(lat_deg: float | None, lon_deg: float | None) -> tuple[float, float, str]:
    """The place to evaluate the model at, and a note if it is the lab default."""
    if lat_deg is None and lon_deg is None:
        return LAB_LAT_DEG, LAB_LON_DEG, " (lab default)"
    if lat_deg is None or lon_deg is None:
        raise UserInputError("give both --lat and --lon, or neither to use the lab's")
    return lat_deg, lon_deg, ""


def resolve_reference(field_uT: float | None = None, dip_deg: float | None = None,
                      declination_deg: float | None = None,
                      lat_deg: float | None = None, lon_deg: float | None = None,
                      alt_m: float = 0.0,
                      when: dt.date | float | None = None) -> ReferenceField:
    """The reference field for a run: values given by hand override the model.

    Field and dip both given → a site survey; the declination then comes from the model
    only if a location is given (else 0.0, and the source says so).  One of them given →
    the other from the model at the location (the lab's if none).  None given → the model.
    A declination given by hand always wins.
    """
    if field_uT is not None:
        _check_field(field_uT)
    if dip_deg is not None:
        _check_angle("dip", dip_deg, 90.0, "the field's angle below horizontal in degrees")
    if declination_deg is not None:
        _check_angle("declination", declination_deg, 180.0, "degrees east of true north")

    if field_uT is not None and dip_deg is not None:
        return _site_survey(field_uT, dip_deg, declination_deg, lat_deg, lon_deg, alt_m, when)

    lat, lon, note = _location(lat_deg, lon_deg)
    model = _evaluate(lat, lon, alt_m, when, _SITE_SURVEY_FIX, note)
    given = {"field from site survey": field_uT, "dip from site survey": dip_deg,
             "declination by hand": declination_deg}
    parts = [text for text, value in given.items() if value is not None]
    source = model.source
    if parts:
        source = "; ".join(parts) + f"; the rest from {source}"
    return ReferenceField(
        total_uT=model.total_uT if field_uT is None else float(field_uT),
        dip_deg=model.dip_deg if dip_deg is None else float(dip_deg),
        declination_deg=model.declination_deg if declination_deg is None
        else float(declination_deg),
        source=source)


def _site_survey(field_uT: float, dip_deg: float, declination_deg: float | None,
                 lat_deg: float | None, lon_deg: float | None, alt_m: float,
                 when: dt.date | float | None) -> ReferenceField:
    """Field and dip by hand; the declination by hand, from the model, or 0.0."""
    if declination_deg is not None:
        decl, how = float(declination_deg), "declination by hand"
    elif lat_deg is None and lon_deg is None:
        decl, how = 0.0, "declination 0.0° (none given and no location: azimuths magnetic)"
    else:
        lat, lon, _ = _location(lat_deg, lon_deg)
        model = _evaluate(lat, lon, alt_m, when, "give the declination with --declination")
        decl, how = model.declination_deg, f"declination from {model.source}"
    survey = f"site survey ({field_uT:.3f} µT, dip {dip_deg:.2f}°)"
    return ReferenceField(total_uT=float(field_uT), dip_deg=float(dip_deg),
                          declination_deg=decl, source=f"{survey}; {how}")


__all__ = ["LAB_LAT_DEG", "LAB_LON_DEG", "ReferenceField", "decimal_year", "model_field",
           "resolve_reference"]
