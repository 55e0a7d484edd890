"""Where the mission export puts NAV_TAKEOFF (mission.py ``_takeoff_point``): launched from the
ground below the first waypoint, ahead on the first leg where the climb at the takeoff pitch ends
(PX4 climbs out toward the item: docs/real-autopilots/missions.md, "The form-up flown");
launched elsewhere, at the first waypoint as before."""
import math

import numpy as np
import pytest

from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mission import MAV_CMD_NAV_TAKEOFF, mission_from_waypoints

HOME = GeoPoint(-35.363261, 149.165230, 584.0)
FRAME = LocalFrame(HOME)


def _takeoff_enu(m):
    it = next(i for i in m.items if i.command == MAV_CMD_NAV_TAKEOFF)
    return np.atleast_2d(FRAME.to_enu(np.array([[it.lat, it.lon, HOME.alt + it.z]])))[0], it


@pytest.mark.parametrize("leg_m,expect_m", [(3000.0, 100.0 / math.tan(math.radians(10.0))), (300.0, 300.0)])
def test_launched_below_the_first_waypoint_the_item_is_ahead_on_the_first_leg(leg_m, expect_m):
    wp = np.array([[0.0, 0.0, 100.0], [leg_m * 0.6, leg_m * 0.8, 100.0], [leg_m, 2 * leg_m, 100.0]])
    m = mission_from_waypoints(wp, FRAME, cruise_mps=20.0, home=HOME, takeoff_pitch_deg=10.0)
    p, it = _takeoff_enu(m)
    assert math.hypot(p[0], p[1]) == pytest.approx(expect_m, abs=0.5)   # the climb's run, at most the leg
    assert math.atan2(p[0], p[1]) == pytest.approx(math.atan2(0.6, 0.8), abs=1e-3)   # on the first leg
    assert it.param4 == pytest.approx(math.degrees(math.atan2(0.6, 0.8)), abs=1e-3)  # the yaw as before
    assert it.z == pytest.approx(100.0, abs=0.01)


def test_launched_elsewhere_the_item_stays_at_the_first_waypoint():
    wp = np.array([[500.0, 500.0, 100.0], [1500.0, 2500.0, 100.0]])
    m = mission_from_waypoints(wp, FRAME, cruise_mps=20.0, home=HOME)
    p, _ = _takeoff_enu(m)
    assert p[:2] == pytest.approx(wp[0, :2], abs=0.05)
