"""End-to-end tests with pymavlink over real UDP (lock-step: deterministic, in sim time)."""
from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.mission import MissionItem, stored_item
from sitl_sim.autopilot import isa_density_ratio
from sitl_sim import AircraftParams, VehicleConfig
from sitl_sim.geo import LocalFrame

from sitl_helpers import HOME, item_with_target, mission_item, same_item, zigzag_mission

pytestmark = pytest.mark.sitl
C = mavlink
FLAVOURS = ["px4", "ardupilot"]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_heartbeat_and_default_streams(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    hb = link.wait("HEARTBEAT", sim_timeout=0.05)   # sent at once to a new peer
    assert hb.type == C.MAV_TYPE_FIXED_WING and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.autopilot == (C.MAV_AUTOPILOT_PX4 if flavour == "px4" else C.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.base_mode & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
    t0 = sim.sim_time
    msgs = link.run_for(20.0)
    counts = {}
    for m in msgs:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert 198 <= counts["GLOBAL_POSITION_INT"] <= 202 and 198 <= counts["ATTITUDE"] <= 202
    assert 19 <= counts["HEARTBEAT"] <= 21
    for t in ("SYS_STATUS", "VFR_HUD", "GPS_RAW_INT", "HOME_POSITION", "MISSION_CURRENT", "EXTENDED_SYS_STATE",
              "SYSTEM_TIME"):
        assert counts.get(t, 0) >= 5, t
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert abs(gpi.time_boot_ms / 1000 - sim.sim_time) < 0.2 and sim.sim_time - t0 >= 20
    assert abs(gpi.lat * 1e-7 - HOME[0]) < 1e-6 and abs(gpi.alt - HOME[2] * 1000) < 10
    st = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    assert st.onboard_control_sensors_health & C.MAV_SYS_STATUS_GEOFENCE
    assert [m for m in msgs if m.get_type() == "GPS_RAW_INT"][-1].fix_type == 3
    home = [m for m in msgs if m.get_type() == "HOME_POSITION"][-1]
    assert abs(home.latitude - round(HOME[0] * 1e7)) <= 1


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_mission_50_items_upload_download_fly(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    items, wps = zigzag_mission(flavour, n_waypoints=48 if flavour == "px4" else 47)
    assert len(items) == 50
    t0 = sim.sim_time
    ack = link.upload(items)
    assert ack.type == C.MAV_MISSION_ACCEPTED
    assert sim.sim_time - t0 < 0.5        # event-driven: 50 items within a few physics steps
    got = link.download()
    assert len(got) == 50
    first = 0
    if flavour == "ardupilot":             # seq 0 reports the real home
        assert got[0].command == C.MAV_CMD_NAV_WAYPOINT and got[0].frame == C.MAV_FRAME_GLOBAL
        assert abs(got[0].x - round(HOME[0] * 1e7)) <= 1 and abs(got[0].z - HOME[2]) < 0.01
        first = 1
    store = sim.vehicles[0].flavour.mission_storage       # what this flavour keeps of each item
    for a, b in zip(items[first:], got[first:]):
        assert same_item(stored_item(MissionItem.from_msg(a), store), b), (a, b)
    link.px4_setup()               # px4: climb parameters, altitude-controller reset (TECS)
    assert link.arm() == C.MAV_RESULT_ACCEPTED
    assert link.set_mode("AUTO") == C.MAV_RESULT_ACCEPTED
    if flavour == "ardupilot":
        assert link.command(C.MAV_CMD_MISSION_START, 0, 0) == C.MAV_RESULT_ACCEPTED
    hb = link.wait("HEARTBEAT", lambda m: m.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.custom_mode == sim.vehicles[0].flavour.custom_modes["AUTO"]
    last_nav = len(items) - 1
    reached = []
    closest = [math.inf] * len(wps)
    while not reached or reached[-1] < last_nav:
        m = link.wait(["MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT"], sim_timeout=200.0)
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        else:
            n, e, _ = sim.vehicles[0].position_ned
            for k, (wn, we) in enumerate(wps):
                closest[k] = min(closest[k], math.hypot(n - wn, e - we))
    assert reached == list(range(first, last_nav + 1))
    assert max(closest) <= 100.0 + 1.0     # every waypoint really reached (acceptance radius 100 m)
    cur = link.wait("MISSION_CURRENT")
    assert cur.seq == last_nav
    assert sim.vehicles[0].mode == "AUTO"


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_legacy_float_items_rerequest_and_clear(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    items, _ = zigzag_mission(flavour, n_waypoints=5)
    t0 = sim.sim_time
    ack = link.upload(items, legacy=True, skip_first_request=True)   # the vehicle must ask again
    assert ack.type == C.MAV_MISSION_ACCEPTED
    assert 0.45 <= sim.sim_time - t0 <= 1.0
    got = link.download(legacy=True)
    start = 1 if flavour == "ardupilot" else 0
    for a, b in zip(items[start:], got[start:]):
        assert a.command == b.command and abs(a.x * 1e-7 - b.x) < 1e-5 and abs(a.y * 1e-7 - b.y) < 1e-5  # float32
    # SET_CURRENT, then CLEAR_ALL and count 0
    link.mav.mission_set_current_send(1, 1, 3)
    assert link.wait("MISSION_CURRENT", lambda m: m.seq == 3).total == len(items)
    link.mav.mission_clear_all_send(1, 1, 0)
    assert link.wait("MISSION_ACK").type == C.MAV_MISSION_ACCEPTED
    assert len(link.download()) == (1 if flavour == "ardupilot" else 0)
    assert link.upload(items).type == C.MAV_MISSION_ACCEPTED
    assert link.upload([]).type == C.MAV_MISSION_ACCEPTED   # count 0 clears
    assert len(link.download()) == (1 if flavour == "ardupilot" else 0)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_out_of_order_item_is_rerequested(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    items, _ = zigzag_mission(flavour, n_waypoints=3)
    link.mav.mission_count_send(1, 1, len(items), 0)
    assert link.wait("MISSION_REQUEST_INT").seq == 0
    link.mav.send(item_with_target(items[2], 1))          # wrong one
    assert link.wait("MISSION_REQUEST_INT").seq == 0       # asked again for 0
    assert link.upload(items).type == C.MAV_MISSION_ACCEPTED


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_params(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    link.mav.param_request_list_send(1, 1)
    first = link.wait("PARAM_VALUE")
    values = {first.param_index: first}
    while len(values) < first.param_count:
        m = link.wait("PARAM_VALUE")
        values[m.param_index] = m
    assert sorted(values) == list(range(first.param_count)) and first.param_count >= 10
    by_name = {m.param_id: m for m in values.values()}
    sysid_name = "MAV_SYS_ID" if flavour == "px4" else "SYSID_THISMAV"
    p = by_name[sysid_name]
    assert p.param_type == C.MAV_PARAM_TYPE_INT32
    if flavour == "px4":   # int bytes packed into the float
        assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 1
    else:
        assert p.param_value == 1.0
    assert "SIM_SPEEDUP" in by_name
    fs_name = "COM_OF_LOSS_T" if flavour == "px4" else "GUID_TIMEOUT"
    link.mav.param_set_send(1, 1, fs_name.encode(), 7.5, C.MAV_PARAM_TYPE_REAL32)
    m = link.wait("PARAM_VALUE", lambda m: m.param_id == fs_name)
    assert m.param_value == 7.5 and sim.vehicles[0].ap.fs_timeout == 7.5
    link.mav.param_set_send(1, 1, fs_name.encode(), -3.0, C.MAV_PARAM_TYPE_REAL32)   # out of range: kept
    assert link.wait("PARAM_VALUE", lambda m: m.param_id == fs_name).param_value == 7.5
    cruise = "FW_AIRSPD_TRIM" if flavour == "px4" else "AIRSPEED_CRUISE"
    link.mav.param_set_send(1, 1, cruise.encode(), 500.0, C.MAV_PARAM_TYPE_REAL32)   # above max speed
    assert link.wait("PARAM_VALUE", lambda m: m.param_id == cruise).param_value == 60.0
    link.mav.param_request_read_send(1, 1, b"", 2)
    assert link.wait("PARAM_VALUE").param_index == 2
    link.mav.param_request_read_send(1, 1, cruise.encode(), -1)
    assert link.wait("PARAM_VALUE").param_id == cruise


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_commands_acks_and_capabilities(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(150.0, 90.0))], lockstep=True)
    link = link_to(sim)
    assert link.command(31999) == C.MAV_RESULT_UNSUPPORTED
    assert link.command(C.MAV_CMD_REQUEST_MESSAGE, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == C.MAV_RESULT_ACCEPTED
    av = link.wait("AUTOPILOT_VERSION")
    assert av.capabilities & C.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert link.command(C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == C.MAV_RESULT_ACCEPTED
    link.wait("AUTOPILOT_VERSION")
    # airborne: disarm refused unless forced
    assert link.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 0) == C.MAV_RESULT_DENIED
    assert link.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 7) == C.MAV_RESULT_DENIED   # out of range
    assert link.command(C.MAV_CMD_DO_SET_MODE, 1, 99, 99) == C.MAV_RESULT_DENIED
    assert link.command(C.MAV_CMD_MISSION_START, 0, 0) == C.MAV_RESULT_DENIED     # no mission
    # SET_MESSAGE_INTERVAL: ATTITUDE at 2 Hz, then disabled
    assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_ATTITUDE, 500000) == C.MAV_RESULT_ACCEPTED
    n = sum(1 for m in link.run_for(10.0) if m.get_type() == "ATTITUDE")
    assert 19 <= n <= 21
    assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_ATTITUDE, -1) == C.MAV_RESULT_ACCEPTED
    assert not any(m.get_type() == "ATTITUDE" for m in link.run_for(3.0))
    # REQUEST_DATA_STREAM is accepted (and does not break anything)
    link.mav.request_data_stream_send(1, 1, 0, 4, 1)
    # RTL then LOITER with confirmation in the heartbeat
    assert link.set_mode("RTL") == C.MAV_RESULT_ACCEPTED
    assert link.set_mode("LOITER") == C.MAV_RESULT_ACCEPTED
    # SET_MODE message
    link.mav.set_mode_send(1, C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, sim.vehicles[0].flavour.custom_modes["RTL"])
    link.wait("HEARTBEAT", lambda m: m.custom_mode == sim.vehicles[0].flavour.custom_modes["RTL"])
    # the speed change is honoured
    assert link.command(C.MAV_CMD_DO_CHANGE_SPEED, 0, 72.0, -1) == C.MAV_RESULT_ACCEPTED
    link.run_for(20.0)
    assert abs(sim.vehicles[0].state.airspeed - 72.0) < 0.5


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_takeoff_command_then_loiter(make_sim, link_to, flavour):
    """PX4 serves a NAV_TAKEOFF command (disarmed too: it waits in takeoff mode for the arming); a fixed-wing ArduPlane answers it FAILED (only QuadPlanes
    serve it, as measured on the real one) and takes off in TAKEOFF mode to TKOFF_ALT once armed."""
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    if flavour == "px4":
        link.px4_setup()           # climb parameters, altitude-controller reset (TECS)
        # accepted disarmed too, AMSL (as the real PX4): takeoff mode, on the ground until armed
        assert link.command(C.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 80.0 + HOME[2]) == C.MAV_RESULT_ACCEPTED
        link.wait("HEARTBEAT", lambda m: m.custom_mode == v.flavour.custom_modes["TAKEOFF"])
        link.run_for(5.0)
        assert v.on_ground and not v.armed
        assert link.arm() == C.MAV_RESULT_ACCEPTED
        end_mode = "LOITER"
    else:
        assert link.command(C.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 80.0) == C.MAV_RESULT_FAILED
        assert link.arm() == C.MAV_RESULT_ACCEPTED
        assert link.command(C.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 80.0) == C.MAV_RESULT_FAILED   # armed too
        assert v.on_ground
        link.mav.param_set_send(1, 1, b"TKOFF_ALT", 80.0, C.MAV_PARAM_TYPE_REAL32)
        link.wait("PARAM_VALUE", lambda m: m.param_id == "TKOFF_ALT" and m.param_value == 80.0)
        assert link.set_mode("TAKEOFF") == C.MAV_RESULT_ACCEPTED
        end_mode = "LOITER"
    loiter = v.flavour.custom_modes[end_mode]
    link.wait("HEARTBEAT", lambda m: m.custom_mode == loiter, sim_timeout=60.0)
    assert abs(v.state.alt - 80.0) < 3.0 and not v.on_ground


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_guided_setpoints_and_failsafe(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(150.0, 0.0), fs_timeout_s=3.0)],
                   lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    if flavour == "px4":
        assert link.set_mode("GUIDED") == C.MAV_RESULT_DENIED          # no setpoint stream yet
    frame = LocalFrame(*HOME[:3])
    # a point moving east at 55 m/s, position + velocity (type_mask: ignore accel, yaw, yaw rate)
    mask = 0b110111000000
    t_start = sim.sim_time
    start = (2000.0, -1500.0)

    def target(t):
        return start[0], start[1] + 55.0 * (t - t_start)

    sent = []

    def send_setpoint():
        sent.append(sim.sim_time)
        n, e = target(sim.sim_time)
        lat, lon, _ = frame.ned_to_geodetic(n, e, 0.0)
        link.mav.set_position_target_global_int_send(int(sim.sim_time * 1000), 1, 1,
                                                     C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
                                                     int(round(lat * 1e7)), int(round(lon * 1e7)), 180.0,
                                                     0.0, 55.0, 0.0, 0, 0, 0, 0, 0)
    send_setpoint()
    link.run_for(0.1)
    assert link.set_mode("GUIDED") == C.MAV_RESULT_ACCEPTED
    n0, e0, _ = v.position_ned
    for _ in range(1500):                  # 150 s at 10 Hz
        send_setpoint()
        link.run_for(0.1)
    n, e = target(sim.sim_time)
    pn, pe, pd = v.position_ned
    assert abs(-pd - 180.0) < 3.0 and v.mode == "GUIDED"
    if flavour == "ardupilot":
        # ArduPlane takes only the altitude: it circles where GUIDED began, no keep-alive needed
        assert math.hypot(pn - n0, pe - e0) < 2.5 * v.ap.params.loiter_radius
        link.run_for(10.0)
        assert v.mode == "GUIDED"
        return
    # PX4 path mode: on the line through the target along its velocity, at the trim airspeed
    # (not the 55 m/s sent) -- ahead of the target by now
    assert abs(pn - start[0]) < 30.0 and pe > e + 300.0
    # PX4 takes the trim as an equivalent airspeed: the true airspeed is higher up high
    tas = lambda eas: eas / math.sqrt(isa_density_ratio(HOME[2] - v.position_ned[2]))  # noqa: E731
    assert abs(v.state.airspeed - tas(v.ap.params.cruise_mps)) < 1.0
    # the trim parameter is the speed channel, flown at once in OFFBOARD
    link.mav.param_set_send(1, 1, b"FW_AIRSPD_TRIM", 55.0, C.MAV_PARAM_TYPE_REAL32)
    for _ in range(200):
        send_setpoint()
        link.run_for(0.1)
    assert abs(v.state.airspeed - tas(55.0)) < 0.5 and abs(v.position_ned[0] - start[0]) < 30.0
    # stop streaming: failsafe to loiter after the timeout, reported in STATUSTEXT
    link.wait("STATUSTEXT", lambda m: "Failsafe" in m.text, sim_timeout=5.0)
    assert 3.0 <= sim.sim_time - sent[-1] <= 3.2 and v.mode == "LOITER"
    link.wait("HEARTBEAT", lambda m: m.custom_mode == v.flavour.custom_modes["LOITER"])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_local_ned_velocity_setpoint(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(150.0, 0.0))], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    mask = 0b110111000111                 # velocity only
    for i in range(400):
        link.mav.set_position_target_local_ned_send(0, 1, 1, C.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                    -50.0, 20.0, -2.0, 0, 0, 0, 0, 0)
        if i == 2:
            assert link.set_mode("GUIDED") == C.MAV_RESULT_ACCEPTED
        link.run_for(0.1)
    vn, ve, vd = v.state.velocity_ned
    if v.flavour.offboard_flies_trim:     # PX4 fixed wing: the direction, at the trim airspeed
        assert abs(math.atan2(ve, vn) - math.atan2(20.0, -50.0)) < 0.02
        eas = v.ap.params.cruise_mps          # flown as an equivalent airspeed (true: higher up high)
        assert abs(math.hypot(vn, ve) - eas / math.sqrt(isa_density_ratio(HOME[2] - v.position_ned[2]))) < 1.0
    else:
        assert abs(vn + 50.0) < 1.0 and abs(ve - 20.0) < 1.0 and abs(vd + 2.0) < 0.3


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_reposition_and_guided_change_speed(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(150.0, 0.0))], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    frame = LocalFrame(*HOME[:3])
    lat, lon, _ = frame.ned_to_geodetic(-3000.0, 4000.0, 0.0)
    x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
    if flavour == "ardupilot":   # without the CHANGE_MODE flag and outside GUIDED, ArduPlane refuses
        assert link.command_int(C.MAV_CMD_DO_REPOSITION, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 0, 0, 0, x, y,
                                200.0) == C.MAV_RESULT_FAILED
    # PX4 takes param7 as AMSL whatever the frame: a client sends it AMSL in GLOBAL_INT
    fr, z = ((C.MAV_FRAME_GLOBAL_INT, HOME[2] + 200.0) if flavour == "px4"
             else (C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 200.0))
    assert link.command_int(C.MAV_CMD_DO_REPOSITION, fr, -1,
                            C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, 0, x, y, z) == C.MAV_RESULT_ACCEPTED
    assert link.command_int(C.MAV_CMD_GUIDED_CHANGE_SPEED, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0, 50.0) \
        == C.MAV_RESULT_ACCEPTED
    link.run_for(300.0)
    n, e, d = v.position_ned
    r = math.hypot(n + 3000.0, e - 4000.0)
    assert abs(r - v.ap.params.loiter_radius) < 30.0 and abs(-d - 200.0) < 3.0
    assert abs(v.state.airspeed - 50.0) < 0.5
    assert v.mode == ("LOITER" if flavour == "px4" else "GUIDED")
    # out-of-range lat
    assert link.command_int(C.MAV_CMD_DO_REPOSITION, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1, 1, 0, 0,
                            1_000_000_000, y, 200.0) == C.MAV_RESULT_DENIED


def test_px4_relative_frame_hold_descends_towards_its_number_as_amsl(make_sim, link_to):
    """The client bug PX4 1.16 showed in the field: a hold sent in GLOBAL_RELATIVE_ALT_INT is
    flown at param7 AMSL, i.e. far under a field above sea level, at the sink-rate setpoint."""
    sim = make_sim([VehicleConfig(flavour="px4", home=HOME, airborne=(150.0, 0.0), tecs_model=True)], lockstep=True)
    link = link_to(sim)
    v = sim.vehicles[0]
    lat, lon, _ = LocalFrame(*HOME[:3]).ned_to_geodetic(0.0, 0.0, 0.0)
    assert link.command_int(C.MAV_CMD_DO_REPOSITION, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, -1,
                            C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, 0, int(lat * 1e7), int(lon * 1e7),
                            150.0) == C.MAV_RESULT_ACCEPTED
    link.run_for(10.0)
    assert v.mode == "LOITER" and abs(v.ap._loiter.alt - (150.0 - HOME[2])) < 0.01
    assert 150.0 - v.state.alt > 8.0 and v.state.climb < -1.0      # ~2 m/s down, not a hold at 150 m


def test_crosswind_mission_reaches_waypoints(make_sim, link_to):
    wind = (0.0, 10.0, 0.0)                # 10 m/s from the west: a crosswind on the northbound legs
    sim = make_sim([VehicleConfig(home=HOME, aircraft=AircraftParams(wind_ned_mps=wind))], lockstep=True)
    link = link_to(sim)
    items, wps = zigzag_mission("px4", n_waypoints=12, width_m=200.0, leg_m=1500.0)
    assert link.upload(items).type == C.MAV_MISSION_ACCEPTED
    link.px4_setup()               # climb parameters, altitude-controller reset (PX4 TECS)
    assert link.arm() == C.MAV_RESULT_ACCEPTED
    assert link.set_mode("AUTO") == C.MAV_RESULT_ACCEPTED
    closest = [math.inf] * len(wps)
    reached = []
    while len(reached) < len(items):
        m = link.wait(["MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT"], sim_timeout=300.0)
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        else:
            n, e, _ = sim.vehicles[0].position_ned
            closest = [min(c, math.hypot(n - wn, e - we)) for c, (wn, we) in zip(closest, wps)]
    assert reached == list(range(len(items)))
    assert max(closest) < 100.0


def test_mission_with_land_disarms_on_the_ground(make_sim, link_to):
    sim = make_sim([VehicleConfig(home=HOME, airborne=(100.0, 0.0))], lockstep=True)
    link = link_to(sim)
    frame = LocalFrame(*HOME[:3])
    la1, lo1, _ = frame.ned_to_geodetic(2000.0, 0.0, 0.0)
    la2, lo2, _ = frame.ned_to_geodetic(4000.0, 0.0, 0.0)
    items = [mission_item(0, C.MAV_CMD_NAV_WAYPOINT, la1, lo1, 100.0, current=1),
             mission_item(1, C.MAV_CMD_DO_CHANGE_SPEED, p2=50.0, frame=C.MAV_FRAME_MISSION),
             mission_item(2, C.MAV_CMD_NAV_LAND, la2, lo2, 0.0)]
    assert link.upload(items).type == C.MAV_MISSION_ACCEPTED
    assert link.set_mode("AUTO") == C.MAV_RESULT_ACCEPTED
    link.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 2, sim_timeout=400.0)
    v = sim.vehicles[0]
    assert v.on_ground and not v.armed and v.state.alt == 0.0
    link.wait("HEARTBEAT", lambda m: not m.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)
    ext = link.wait("EXTENDED_SYS_STATE")
    assert ext.landed_state == C.MAV_LANDED_STATE_ON_GROUND
