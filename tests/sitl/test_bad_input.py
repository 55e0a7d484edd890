"""Bad input: garbage, truncated frames, wrong CRCs, other system ids, bad missions."""
from __future__ import annotations

import os
import random
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_helpers import HOME, item_with_target, mission_item, zigzag_mission
from sitl_sim import VehicleConfig

pytestmark = pytest.mark.sitl
C = mavlink


def _frame(msg, sysid=255) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190))


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_garbage_truncated_bad_crc_other_sysid(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(100.0, 0.0))], lockstep=True)
    link = link_to(sim)
    link.wait("HEARTBEAT")
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", sim.vehicles[0].port)
    rng = random.Random(7)
    arm_disarm = C.MAVLink_command_long_message(1, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    good = _frame(arm_disarm)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    other = _frame(C.MAVLink_command_long_message(2, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
    other_comp = _frame(C.MAVLink_command_long_message(1, 99, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                                       0, 0, 0, 0, 0))
    for _ in range(200):
        raw.sendto(os.urandom(rng.randint(1, 300)), addr)
    for payload in (b"", b"\xfd", b"\xfd\x09", good[:7], good[:-3], bytes(bad_crc), other, other_comp,
                    b"\xfe\x05" + os.urandom(20), bytes(bad_crc) + good[:10], b"\xfd\xff\x7f" + os.urandom(40)):
        raw.sendto(payload, addr)
    raw.sendto(good[:-1], addr)                       # truncated: must not poison the next datagram
    ping = _frame(C.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
    raw.sendto(ping, addr)
    msgs = link.run_for(10.0)
    hbs = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert 9 <= len(hbs) <= 11                        # heartbeat kept its rate
    v = sim.vehicles[0]
    assert v.armed, "a corrupted/foreign disarm must not be executed"
    assert v.endpoint.rx_bad > 0 and v.endpoint.rx_foreign >= 2
    raw.settimeout(1.0)
    got_ack = False
    for _ in range(50):                               # the vehicle answered the valid command after the junk
        try:
            data, _ = raw.recvfrom(65535)
        except socket.timeout:
            break
        p = mavlink.MAVLink(None)
        p.robust_parsing = True
        for m in p.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK" and m.command == 31999:
                assert m.result == C.MAV_RESULT_UNSUPPORTED
                got_ack = True
        if got_ack:
            break
    assert got_ack
    # and a normal client still works
    assert link.command(31999) == C.MAV_RESULT_UNSUPPORTED
    raw.close()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("bad,expected", [
    ("command", C.MAV_MISSION_UNSUPPORTED),
    ("frame", C.MAV_MISSION_UNSUPPORTED_FRAME),
    ("lat", C.MAV_MISSION_INVALID_PARAM5_X),
])
def test_bad_mission_item_keeps_old_mission(make_sim, link_to, flavour, bad, expected):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    old, _ = zigzag_mission(flavour, n_waypoints=4)
    assert link.upload(old).type == C.MAV_MISSION_ACCEPTED
    new, _ = zigzag_mission(flavour, n_waypoints=8)
    k = 3
    it = new[k]
    if bad == "command":
        new[k] = mission_item(k, 31000, it.x * 1e-7, it.y * 1e-7, it.z)
    elif bad == "frame":
        new[k] = mission_item(k, it.command, it.x * 1e-7, it.y * 1e-7, it.z, frame=C.MAV_FRAME_LOCAL_NED)
    else:
        new[k] = mission_item(k, it.command, 95.0, it.y * 1e-7, it.z)
    ack = link.upload(new)
    assert ack.type == expected
    got = link.download()
    assert len(got) == len(old)
    start = 1 if flavour == "ardupilot" else 0
    assert [(g.x, g.y, g.command) for g in got[start:]] == [(o.x, o.y, o.command) for o in old[start:]]
    assert sim.vehicles[0].ap.mission[-1].x == old[-1].x


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_upload_abandoned_then_restarted(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    items, _ = zigzag_mission(flavour, n_waypoints=4)
    link.mav.mission_count_send(1, 1, len(items), 0)
    link.wait("MISSION_REQUEST_INT")
    link.mav.send(item_with_target(items[0], 1))
    # silence: bounded re-requests in sim time, then the vehicle leaves the upload: ArduPilot
    # with OPERATION_CANCELLED, PX4 without a word (the real stacks do the same)
    msgs = link.run_for(10.0)
    reqs = [m for m in msgs if m.get_type() == "MISSION_REQUEST_INT"]
    assert reqs and all(r.seq == 1 for r in reqs)
    acks = [m for m in link.history if m.get_type() == "MISSION_ACK"]
    if flavour == "ardupilot":
        assert acks and acks[-1].type == C.MAV_MISSION_OPERATION_CANCELLED
    else:
        assert not acks
        assert not [m for m in link.run_for(2.0) if m.get_type() == "MISSION_REQUEST_INT"]
        # idle again: a late item gets an error, nothing is stored
        link.mav.send(item_with_target(items[1], 1))
        assert link.wait("MISSION_ACK").type == C.MAV_MISSION_ERROR
    assert len(link.download()) == (1 if flavour == "ardupilot" else 0)      # ArduPilot: home only
    assert link.upload(items).type == C.MAV_MISSION_ACCEPTED


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_request_for_missing_item_and_big_count(make_sim, link_to, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], lockstep=True)
    link = link_to(sim)
    link.mav.mission_request_int_send(1, 1, 5, 0)
    if flavour == "px4":
        # no download open: ignored without an answer, as the real PX4 does (with a mission
        # stored too: docs/real-autopilots/missions.md)
        assert not [m for m in link.run_for(1.0) if m.get_type() in ("MISSION_ACK", "MISSION_ITEM_INT")]
    else:
        assert link.wait("MISSION_ACK").type == C.MAV_MISSION_INVALID_SEQUENCE
    link.mav.mission_count_send(1, 1, 60000, 0)
    assert link.wait("MISSION_ACK").type == C.MAV_MISSION_NO_SPACE
    link.mav.command_long_send(1, 1, C.MAV_CMD_DO_SET_MODE, 0, float("nan"), float("inf"), 0, 0, 0, 0, 0)
    assert link.wait("COMMAND_ACK").result == C.MAV_RESULT_DENIED
    link.mav.param_set_send(1, 1, b"NOT_A_PARAM", 1.0, C.MAV_PARAM_TYPE_REAL32)
    link.mav.param_request_read_send(1, 1, b"", 9999)
    assert sum(1 for m in link.run_for(2.0) if m.get_type() == "HEARTBEAT") >= 2
