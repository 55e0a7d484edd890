"""Regression: starting a mission whose current item is already set (upload sets seq 1, then
MISSION_START re-enters it) must fly a real leg, not a zero-length one it circles forever.

Lock-step: the client answers every position of its vehicle (``answer_positions``), so the
clock runs as fast as the client reads and every wait is in sim time.
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import upload
from mission_planner.mavlink.vehicle import Vehicle
from mission_planner.mission import mission_from_waypoints
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LockstepGate

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from lockstep_probe import answer_positions  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)


def _lockstep_sim(config: VehicleConfig) -> Simulator:
    return Simulator([config], speedup=math.inf, base_port=0, gate=LockstepGate({1: 0.1}))


@pytest.mark.sitl
def test_airborne_vehicle_reaches_first_waypoint_after_mission_start():
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    legs = np.array([[0.0, 2000, 800], [1500, 4000, 800]])
    with _lockstep_sim(VehicleConfig(home=HOME, airborne=(800.0, 0.0))) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=1.0)      # wall bounds = sim seconds: generous, lock-step is faster
        answer_positions(v)
        v.handle(wait_heartbeat(conn, 1, timeout=5))
        v.wait_position()
        items = mission_from_waypoints(legs, frame, cruise_mps=60.0, takeoff=False).for_flavour("px4")
        upload(conn, items, 1)
        v.start_mission()
        first_wp = next(i.seq for i in items if i.command == 16)
        v.wait(lambda: first_wp in v.tm.reached, 120.0, "MISSION_ITEM_REACHED of the first waypoint")
        assert sim.gate.dropped == [], "the client stopped answering: the run went on ungated"
        conn.close()


@pytest.mark.sitl
def test_loiter_to_alt_honours_signed_radius_and_leaves_toward_the_next_waypoint():
    """MAV_CMD_NAV_LOITER_TO_ALT: radius and direction from param2 (negative = counter-clockwise),
    and with param1 = 1 the vehicle leaves only when its course points at the next waypoint."""
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    with _lockstep_sim(VehicleConfig(home=HOME, airborne=(300.0, 0.0))) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=1.0)
        loiter_seq = [None]
        # the clock stops at the boundary after the loiter's end, where the state is looked at
        answer_positions(v, until=lambda: loiter_seq[0] in v.tm.reached)
        v.handle(wait_heartbeat(conn, 1, timeout=5))
        v.wait_position()
        m = mission_from_waypoints(np.array([[0.0, 0.0, 500.0], [3000.0, 0.0, 500.0]]), frame,
                                   cruise_mps=60.0, takeoff=False)
        items = list(m.for_flavour("px4"))
        wp = next(i for i in items if i.command == 16)
        loiter = type(wp)(wp.seq, wp.frame, 31, param1=1.0, param2=-600.0, x=wp.x, y=wp.y, z=wp.z)
        items = [it for it in items if it is not wp]
        items.insert(items.index(next(i for i in items if i.command == 16)), loiter)
        items = [type(it)(k, it.frame, it.command, current=int(k == 0), autocontinue=it.autocontinue,
                          param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4,
                          x=it.x, y=it.y, z=it.z) for k, it in enumerate(items)]
        loiter_seq[0] = next(i.seq for i in items if i.command == 31)
        upload(conn, items, 1)
        v.start_mission()
        v.wait(lambda: loiter_seq[0] in v.tm.reached, 200.0, "LOITER_TO_ALT done")
        st = sim.snapshot(0)["state"]
        bearing_east = math.atan2(3000.0 - st.e, 0.0 - st.n)      # next waypoint is 3 km east
        assert abs((st.course - bearing_east + math.pi) % (2 * math.pi) - math.pi) < math.radians(20)
        assert abs(math.hypot(st.n, st.e) - 600.0) < 60.0           # circled at |param2|, not the default
        assert sim.gate.dropped == [], "the client stopped answering: the run went on ungated"
        conn.close()
