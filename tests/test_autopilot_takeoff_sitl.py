"""``Autopilot.takeoff`` of each family against the bundled SITL's flavour of it: armed, in the
family's takeoff mode and climbing, from the ground (real UDP, a free-running simulator)."""
from __future__ import annotations

import time

import pytest

from mission_planner.autopilots import by_name
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig

HOME = (-35.363261, 149.165230, 584.0)
SPEEDUP = 20.0

pytestmark = [pytest.mark.sitl]


@pytest.mark.parametrize("family", ["px4", "ardupilot"])
def test_takeoff_from_the_ground_arms_and_climbs(family):
    """PX4: NAV_TAKEOFF first (accepted disarmed, as the real one), then the arming, each
    confirmed from the HEARTBEAT; ArduPlane: TKOFF_ALT, TAKEOFF mode, arm."""
    cfg = VehicleConfig(flavour=family, home=HOME, gps_ready_s=0.0, mission_ready_s=0.0)
    with Simulator([cfg], speedup=SPEEDUP, base_port=0) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=SPEEDUP)
        v.handle(wait_heartbeat(conn, 1, timeout=10))
        v.wait_valid_position(30.0)
        by_name(family).takeoff(v, 60.0)
        assert v.tm.armed and v.in_mode("takeoff")
        t0 = v.clock()
        v.wait(lambda: v.tm.relative_alt > 20.0, 60.0, "20 m above home")
        assert v.clock() - t0 < 60.0
        conn.close()
