"""Regression: starting a mission whose current item is already set (upload sets seq 1, then
MISSION_START re-enters it) must fly a real leg, not a zero-length one it circles forever."""
import numpy as np
import pytest

from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import upload
from mission_planner.mavlink.vehicle import Vehicle
from mission_planner.mission import mission_from_waypoints
from sitl_sim import Simulator, VehicleConfig

HOME = (47.397742, 8.545594, 488.0, 0.0)


@pytest.mark.sitl
def test_airborne_vehicle_reaches_first_waypoint_after_mission_start():
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    legs = np.array([[0.0, 2000, 800], [1500, 4000, 800]])
    with Simulator([VehicleConfig(home=HOME, airborne=(800.0, 0.0))], speedup=50, base_port=0) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=50)
        v.handle(wait_heartbeat(conn, 1, timeout=5))
        v.wait_position()
        items = mission_from_waypoints(legs, frame, cruise_mps=60.0, takeoff=False).for_flavour("px4")
        upload(conn, items, 1)
        v.start_mission()
        first_wp = next(i.seq for i in items if i.command == 16)
        v.wait(lambda: first_wp in v.tm.reached, 120.0, "MISSION_ITEM_REACHED of the first waypoint")
        conn.close()
