"""Per-client telemetry streams: SET_MESSAGE_INTERVAL changes the asking client's streams only,
as a real autopilot's rates are per MAVLink channel; a client that never asks keeps the defaults."""
from __future__ import annotations

import math
from collections import Counter

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as C

from sitl_helpers import HOME
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LockstepGate
from sitl_sim.vehicle import DEFAULT_RATES_HZ

pytestmark = pytest.mark.sitl

GPI, ATT = C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, C.MAVLINK_MSG_ID_ATTITUDE


def test_set_message_interval_is_per_client(make_sim, link_to):
    sim = make_sim([VehicleConfig(home=HOME, airborne=(150.0, 90.0))], lockstep=True)
    a, b = link_to(sim), link_to(sim, source_system=254)
    a.wait("HEARTBEAT")
    b.wait("HEARTBEAT")
    # a: ATTITUDE off, GLOBAL_POSITION_INT at 5 Hz, SYS_STATUS off; b never asks
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, -1) == C.MAV_RESULT_ACCEPTED
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 200000) == C.MAV_RESULT_ACCEPTED
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_SYS_STATUS, -1) == C.MAV_RESULT_ACCEPTED
    a.drain()
    b.drain()
    nb = len(b.history)
    got = a.run_for(10.0)
    b.drain()
    mine = Counter(m.get_type() for m in got)
    theirs = Counter(m.get_type() for m in b.history[nb:])
    assert mine["ATTITUDE"] == 0 and mine["SYS_STATUS"] == 0
    assert 49 <= mine["GLOBAL_POSITION_INT"] <= 51
    assert 9 <= mine["HEARTBEAT"] <= 11 and 9 <= mine["MISSION_CURRENT"] <= 11   # its other defaults
    # b: every default stream at its default rate, whatever a asked for
    for name, hz in DEFAULT_RATES_HZ.items():
        assert abs(theirs[name] - 10.0 * hz) <= 1, (name, theirs)
    # GET_MESSAGE_INTERVAL answers each its own
    for link, want in ((a, 200000), (b, 100000)):
        assert link.command(C.MAV_CMD_GET_MESSAGE_INTERVAL, GPI) == C.MAV_RESULT_ACCEPTED
        assert link.wait("MESSAGE_INTERVAL", lambda m: m.message_id == GPI).interval_us == want
    # 0 restores a's default rate; b is still untouched
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 0) == C.MAV_RESULT_ACCEPTED
    a.drain()
    mine = Counter(m.get_type() for m in a.run_for(5.0))
    assert 49 <= mine["ATTITUDE"] <= 51
    # events still reach everyone: a mode change's HEARTBEAT and STATUSTEXT are not streams
    sim.vehicles[0].statustext("hello both")
    sim.poll()
    for link in (a, b):
        link.wait("STATUSTEXT", lambda m: m.text == "hello both")


def test_a_client_with_nothing_due_gets_no_datagram(make_sim, link_to):
    """Streams switched off are not sent at all: the client's socket stays empty but for the
    1 Hz HEARTBEAT (which cannot be switched off) -- the simulator's cost per client follows
    what the client asked for."""
    sim = make_sim([VehicleConfig(home=HOME, airborne=(150.0, 90.0))], lockstep=True)
    a = link_to(sim)
    a.wait("HEARTBEAT")
    for name in DEFAULT_RATES_HZ:
        if name != "HEARTBEAT":
            assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(C, f"MAVLINK_MSG_ID_{name}"), -1) \
                == C.MAV_RESULT_ACCEPTED
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, -1) == C.MAV_RESULT_DENIED
    a.drain()
    got = Counter(m.get_type() for m in a.run_for(10.0))
    assert set(got) == {"HEARTBEAT"} and 9 <= got["HEARTBEAT"] <= 11, got


def test_clients_asking_the_same_share_a_table_until_one_asks_otherwise(make_sim, link_to):
    """Equal per-client tables are one table (walked once per instant); a later request copies
    it first, so the other client's streams do not change."""
    sim = make_sim([VehicleConfig(home=HOME, airborne=(150.0, 90.0))], lockstep=True)
    a, b = link_to(sim), link_to(sim, source_system=254)
    a.wait("HEARTBEAT")
    b.wait("HEARTBEAT")
    for link in (a, b):
        assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, -1) == C.MAV_RESULT_ACCEPTED
    v = sim.vehicles[0]
    assert len(v._client_streams) == 2 and len(v._groups) == 1
    assert a.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 200000) == C.MAV_RESULT_ACCEPTED
    assert len(v._groups) == 2
    a.drain()
    b.drain()
    nb = len(b.history)
    mine = Counter(m.get_type() for m in a.run_for(3.0))
    b.drain()
    theirs = Counter(m.get_type() for m in b.history[nb:])
    assert 14 <= mine["ATTITUDE"] <= 16 and theirs["ATTITUDE"] == 0
    assert 29 <= mine["GLOBAL_POSITION_INT"] <= 31 and 29 <= theirs["GLOBAL_POSITION_INT"] <= 31
    # the same again (at another instant, so another phase): b's table is its own, not a's
    assert b.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, ATT, 200000) == C.MAV_RESULT_ACCEPTED
    b.drain()
    nb = len(b.history)
    a.run_for(1.0)
    b.drain()
    assert 4 <= Counter(m.get_type() for m in b.history[nb:])["ATTITUDE"] <= 6


def test_lockstep_what_an_input_broadcasts_reaches_the_others_after_the_instant():
    """In lock-step a client's input is handled while the clock stands at a boundary, where the
    participants may be answering it. What the input makes the vehicle broadcast (here the
    PARAM_VALUE echo of a PARAM_SET) goes to its sender at once and to every other client only
    once the clock has moved on: before the next boundary's telemetry, never while a
    participant may still be answering the boundary (whether it saw the echo would depend on
    which process ran first)."""
    gate = LockstepGate({1: 0.1})
    sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 90.0))], speedup=math.inf, base_port=0, gate=gate)
    sim.start()
    links = []
    try:
        for src in (255, 254):
            c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.ports[0]}", source_system=src)
            c.mav.heartbeat_send(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5) is not None
            links.append(c)
        part, other = links          # the participant (it answers the clock) and a ground station
        assert sim.sim_time == 0.0   # the clock stands at 0 until the participant answers
        other.mav.param_set_send(1, 1, b"FW_AIRSPD_TRIM", 55.0, C.MAV_PARAM_TYPE_REAL32)
        echo = other.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert echo is not None and echo.param_value == pytest.approx(55.0)     # the sender: at once
        assert part.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.3) is None
        assert sim.sim_time == 0.0
        part.mav.system_time_send(0, 0)             # the participant has answered t = 0
        seen = []
        while True:
            m = part.recv_match(type=["PARAM_VALUE", "GLOBAL_POSITION_INT"], blocking=True, timeout=5)
            assert m is not None, seen
            if m.get_type() == "PARAM_VALUE":
                break
            seen.append(m.time_boot_ms)
        assert m.param_value == pytest.approx(55.0)
        assert all(ms == 0 for ms in seen), seen     # before the 0.1 s boundary's position
    finally:
        for c in links:
            c.close()
        sim.close()
