"""Which way a mission's NAV_TAKEOFF climbs out, as measured on the real autopilots
(docs/real-autopilots/missions.md, "The form-up flown"): PX4 along the line from the launch
point through the takeoff item's position; ArduPlane on its heading at the launch, whatever the
item's position. Launched facing north, the item 400 m east: the px4 flavour turns east onto
that line as soon as it is off the ground, the ardupilot flavour climbs on north. Lock-step,
~25 sim-s each.
"""
import pytest
from pymavlink.dialects.v20 import common as C

from sitl_helpers import HOME, Link, mission_item
from sitl_sim import VehicleConfig
from sitl_sim.geo import LocalFrame


def _mission(flavour: str, item_east_m: float) -> list:
    frame = LocalFrame(*HOME[:3])
    items = []
    if flavour == "ardupilot":
        items.append(mission_item(0, C.MAV_CMD_NAV_WAYPOINT, HOME[0], HOME[1], HOME[2], frame=C.MAV_FRAME_GLOBAL))
    lat, lon, _ = frame.ned_to_geodetic(0.0, item_east_m, 0.0)
    items.append(mission_item(len(items), C.MAV_CMD_NAV_TAKEOFF, lat, lon, 60.0, p1=10.0, p4=90.0,
                              current=1 if flavour == "px4" else 0))
    lat, lon, _ = frame.ned_to_geodetic(0.0, 3000.0, 0.0)
    items.append(mission_item(len(items), C.MAV_CMD_NAV_WAYPOINT, lat, lon, 60.0))
    items.append(mission_item(len(items), C.MAV_CMD_NAV_LOITER_UNLIM, lat, lon, 60.0))
    return items


def _climb_out(make_sim, flavour: str, item_east_m: float) -> tuple[float, float]:
    """(north, east) m when the takeoff item ends (60 m), launched facing north at home."""
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, tecs_model=False)])
    link = Link(sim)
    try:
        assert link.upload(_mission(flavour, item_east_m)).type == C.MAV_MISSION_ACCEPTED
        assert link.arm() == C.MAV_RESULT_ACCEPTED
        assert link.set_mode("AUTO") == C.MAV_RESULT_ACCEPTED
        if flavour == "ardupilot":
            assert link.command(C.MAV_CMD_MISSION_START, 0, 0) == C.MAV_RESULT_ACCEPTED
        first_wp = 2 if flavour == "ardupilot" else 1
        ap = sim.vehicles[0].ap
        for _ in range(600):                      # 60 sim-s at most
            link.run_for(0.1)
            if ap.current >= first_wp:
                return ap.state.n, ap.state.e
        raise AssertionError(f"takeoff not done in 60 sim-s: current {ap.current}, alt {ap.state.alt:.0f} m")
    finally:
        link.close()


@pytest.mark.sitl
def test_px4_climbs_out_toward_the_takeoff_item(make_sim):
    n, e = _climb_out(make_sim, "px4", 400.0)
    assert e > 300.0, (n, e)                  # turned east toward the line after the ground roll
    n0, e0 = _climb_out(make_sim, "px4", 0.0)  # the item at the launch point: the launch heading
    assert abs(e0) < 20.0 and n0 > 300.0, (n0, e0)


@pytest.mark.sitl
def test_ardupilot_climbs_out_on_its_launch_heading(make_sim):
    n, e = _climb_out(make_sim, "ardupilot", 400.0)
    assert abs(e) < 20.0 and n > 300.0, (n, e)
