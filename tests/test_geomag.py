"""bench.geomag: the WMM2025 reference field, dates, site-survey overrides and bad input."""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import pytest
from pygeomag import GeoMag, decimal_year_from_date

from bench import geomag
from bench.errors import UserInputError
from bench.geomag import (
    LAB_LAT_DEG,
    LAB_LON_DEG,
    ReferenceField,
    decimal_year,
    model_field,
    resolve_reference,
)

REAL_TODAY = geomag._today
FIXED_TODAY = dt.date(2026, 3, 1)


@pytest.fixture(autouse=True)
def fixed_today(monkeypatch):
    """'Today' is pinned so the suite does not start failing when WMM2025 expires."""
    monkeypatch.setattr(geomag, "_today", lambda: FIXED_TODAY)


def user_error(fn, *args, **kwargs) -> str:
    """The message of the UserInputError ``fn`` raises; it must be a single line."""
    with pytest.raises(UserInputError) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


# --- the lab's published values (IGRF-14, domain.md) ------------------------------------

def test_lab_field_2025_5_matches_published_igrf():
    ref = model_field(35.0, 113.0, 0.0, 2025.5)
    assert abs(ref.total_uT * 1000.0 - 52_840.0) < 50.0  # nT; WMM and IGRF differ slightly
    assert ref.dip_deg == pytest.approx(53.83, abs=0.05)
    assert ref.declination_deg == pytest.approx(-5.44, abs=0.05)


def test_lab_constants_are_the_papers_lab():
    assert (LAB_LAT_DEG, LAB_LON_DEG) == (35.0, 113.0)


def test_lab_field_on_a_date_and_source_text():
    ref = model_field(35.0, 113.0, 0.0, dt.date(2025, 7, 2))
    assert ref.total_uT == pytest.approx(52.84, abs=0.05)
    assert ref.source == "WMM2025 (pygeomag) at 35.000°N 113.000°E, 0 m, 2025-07-02"


def test_secular_change_matches_igrf_trend():
    """IGRF-14 gives 52 767 → 52 840 nT from 2023.5 to 2025.5, about 36 nT/yr."""
    f0 = model_field(35.0, 113.0, 0.0, 2025.5).total_uT
    f1 = model_field(35.0, 113.0, 0.0, 2027.5).total_uT
    assert 25.0 < (f1 - f0) * 1000.0 / 2.0 < 50.0


def test_pygeomag_refuses_2023_5_for_wmm2025():
    """What pygeomag itself does before the epoch: so IGRF's 2023.5 value cannot be checked."""
    with pytest.raises(ValueError, match="life span"):
        GeoMag().calculate(glat=35.0, glon=113.0, alt=0.0, time=2023.5)


def test_2023_5_is_outside_validity_with_a_fix():
    message = user_error(model_field, 35.0, 113.0, 0.0, 2023.5)
    assert message == ("date 2023.500 is outside WMM2025's validity (2025.0–2030.0); "
                       "give a site survey with --field and --dip")


def test_date_after_validity_names_the_date_and_the_fix():
    message = user_error(model_field, 35.0, 113.0, 0.0, dt.date(2031, 1, 1))
    assert message == ("date 2031-01-01 is outside WMM2025's validity (2025.0–2030.0); "
                       "give a site survey with --field and --dip")


@pytest.mark.parametrize("when", [dt.date(2025, 1, 1), 2025.0, 2030.0, dt.date(2029, 12, 31)])
def test_dates_at_the_edges_of_validity_are_accepted(when):
    assert 50.0 < model_field(35.0, 113.0, 0.0, when).total_uT < 56.0


@pytest.mark.parametrize("when", [dt.date(2024, 12, 31), 2030.01, dt.date(2030, 1, 2)])
def test_dates_just_outside_validity_are_refused(when):
    assert "outside WMM2025's validity" in user_error(model_field, 35.0, 113.0, 0.0, when)


def test_default_date_is_today(monkeypatch):
    monkeypatch.setattr(geomag, "_today", lambda: dt.date(2025, 7, 2))
    assert model_field(35.0, 113.0) == model_field(35.0, 113.0, 0.0, dt.date(2025, 7, 2))
    monkeypatch.setattr(geomag, "_today", lambda: dt.date(2031, 1, 1))
    assert "date 2031-01-01" in user_error(model_field, 35.0, 113.0)


def test_real_today_is_the_calendar_date():
    assert REAL_TODAY() == dt.date.today()


# --- NOAA's published WMM2025 test values ------------------------------------------------
# From WMM2025_TEST_VALUES.txt (NOAA NCEI, shipped in WMM2025COF.zip; pygeomag 1.1.0 does
# not ship this table, so the rows are copied here): year, height (km), lat, lon,
# X, Y, Z (nT), D (deg).  F and I follow from X, Y, Z.

NOAA_WMM2025 = [
    (2025.0, 0.0, 80.0, 0.0, 6521.6, 145.9, 54791.5, 1.28),
    (2025.0, 0.0, 0.0, 120.0, 39677.8, -109.6, -10580.2, -0.16),
    (2025.0, 0.0, -80.0, 240.0, 6117.5, 15751.9, -52022.5, 68.78),
    (2025.0, 100.0, 80.0, 0.0, 6216.0, 92.4, 52598.8, 0.85),
    (2025.0, 100.0, 0.0, 120.0, 37688.6, -96.2, -10152.1, -0.15),
    (2027.5, 0.0, 80.0, 0.0, 6500.8, 294.5, 54869.4, 2.59),
    (2027.5, 100.0, 0.0, 120.0, 37711.5, -148.7, -9969.8, -0.23),
    (2027.5, 100.0, -80.0, 240.0, 5984.0, 14760.1, -49317.7, 67.93),
]


@pytest.mark.parametrize(("year", "height_km", "lat", "lon", "x", "y", "z", "decl"),
                         NOAA_WMM2025)
def test_noaa_wmm2025_test_values(year, height_km, lat, lon, x, y, z, decl):
    ref = model_field(lat, lon, height_km * 1000.0, year)
    total_nT = math.sqrt(x * x + y * y + z * z)
    dip = math.degrees(math.atan2(z, math.hypot(x, y)))
    assert ref.total_uT * 1000.0 == pytest.approx(total_nT, abs=0.2)
    assert ref.dip_deg == pytest.approx(dip, abs=0.01)
    assert ref.declination_deg == pytest.approx(decl, abs=0.01)


def test_altitude_is_metres():
    """10 km up the field drops by about 3·F·h/R ≈ 250 nT: a m/km slip would be far off."""
    ground = model_field(35.0, 113.0, 0.0, 2026.0).total_uT
    up = model_field(35.0, 113.0, 10_000.0, 2026.0).total_uT
    assert 0.2 < ground - up < 0.3


def test_longitude_east_of_180_is_west():
    east = model_field(-80.0, 240.0, 0.0, 2026.0)
    west = model_field(-80.0, -120.0, 0.0, 2026.0)
    assert east.total_uT == pytest.approx(west.total_uT, rel=1e-12)
    assert "80.000°S 120.000°W" in east.source


def test_model_is_loaded_once():
    assert geomag._geomag() is geomag._geomag()


# --- decimal years -----------------------------------------------------------------------

@pytest.mark.parametrize(("when", "expected"), [
    (dt.date(2025, 1, 1), 2025.0),
    (dt.date(2025, 7, 2), 2025 + 182 / 365),
    (dt.date(2024, 7, 2), 2024.5),  # leap year: 183 of 366 days gone
    (dt.date(2024, 12, 31), 2024 + 365 / 366),
    (dt.datetime(2025, 7, 2, 12, 0), 2025.5),
    (dt.datetime(2026, 1, 1, 6, 0), 2026 + 0.25 / 365),
    (2027.25, 2027.25),
    (2026, 2026.0),
])
def test_decimal_year(when, expected):
    assert decimal_year(when) == pytest.approx(expected, abs=1e-12)


def test_decimal_year_agrees_with_pygeomag_for_every_day():
    day = dt.date(2024, 1, 1)
    while day < dt.date(2026, 1, 1):
        assert decimal_year(day) == pytest.approx(decimal_year_from_date(day), abs=1e-12)
        day += dt.timedelta(days=1)


def test_decimal_year_default_is_today():
    assert decimal_year() == decimal_year(FIXED_TODAY)


@pytest.mark.parametrize("when", ["2025-07-02", True])
def test_decimal_year_rejects_other_types(when):
    with pytest.raises(TypeError):
        decimal_year(when)


# --- site survey and partial overrides ---------------------------------------------------

def test_no_values_is_the_model_at_the_lab_today():
    ref = resolve_reference()
    model = model_field(LAB_LAT_DEG, LAB_LON_DEG, 0.0, FIXED_TODAY)
    assert (ref.total_uT, ref.dip_deg, ref.declination_deg) == \
        (model.total_uT, model.dip_deg, model.declination_deg)
    assert "(lab default)" in ref.source
    assert "2026-03-01" in ref.source


def test_site_survey_without_location_has_zero_declination():
    ref = resolve_reference(field_uT=52.65, dip_deg=53.8)
    assert ref == ReferenceField(52.65, 53.8, 0.0, ref.source)
    assert ref.source.startswith("site survey")
    assert "declination 0.0" in ref.source


def test_site_survey_with_location_takes_declination_from_the_model():
    ref = resolve_reference(52.65, 53.8, lat_deg=35.0, lon_deg=113.0, when=2025.5)
    assert (ref.total_uT, ref.dip_deg) == (52.65, 53.8)
    assert ref.declination_deg == model_field(35.0, 113.0, 0.0, 2025.5).declination_deg
    assert ref.source.startswith("site survey")
    assert "WMM2025" in ref.source


def test_declination_by_hand_wins():
    ref = resolve_reference(52.65, 53.8, declination_deg=-4.0, lat_deg=35.0, lon_deg=113.0)
    assert ref.declination_deg == -4.0
    assert "declination by hand" in ref.source
    assert resolve_reference(declination_deg=2.5).declination_deg == 2.5


def test_site_survey_needs_no_model_date():
    """A full site survey is the way out when the date is outside the model."""
    ref = resolve_reference(52.65, 53.8, when=dt.date(2031, 1, 1))
    assert (ref.total_uT, ref.dip_deg, ref.declination_deg) == (52.65, 53.8, 0.0)
    ref = resolve_reference(52.65, 53.8, -5.0, lat_deg=35.0, lon_deg=113.0, when=2031.0)
    assert ref.declination_deg == -5.0


def test_site_survey_at_a_location_out_of_date_asks_for_the_declination():
    message = user_error(resolve_reference, 52.65, 53.8, lat_deg=35.0, lon_deg=113.0,
                         when=2031.0)
    assert "outside WMM2025's validity" in message
    assert "--declination" in message


def test_only_field_given_takes_dip_from_the_lab_model():
    ref = resolve_reference(field_uT=52.0, when=2025.5)
    model = model_field(LAB_LAT_DEG, LAB_LON_DEG, 0.0, 2025.5)
    assert ref.total_uT == 52.0
    assert ref.dip_deg == model.dip_deg
    assert ref.declination_deg == model.declination_deg
    assert "field from site survey" in ref.source and "(lab default)" in ref.source


def test_only_dip_given_takes_field_from_the_model_at_the_location():
    ref = resolve_reference(dip_deg=60.0, lat_deg=48.0, lon_deg=11.0, alt_m=500.0,
                            when=2026.0)
    model = model_field(48.0, 11.0, 500.0, 2026.0)
    assert ref.dip_deg == 60.0
    assert ref.total_uT == model.total_uT
    assert "dip from site survey" in ref.source and "(lab default)" not in ref.source


def test_reference_field_is_frozen():
    ref = resolve_reference(52.65, 53.8)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.total_uT = 50.0


# --- bad input -----------------------------------------------------------------------------

def test_field_in_nT_is_caught():
    message = user_error(resolve_reference, field_uT=52840)
    assert message == "--field 52840 looks like nT; give the total field in µT (e.g. 52.84)"
    assert "looks like nT" in user_error(resolve_reference, 52840.0, 53.8)


def test_field_in_gauss_is_caught():
    assert "looks like gauss" in user_error(resolve_reference, field_uT=0.5284)


@pytest.mark.parametrize("field", [5.0, 19.9, 70.1, 150.0, 150_000.0, -52.0, math.nan])
def test_field_outside_earths_range_is_refused(field):
    assert "--field" in user_error(resolve_reference, field_uT=field, dip_deg=53.8)


@pytest.mark.parametrize("field", [20.0, 70.0])
def test_field_range_is_inclusive(field):
    assert resolve_reference(field, 53.8).total_uT == field


@pytest.mark.parametrize("dip", [90.5, -91.0, 180.0, math.nan])
def test_dip_outside_range_is_refused(dip):
    assert "--dip" in user_error(resolve_reference, field_uT=52.0, dip_deg=dip)


@pytest.mark.parametrize("dip", [90.0, -90.0])
def test_dip_range_is_inclusive(dip):
    assert resolve_reference(52.0, dip).dip_deg == dip


def test_declination_outside_range_is_refused():
    assert "--declination" in user_error(resolve_reference, 52.0, 53.0, declination_deg=200.0)


@pytest.mark.parametrize(("lat", "lon", "alt", "word"), [
    (90.5, 0.0, 0.0, "latitude"), (-91.0, 0.0, 0.0, "latitude"),
    (math.nan, 0.0, 0.0, "latitude"), (0.0, 360.0, 0.0, "longitude"),
    (0.0, -180.5, 0.0, "longitude"), (0.0, 0.0, -1500.0, "altitude"),
    (0.0, 0.0, 600_001.0, "altitude"),
])
def test_location_out_of_range_is_refused(lat, lon, alt, word):
    assert word in user_error(model_field, lat, lon, alt, 2026.0)
    assert word in user_error(resolve_reference, lat_deg=lat, lon_deg=lon, alt_m=alt)


@pytest.mark.parametrize(("lat", "lon", "alt"), [
    (90.0, 0.0, 0.0), (-90.0, 0.0, 0.0), (0.0, -180.0, 0.0), (0.0, 359.9, 0.0),
    (0.0, 0.0, -1000.0), (0.0, 0.0, 600_000.0),
])
def test_location_range_edges_are_accepted(lat, lon, alt):
    assert math.isfinite(model_field(lat, lon, alt, 2026.0).total_uT)


def test_half_a_location_is_refused():
    assert "--lat and --lon" in user_error(resolve_reference, lat_deg=35.0)
    assert "--lat and --lon" in user_error(resolve_reference, 52.0, 53.0, lon_deg=113.0)
