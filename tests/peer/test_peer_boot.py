"""The real autopilots start from the repository's harness and speak MAVLink as documented."""
from __future__ import annotations

import peers
from mission_planner.autopilots import for_heartbeat


def test_arduplane_boots_and_is_ardupilot(arduplane_sitl):
    sitl = arduplane_sitl(speedup=5)
    conn = peers.connect(sitl)
    hb = peers.wait_heartbeat(conn, sitl.sysid, 30, sitl)
    assert for_heartbeat(hb).name == "ardupilot"
    assert hb.type == 1      # MAV_TYPE_FIXED_WING
    conn.close()


def test_px4_boots_and_is_px4(px4_sitl):
    sitl = px4_sitl(speedup=5)
    conn = peers.connect(sitl)
    hb = peers.wait_heartbeat(conn, sitl.sysid, 30, sitl)
    assert for_heartbeat(hb).name == "px4"
    assert hb.type == 1
    conn.close()
