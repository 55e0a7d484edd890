"""What the aircraft cannot do: energy (climb costs speed), stall with load factor, ground contact,
body rates. Pure-model tests use ``sitl_sim.model.step``; MAVLink behaviour goes over real UDP to
a lock-step Simulator."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as C

from sitl_helpers import HOME
from sitl_sim import VehicleConfig
from sitl_sim.model import (G, STALL_MARGIN, AircraftParams, AircraftState, Command, drag_to_weight,
                            max_bank_for_speed, stall_speed, step, sustained_climb)

DT = 0.02
# the bundled default, a small slow UAV and a fast one: nothing is tuned to one airframe
AIRFRAMES = [AircraftParams(),
             AircraftParams(cruise_mps=22.0, min_speed_mps=16.0, max_speed_mps=30.0, max_climb_mps=4.0,
                            max_sink_mps=3.0, max_bank_deg=35.0),
             AircraftParams(cruise_mps=120.0, min_speed_mps=80.0, max_speed_mps=160.0, max_climb_mps=20.0,
                            max_sink_mps=15.0, max_bank_deg=60.0)]


def _fly(state, params, cmd, seconds):
    for _ in range(int(round(seconds / DT))):
        state = step(state, params, cmd(state) if callable(cmd) else cmd, DT)
        yield state


def _last(it):
    s = None
    for s in it:
        pass
    return s


@pytest.mark.parametrize("p", AIRFRAMES, ids=["default", "small", "fast"])
def test_max_climb_is_sustained_at_cruise_on_part_throttle(p):
    """The stated climb limit is what the aircraft can do at cruise (mission climb-outs rely on it)."""
    s = _last(_fly(AircraftState(airspeed=p.cruise_mps), p, Command(p.cruise_mps, p.max_climb_mps), 60.0))
    assert abs(s.climb - p.max_climb_mps) < 0.05 and abs(s.airspeed - p.cruise_mps) < 0.2
    assert s.throttle < 1.0
    # ... and so is the stated sink limit, at idle
    s = _last(_fly(AircraftState(airspeed=p.cruise_mps), p, Command(p.cruise_mps, -p.max_sink_mps), 60.0))
    assert abs(s.climb + p.max_sink_mps) < 0.2 and abs(s.airspeed - p.cruise_mps) < 0.5


def test_climb_beyond_the_sustainable_costs_speed():
    p = AircraftParams(thrust_to_weight=0.25)          # weak engine: ~5 m/s sustained at cruise
    v0 = p.cruise_mps
    assert sustained_climb(p, v0) < 0.6 * p.max_climb_mps
    # height first (speed weight 0): the climb is flown and the speed bleeds ...
    track = list(_fly(AircraftState(airspeed=v0), p, Command(v0, p.max_climb_mps, speed_weight=0.0), 60.0))
    assert min(s.airspeed for s in track[:600]) < v0 - 8.0
    assert all(s.throttle > 0.99 for s in track[200:700])
    # ... until the underspeed protection gives up climb to hold the minimum speed
    end = track[-1]
    assert min(s.airspeed for s in track) > p.min_speed_mps - 0.5
    assert end.climb < p.max_climb_mps - 3.0
    assert abs(end.climb - sustained_climb(p, end.airspeed)) < 0.3
    # shared (speed weight 1): both fall short of the demand
    end = _last(_fly(AircraftState(airspeed=v0), p, Command(v0, p.max_climb_mps), 60.0))
    assert end.climb < p.max_climb_mps - 3.0 and end.airspeed < v0 - 0.3 and end.throttle > 0.99


def test_total_energy_changes_only_by_thrust_minus_drag():
    """h + V^2/2g is exchanged, not created: a zoom climb at idle loses exactly the drag work."""
    p = AircraftParams()
    s = AircraftState(d=-500.0, airspeed=75.0)
    e0 = s.alt + s.airspeed ** 2 / (2 * G)
    lost = 0.0
    for s1 in _fly(s, p, Command(50.0, 8.0, throttle=0.0, speed_weight=0.0), 6.0):
        v_m = 0.5 * (s.airspeed + s1.airspeed)
        lost += v_m * drag_to_weight(p, s.airspeed, s1.load_factor) * DT
        s = s1
    e1 = s.alt + s.airspeed ** 2 / (2 * G)
    assert s.airspeed < 60.0 and s.alt > 535.0           # speed became height
    assert abs((e0 - e1) - lost) < 0.01 * lost


def test_dive_gains_speed_up_to_the_drag_limit():
    p = AircraftParams()
    sink = p.max_sink_mps
    # unprotected, full thrust, fixed descent: speed grows until drag balances thrust plus gravity
    end = _last(_fly(AircraftState(d=-5000.0, airspeed=p.cruise_mps), p,
                     Command(p.cruise_mps, -sink, throttle=1.0, speed_weight=0.0, protect=False), 200.0))
    lo, hi = p.cruise_mps, 400.0
    for _ in range(60):                                  # V where T/W + sink/V = D/W
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if p.thrust_weight + sink / mid > drag_to_weight(p, mid) else (lo, mid)
    assert end.airspeed > p.max_speed_mps and abs(end.airspeed - lo) < 0.5
    # the autopilot keeps the same descent within its speed limit (idle, pitch for speed)
    track = list(_fly(AircraftState(d=-5000.0, airspeed=p.cruise_mps), p, Command(p.max_speed_mps, -sink), 120.0))
    assert max(s.airspeed for s in track) < p.max_speed_mps + 0.5
    assert track[-1].climb < -0.5 * sink


def test_stall_speed_rises_with_load_factor():
    p = AircraftParams()
    vs = p.stall_speed
    assert vs == pytest.approx(0.8 * p.min_speed_mps)
    for deg in (0.0, 30.0, 45.0, 60.0):
        assert stall_speed(p, math.radians(deg)) == pytest.approx(vs * math.sqrt(1 / math.cos(math.radians(deg))))
    # the protected bank keeps V >= 1.1 V_s sqrt(n)
    for v in (40.0, 45.0, 50.0, 60.0):
        phi = max_bank_for_speed(p, v)
        assert phi <= p.max_bank_rad + 1e-12
        assert v >= STALL_MARGIN * stall_speed(p, phi) - 1e-9
    assert max_bank_for_speed(p, STALL_MARGIN * vs) == 0.0
    assert math.degrees(max_bank_for_speed(p, p.min_speed_mps)) == pytest.approx(39.2, abs=0.1)


def test_protected_turn_at_min_speed_limits_the_bank_and_never_stalls():
    p = AircraftParams(max_bank_deg=70.0)
    s0 = AircraftState(d=-500.0, airspeed=p.min_speed_mps)
    track = list(_fly(s0, p, Command(p.min_speed_mps, 0.0, bank_rad=math.radians(60)), 60.0))
    assert not any(s.stalled for s in track)
    assert max(abs(s.bank) for s in track) <= max_bank_for_speed(p, p.min_speed_mps) + 0.01
    assert abs(track[-1].alt - 500.0) < 2.0


def test_forced_bank_beyond_the_speed_stalls_and_loses_height():
    p = AircraftParams(max_bank_deg=70.0)
    v = p.min_speed_mps
    s0 = AircraftState(d=-500.0, airspeed=v)
    assert stall_speed(p, math.radians(60)) > v           # 60 deg needs n = 2: V_s sqrt(2) = 50.9 > 45
    track = list(_fly(s0, p, Command(v, 0.0, bank_rad=math.radians(60), throttle=0.3, protect=False), 8.0))
    stalled = [s for s in track if s.stalled]
    assert stalled, "a 60 deg bank at 45 m/s must stall"
    first = stalled[0]
    assert abs(first.bank) < math.radians(61) and first.load_factor < 1 / math.cos(first.bank)
    assert first.turn_rate < G * math.tan(first.bank) / first.airspeed   # the wing cannot pull the turn
    assert 500.0 - track[-1].alt > 20.0
    # protected again, the autopilot recovers: wings level, nose down, then flies on
    rec = list(_fly(track[-1], p, Command(v, 0.0, bank_rad=math.radians(60)), 30.0))
    assert not rec[-1].stalled and rec[-1].airspeed > STALL_MARGIN * p.stall_speed


def test_body_rates_in_a_turn():
    p = AircraftParams()
    phi = math.radians(30)
    track = list(_fly(AircraftState(d=-300.0, airspeed=60.0), p, Command(60.0, 0.0, bank_rad=phi), 30.0))
    assert track[10].roll_rate == pytest.approx(math.radians(p.max_roll_rate_dps))
    assert track[10].body_rates[0] > 0.4                     # rolling in
    s = track[-1]
    w = G * math.tan(phi) / 60.0
    r, q, y = s.body_rates
    assert abs(r) < 1e-6 and q == pytest.approx(w * math.sin(phi), rel=1e-3)
    assert y == pytest.approx(w * math.cos(phi), rel=1e-3)


# -- over MAVLink ------------------------------------------------------------------------------------
def _texts(msgs):
    return [(m.severity, m.text) for m in msgs if m.get_type() == "STATUSTEXT"]


@pytest.mark.sitl
def test_dive_into_the_ground_is_a_crash(make_sim, link_to):
    sim = make_sim([VehicleConfig(home=HOME, airborne=(120.0, 0.0))], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    link.wait("HEARTBEAT", lambda m: m.system_status == C.MAV_STATE_ACTIVE)
    link.px4_climb_limits()        # PX4's altitude controller tuned to the airframe (sink 10 m/s)
    # a ground station sends the loiter to 50 m below the ground: the autopilot flies it
    assert link.command(C.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, -50.0) == C.MAV_RESULT_ACCEPTED
    msgs = []
    while not v.crashed and sim.sim_time < 60.0:
        msgs += link.run_for(1.0)
    msgs += link.run_for(2.0)
    assert v.crashed and v.on_ground and not v.armed
    c = v.crash
    assert 5.0 < c.t < 60.0 and c.sink_mps > 3.0 and c.position_ned[2] == 0.0
    assert "landing" in c.reason
    lat, lon, alt = v.crash_geodetic
    assert abs(alt - HOME[2]) < 1.0 and abs(lat - HOME[0]) < 0.05    # on the ground (flat local frame)
    crash_texts = [t for sev, t in _texts(msgs) if "crash" in t.lower() and sev <= C.MAV_SEVERITY_CRITICAL]
    assert crash_texts, _texts(msgs)
    hb = link.wait("HEARTBEAT")
    assert hb.system_status == C.MAV_STATE_EMERGENCY and not hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
    # it stays down: arming, takeoff and a mission start are refused, the position does not move
    assert link.arm() == C.MAV_RESULT_DENIED
    assert link.command(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 50.0) == C.MAV_RESULT_DENIED
    assert link.set_mode("RTL") == C.MAV_RESULT_DENIED
    pos = [m for m in link.run_for(3.0) if m.get_type() == "GLOBAL_POSITION_INT"]
    assert pos and all(m.relative_alt == 0 and m.vx == 0 and m.vy == 0 for m in pos)
    assert len({(m.lat, m.lon) for m in pos}) == 1


@pytest.mark.sitl
def test_upset_below_stall_speed_is_reported_and_recovered(make_sim, link_to):
    sim = make_sim([VehicleConfig(home=HOME, airborne=(800.0, 0.0))], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    link.run_for(5.0)                                    # established in the loiter turn
    att = [m for m in link.run_for(2.0) if m.get_type() == "ATTITUDE"]
    assert att and min(abs(m.yawspeed) for m in att) > 0.01 and max(abs(m.pitchspeed) for m in att) > 0.001
    st = v.ap.state                                      # an upset: a gust leaves it far below stall in a bank
    st.airspeed, st.bank, st.climb = 30.0, math.radians(40.0), 0.0
    alt0 = v.state.alt
    msgs = link.run_for(30.0)
    texts = [t.lower() for _, t in _texts(msgs)]
    assert any(t.startswith("stall:") for t in texts), texts
    assert "stall recovered" in texts
    lowest = min(m.relative_alt for m in msgs if m.get_type() == "GLOBAL_POSITION_INT") / 1000.0
    assert lowest < alt0 - 20.0 and not v.crashed and not v.state.stalled
    rolls = [m.rollspeed for m in msgs if m.get_type() == "ATTITUDE"]
    assert max(abs(r) for r in rolls) > 0.2              # the recovery rolled the wings level


@pytest.mark.sitl
def test_each_vehicle_flies_its_own_limits(make_sim, link_to):
    agile = AircraftParams(max_climb_mps=12.0, max_bank_deg=50.0)
    sluggish = AircraftParams(cruise_mps=40.0, min_speed_mps=30.0, max_speed_mps=50.0, max_climb_mps=3.0,
                              max_bank_deg=25.0)
    sim = make_sim([VehicleConfig(home=HOME, airborne=(100.0, 0.0), aircraft=agile),
                    VehicleConfig(home=HOME, airborne=(100.0, 0.0), aircraft=sluggish, spawn_offset=(0.0, 3000.0))],
                   lockstep=True)
    links = [link_to(sim, i) for i in range(2)]
    for link in links:
        link.px4_climb_limits()    # each PX4's altitude controller tuned to its own airframe
        assert link.command(C.MAV_CMD_GUIDED_CHANGE_ALTITUDE, 0, 0, 0, 0, 0, 0, 600.0) == C.MAV_RESULT_ACCEPTED
    climbs: list[list[float]] = [[], []]
    for _ in range(20):
        for i, link in enumerate(links):
            climbs[i] += [m.climb for m in link.run_for(0.5) if m.get_type() == "VFR_HUD"]
    late = [sorted(c[len(c) // 2:]) for c in climbs]
    median = [x[len(x) // 2] for x in late]
    # each climbs as its own thrust allows in its loiter turn (a turn costs climb), within its own limit
    for i, p in enumerate((agile, sluggish)):
        phi = abs(sim.vehicles[i].state.bank)
        assert median[i] == pytest.approx(min(p.max_climb_mps, sustained_climb(p, p.cruise_mps, phi)), abs=0.3)
        assert max(climbs[i]) <= p.max_climb_mps + 0.05
    assert median[0] > 2.5 * median[1]
    speeds = [v.state.airspeed for v in sim.vehicles]
    assert speeds[0] == pytest.approx(60.0, abs=1.0) and speeds[1] == pytest.approx(40.0, abs=1.0)
    banks = [abs(v.state.bank) for v in sim.vehicles]
    assert banks[1] <= math.radians(25.0) + 1e-9


@pytest.mark.sitl
@pytest.mark.parametrize("alt", [6.0, 50.0])
def test_takeoff_from_the_ground_climbs_out_without_touching_it_again(make_sim, link_to, alt):
    """Lift-off happens at the minimum speed, where the pitch loop would trade climb for speed:
    the takeoff's climb floor keeps it climbing (a sink back onto the runway would be a crash)."""
    sim = make_sim([VehicleConfig(home=HOME)], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    link.px4_setup()               # climb parameters, altitude-controller reset (PX4 TECS)
    assert link.arm() == C.MAV_RESULT_ACCEPTED
    assert link.command(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, HOME[2] + alt) == C.MAV_RESULT_ACCEPTED
    lowest_airborne = math.inf
    for _ in range(60):
        link.run_for(0.5)
        if not v.on_ground:
            lowest_airborne = min(lowest_airborne, v.state.alt)
    assert not v.crashed and not v.on_ground and abs(v.state.alt - alt) < 2.0
    assert lowest_airborne >= 0.0
