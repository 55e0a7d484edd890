"""Frame conversions: round trips over the whole box, ENU/NED and heading conventions."""
import numpy as np
import pytest

from mission_planner.frames import (GeoPoint, LocalFrame, enu_azimuth_to_ned_yaw, enu_to_ned,
                                    ned_to_enu, ned_yaw_to_enu_azimuth, wrap_pi)

HOME = GeoPoint(-35.363261, 149.165230, 584.0)


@pytest.mark.parametrize("home", [HOME, GeoPoint(47.397742, 8.545594, 488.0), GeoPoint(0.0, 179.99, 0.0)])
def test_geodetic_round_trip_under_a_centimetre_over_the_box(home):
    rng = np.random.default_rng(1)
    enu = rng.uniform(0, 1, (5000, 3)) * [15000, 20000, 5000]
    frame = LocalFrame(home)
    back = frame.to_enu(frame.to_geodetic(enu))
    assert np.max(np.abs(back - enu)) < 0.01


def test_geodetic_directions_and_origin():
    frame = LocalFrame(HOME)
    lla = frame.to_geodetic(np.array([[0, 0, 0], [1000, 0, 0], [0, 1000, 0], [0, 0, 100]]))
    assert lla[0] == pytest.approx([HOME.lat, HOME.lon, HOME.alt], abs=1e-9)
    assert lla[1, 1] > HOME.lon and abs(lla[1, 0] - HOME.lat) < 1e-5     # east: longitude grows
    assert lla[2, 0] > HOME.lat and abs(lla[2, 1] - HOME.lon) < 1e-9     # north: latitude grows
    assert lla[3, 2] == pytest.approx(HOME.alt + 100, abs=1e-6)
    # 1 km north is about 1/111 degree of latitude
    assert (lla[2, 0] - HOME.lat) * 111_000 == pytest.approx(1000, rel=0.01)


def test_enu_ned_swap_is_an_involution():
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert enu_to_ned(v).tolist() == [[2.0, 1.0, -3.0], [5.0, -4.0, 6.0]]
    assert np.allclose(ned_to_enu(enu_to_ned(v)), v)


@pytest.mark.parametrize("yaw_deg, az_deg", [(0, 90), (90, 0), (180, -90), (270, 180), (-90, 180), (45, 45)])
def test_mavlink_yaw_to_enu_azimuth(yaw_deg, az_deg):
    az = np.degrees(ned_yaw_to_enu_azimuth(np.radians(yaw_deg)))
    assert wrap_pi(np.radians(az - az_deg)) == pytest.approx(0.0, abs=1e-12)
    assert float(wrap_pi(enu_azimuth_to_ned_yaw(np.radians(az)) - np.radians(yaw_deg))) == pytest.approx(0.0, abs=1e-12)
