"""bench.reference.survey against hand-worked attitudes and round trips through sim_drivers.physics.

The hand-worked cases build body-axis vectors from the axis directions written out in NED,
so they do not depend on ``body_to_earth``; the round trips then check that the survey
formulas invert ``body_to_earth`` exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.reference import survey
from sim_drivers.physics import (
    STANDARD_GRAVITY,
    body_to_earth,
    earth_field_ned,
    gravity_ned,
    to_body,
)

G0 = STANDARD_GRAVITY
F, DIP = 52.84, 53.83  # the lab's field (µT) and dip (deg)
H, V = F * np.cos(np.radians(DIP)), F * np.sin(np.radians(DIP))

NORTH, EAST, DOWN = np.eye(3)
SOUTH, WEST, UP = -NORTH, -EAST, -DOWN
TIGHT = 1e-9  # deg


def body(x_ned, y_ned, z_ned, v_ned):
    """Components of an NED vector on sensor axes whose NED directions are given."""
    axes = np.array([x_ned, y_ned, z_ned], float)
    assert np.allclose(np.cross(axes[0], axes[1]), axes[2]), "axes must be right-handed"
    return axes @ np.asarray(v_ned, float)


def field_ned(total=F, dip=DIP, declination=0.0):
    return earth_field_ned(total, dip, declination)


def random_attitudes(n, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(5, 175, n), rng.uniform(0, 360, n), rng.uniform(0, 360, n)


def assert_angles(actual, expected, tol=TIGHT):
    np.testing.assert_allclose(survey.angle_diff_deg(actual, expected), 0.0, atol=tol)


# --- hand-worked attitudes -------------------------------------------------------------

def test_vertical_tool_down_has_inclination_zero():
    G = body(NORTH, EAST, DOWN, gravity_ned())
    np.testing.assert_allclose(G, [0, 0, G0])
    assert survey.inclination_deg(G) == pytest.approx(0.0, abs=TIGHT)


def test_vertical_tool_up_has_inclination_180():
    G = body(NORTH, WEST, UP, gravity_ned())
    assert survey.inclination_deg(G) == pytest.approx(180.0, abs=TIGHT)


# Horizontal tool, x at the high side (up), y = z × x.
HORIZONTAL = {
    0.0: (UP, EAST, NORTH),
    90.0: (UP, SOUTH, EAST),
    180.0: (UP, WEST, SOUTH),
    270.0: (UP, NORTH, WEST),
}


@pytest.mark.parametrize("azimuth", sorted(HORIZONTAL))
def test_horizontal_tool_points_at_its_azimuth(azimuth):
    axes = HORIZONTAL[azimuth]
    G, B = body(*axes, gravity_ned()), body(*axes, field_ned())
    np.testing.assert_allclose(G, [-G0, 0, 0], atol=1e-12)  # x up reads −g
    assert survey.inclination_deg(G) == pytest.approx(90.0, abs=TIGHT)
    assert_angles(survey.azimuth_deg(G, B), azimuth)
    assert_angles(survey.gravity_toolface_deg(G), 0.0)


# Horizontal tool pointing north, turned clockwise looking down-hole (north): x goes
# from the high side to the right (east), to the low side, to the left (west).
TOOLFACE = {
    0.0: (UP, EAST, NORTH),
    90.0: (EAST, DOWN, NORTH),
    180.0: (DOWN, WEST, NORTH),
    270.0: (WEST, UP, NORTH),
}


@pytest.mark.parametrize("toolface", sorted(TOOLFACE))
def test_toolface_turns_clockwise_looking_down_hole(toolface):
    axes = TOOLFACE[toolface]
    G, B = body(*axes, gravity_ned()), body(*axes, field_ned())
    assert_angles(survey.gravity_toolface_deg(G), toolface)
    assert_angles(survey.azimuth_deg(G, B), 0.0)  # azimuth does not depend on toolface
    assert survey.inclination_deg(G) == pytest.approx(90.0, abs=TIGHT)


def test_toolface_90_puts_gravity_on_plus_y():
    G = body(*TOOLFACE[90.0], gravity_ned())
    np.testing.assert_allclose(G, [0, G0, 0], atol=1e-12)


@pytest.mark.parametrize("dip", [53.83, 0.0, -60.0, 89.0])
def test_dip_of_earth_field_is_the_dip_it_was_built_with(dip):
    axes = TOOLFACE[90.0]
    G, B = body(*axes, gravity_ned()), body(*axes, field_ned(dip=dip))
    assert survey.dip_deg(G, B) == pytest.approx(dip, abs=TIGHT)


def test_totals_are_the_magnitudes():
    axes = HORIZONTAL[90.0]
    G, B = body(*axes, gravity_ned()), body(*axes, field_ned())
    assert survey.total(G) == pytest.approx(G0, rel=1e-12)
    assert survey.total(B) == pytest.approx(F, rel=1e-12)
    assert survey.total([3.0, 4.0, 12.0]) == pytest.approx(13.0)


def test_horizontal_north_tool_reads_the_field_components():
    B = body(*HORIZONTAL[0.0], field_ned())
    np.testing.assert_allclose(B, [-V, 0, H], atol=1e-12)  # x up sees −Z, z north sees H


@pytest.mark.parametrize(("azimuth", "x_axis", "y_axis"),
                         [(0.0, NORTH, EAST), (90.0, EAST, SOUTH),
                          (180.0, SOUTH, WEST), (270.0, WEST, NORTH)])
def test_magnetic_toolface_of_vertical_tool_is_heading_of_x(azimuth, x_axis, y_axis):
    B = body(x_axis, y_axis, DOWN, field_ned())
    assert_angles(survey.magnetic_toolface_deg(B), azimuth)
    assert_angles(survey.paper_heading_deg(B), azimuth + 90.0)


def test_body_to_earth_matches_the_hand_worked_axes():
    """The axes above are the columns of body_to_earth: the round trips test the same frame."""
    for azimuth, axes in HORIZONTAL.items():
        np.testing.assert_allclose(body_to_earth(90.0, azimuth, 0.0), np.array(axes).T,
                                   atol=1e-12)
    for toolface, axes in TOOLFACE.items():
        np.testing.assert_allclose(body_to_earth(90.0, 0.0, toolface), np.array(axes).T,
                                   atol=1e-12)


# --- round trips through sim_drivers.physics ----------------------------------------------

@pytest.mark.parametrize(("total", "dip"), [(F, DIP), (48.0, -62.5), (33.0, 5.0)])
def test_round_trip_recovers_attitude_and_dip(total, dip):
    inc, az, tf = random_attitudes(2000)
    C = body_to_earth(inc, az, tf)
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned(total, dip))
    assert G.shape == B.shape == (2000, 3)
    assert_angles(survey.inclination_deg(G), inc)
    assert_angles(survey.azimuth_deg(G, B), az)
    assert_angles(survey.gravity_toolface_deg(G), tf)
    np.testing.assert_allclose(survey.dip_deg(G, B), dip, atol=TIGHT)
    np.testing.assert_allclose(survey.total(G), G0, rtol=1e-12)
    np.testing.assert_allclose(survey.total(B), total, rtol=1e-12)


def test_azimuth_is_magnetic_true_is_plus_declination():
    inc, az, tf = random_attitudes(500, seed=2)
    declination = -5.44
    C = body_to_earth(inc, az, tf)  # az is true azimuth: NED x is true north here
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned(declination=declination))
    assert_angles(survey.azimuth_deg(G, B) + declination, az)


def test_magnetic_toolface_of_vertical_tool_is_azimuth_plus_toolface():
    rng = np.random.default_rng(3)
    az, tf = rng.uniform(0, 360, 500), rng.uniform(0, 360, 500)
    B = to_body(body_to_earth(0.0, az, tf), field_ned())
    assert_angles(survey.magnetic_toolface_deg(B), np.mod(az + tf, 360.0))


def test_paper_heading_is_magnetic_toolface_plus_90():
    B = np.random.default_rng(4).normal(scale=30.0, size=(1000, 3))
    heading = survey.paper_heading_deg(B)
    assert_angles(heading, np.mod(survey.magnetic_toolface_deg(B) + 90.0, 360.0))
    assert np.all((heading >= 0) & (heading < 360))


def test_azimuth_needs_the_gt_factor_with_unnormalised_gravity():
    inc, az, tf = random_attitudes(500, seed=5)
    C = body_to_earth(inc, az, tf)
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned())
    for scale in (2.0, 1.0 / G0, 0.37):
        assert_angles(survey.azimuth_deg(scale * G, B), az)
    assert_angles(survey.azimuth_deg(G, 3.0 * B), az)

    # Without Gt the same data give a different azimuth: this test would catch its loss.
    gx, gy, gz = (2.0 * G).T
    bx, by, bz = B.T
    no_gt = np.degrees(np.arctan2(gx * by - gy * bx,
                                  bz * (gx**2 + gy**2) - gz * (gx * bx + gy * by)))
    assert np.abs(survey.angle_diff_deg(no_gt, az)).max() > 1.0


def test_ranges_of_the_outputs():
    inc, az, tf = random_attitudes(2000, seed=6)
    C = body_to_earth(inc, az, tf)
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned())
    for angles in (survey.azimuth_deg(G, B), survey.gravity_toolface_deg(G),
                   survey.magnetic_toolface_deg(B)):
        assert np.all((angles >= 0) & (angles < 360))


def test_an_angle_a_rounding_error_below_zero_reads_zero_not_360():
    """np.mod(−1e−15, 360) is 360.0: north would read 360 or 0 by the sign of rounding."""
    B = np.array([[1.0, -1e-17, 0.0], [1.0, 1e-17, 0.0], [1.0, 0.0, 0.0]])
    assert np.all(survey.magnetic_toolface_deg(B) < 1e-12)


# --- vectorisation ------------------------------------------------------------------------

def per_vector(fn, *arrays):
    return np.array([fn(*(a[i] for a in arrays)) for i in range(len(arrays[0]))])


def test_vectorised_over_n_by_3():
    inc, az, tf = random_attitudes(50, seed=7)
    C = body_to_earth(inc, az, tf)
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned())
    for fn, args in [(survey.inclination_deg, (G,)), (survey.azimuth_deg, (G, B)),
                     (survey.dip_deg, (G, B)), (survey.gravity_toolface_deg, (G,)),
                     (survey.magnetic_toolface_deg, (B,)), (survey.paper_heading_deg, (B,)),
                     (survey.total, (B,))]:
        out = fn(*args)
        assert out.shape == (50,)
        np.testing.assert_allclose(out, per_vector(fn, *args), atol=1e-12)


def test_vectorised_over_m_by_n_by_3():
    inc, az, tf = (a.reshape(4, 25) for a in random_attitudes(100, seed=8))
    C = body_to_earth(inc, az, tf)
    G, B = to_body(C, gravity_ned()), to_body(C, field_ned())
    assert G.shape == (4, 25, 3)
    assert survey.azimuth_deg(G, B).shape == (4, 25)
    assert_angles(survey.azimuth_deg(G, B), az)
    assert_angles(survey.inclination_deg(G), inc)
    assert_angles(survey.gravity_toolface_deg(G), tf)
    assert survey.dip_deg(G, B).shape == survey.total(G).shape == (4, 25)
    flat = survey.azimuth_deg(G.reshape(-1, 3), B.reshape(-1, 3))
    np.testing.assert_array_equal(survey.azimuth_deg(G, B).reshape(-1), flat)


def test_single_vector_gives_a_scalar():
    assert np.ndim(survey.inclination_deg([0.0, 0.0, G0])) == 0


def test_rejects_vectors_without_three_components():
    with pytest.raises(ValueError, match="3 components"):
        survey.inclination_deg(np.zeros((5, 2)))


# --- angle_diff_deg -----------------------------------------------------------------------

@pytest.mark.parametrize(("a", "b", "expected"), [
    (10.0, 350.0, 20.0), (350.0, 10.0, -20.0), (0.0, 0.0, 0.0), (359.5, 0.5, -1.0),
    (180.0, 0.0, -180.0), (-180.0, 0.0, -180.0), (179.0, -180.0, -1.0),
    (720.0, 0.0, 0.0), (-725.0, 0.0, -5.0),
])
def test_angle_diff_wraps_to_minus_180_plus_180(a, b, expected):
    assert survey.angle_diff_deg(a, b) == pytest.approx(expected, abs=1e-12)


def test_angle_diff_is_vectorised():
    out = survey.angle_diff_deg(np.array([1.0, 359.0, 181.0]), 0.0)
    np.testing.assert_allclose(out, [1.0, -1.0, -179.0])
