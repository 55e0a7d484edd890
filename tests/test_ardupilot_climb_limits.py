"""ArduPlane's climb and sink limits (TECS_CLMB_MAX, TECS_SINK_MAX): our SITL's ardupilot flavour
serves them with the real build's defaults and flies them, and ``ArduPilot.set_climb_limits`` sets
them as ``PX4.set_climb_limits`` sets PX4's (docs/real-autopilots/guidance.md, "ArduPlane: the
climb and sink parameters"). The flight part is the pure autopilot in sim time; the parameter
part is lock-step over real UDP.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from mission_planner.autopilots import ArduPilot
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.autopilot import Autopilot
from sitl_sim.flavours import ClimbLimits, get_flavour
from sitl_sim.geo import LocalFrame
from sitl_sim.model import AircraftParams, AircraftState

DT = 0.02
HOME = (-35.363261, 149.165230, 584.0, 0.0)


def _rate(limits: ClimbLimits | None, alt0: float, alt1: float, aircraft: AircraftParams) -> float:
    """Median vertical speed (m/s) over 20-80 % of an altitude change from alt0 to alt1 in a hold."""
    ap = Autopilot(get_flavour("ardupilot"), aircraft, LocalFrame(*HOME[:3]),
                   AircraftState(d=-alt0, airspeed=aircraft.cruise_mps), on_ground=False)
    if limits is not None:
        ap.climb_limits = limits
    ap.reposition(0.0, 0.0, alt1, None, None, True)
    t, rates = 0.0, []
    while t < 300.0 and abs(ap.state.alt - alt1) > 2.0:
        ap.tick(t, DT)
        t += DT
        f = (ap.state.alt - alt0) / (alt1 - alt0)
        if 0.2 <= f <= 0.8:
            rates.append(ap.state.climb)
    return float(np.median(rates))


def test_the_ardupilot_flavour_climbs_and_sinks_at_its_tecs_limits():
    strong = AircraftParams(cruise_mps=22.0, min_speed_mps=14.0, max_speed_mps=28.0, max_climb_mps=10.0,
                            max_sink_mps=10.0)
    assert get_flavour("ardupilot").climb_limits == ClimbLimits()      # the real build's 5 and 5
    assert _rate(None, 100.0, 250.0, strong) == pytest.approx(5.0, abs=0.3)
    assert _rate(None, 250.0, 100.0, strong) == pytest.approx(-5.0, abs=0.3)
    slow = ClimbLimits(climb_max_mps=2.0, sink_max_mps=3.0)
    assert _rate(slow, 100.0, 250.0, strong) == pytest.approx(2.0, abs=0.2)
    assert _rate(slow, 250.0, 100.0, strong) == pytest.approx(-3.0, abs=0.2)
    # the aircraft's own limit still holds when it is the lower one
    weak = strong.with_changes(max_climb_mps=3.0)
    assert _rate(ClimbLimits(climb_max_mps=8.0), 100.0, 250.0, weak) == pytest.approx(3.0, abs=0.3)
    assert get_flavour("px4").climb_limits is None


@pytest.mark.sitl
def test_set_climb_limits_sets_the_tecs_parameters_and_the_flavour_flies_them():
    sim = Simulator([VehicleConfig(flavour="ardupilot", home=HOME, airborne=(150.0, 0.0))],
                    speedup=math.inf, base_port=0, lockstep=True, dt=0.1)
    try:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=1e6)
        v.clock = lambda: sim.sim_time
        v.idle = lambda: sim.step(0.1)
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert v.get_param("TECS_CLMB_MAX") == pytest.approx(5.0)
        assert v.get_param("TECS_SINK_MAX") == pytest.approx(5.0)
        assert v.get_param("TECS_SINK_MIN") == pytest.approx(2.0)
        got = ArduPilot().set_climb_limits(v, 3.5, 2.5)
        assert got == {"TECS_CLMB_MAX": 3.5, "TECS_SINK_MAX": 2.5}
        assert sim.vehicles[0].ap.climb_limits == ClimbLimits(climb_max_mps=3.5, sink_max_mps=2.5)
        conn.close()
    finally:
        sim.close()
