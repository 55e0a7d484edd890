"""Replacing a flying mission over real UDP (sitl_sim, paced at a high speed-up; every condition
in sim time): the partial write (MISSION_WRITE_PARTIAL_LIST) as the ArduPilot flavour serves it
and the PX4 flavour ignores it, and `lead.Leader` replanning in flight -- a partial write behind
the item being flown on ArduPilot, a full upload behind an interim DO_REPOSITION on PX4 -- without
the aircraft leaving AUTO/MISSION for longer than the upload."""
from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import sitl_sim
from mission_planner.errors import LinkError
from mission_planner.lead import LeadConfig, Leader, _Pending
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.mission_transfer import (MissionRejected, PymavlinkMissionClient, TransferConfig,
                                                      upload_and_verify, verify, write_partial)
from mission_planner.mavlink.threats import announcement_for
from mission_planner.mavlink.vehicle import Vehicle
from mission_planner.mission import mission_from_waypoints
from mission_planner.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from popup_cases import GOAL, START, popup_scenario  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0)
SPEEDUP = 20.0


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    return load_scenario(popup_scenario(tmp_path_factory.mktemp("partial"), "radar", 2000.0))


@pytest.fixture(scope="module")
def sim():
    air = dict(airborne=(START[2], 0.0), spawn_offset=(START[1], START[0]))   # north, east
    s = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="ardupilot", home=HOME, **air),
                                     sitl_sim.VehicleConfig(flavour="px4", home=HOME, **air),
                                     sitl_sim.VehicleConfig(flavour="ardupilot", home=HOME, mission_ready_s=0),
                                     sitl_sim.VehicleConfig(flavour="px4", home=HOME)],
                           speedup=SPEEDUP, base_port=0)
    with s:
        yield s


def _conn(port: int):
    c = connect_pymavlink(f"udpout://127.0.0.1:{port}", source_system=255)
    c.mav.heartbeat_send(6, 8, 0, 0, 0)
    assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None
    return c


def _vehicle(port: int) -> Vehicle:
    c = _conn(port)
    hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
    # speed-up 1 for the wall-clock hang guards of Vehicle.wait (nominal x 2): a loaded machine
    # runs this simulator far below its nominal 20x; every condition here is in sim time
    v = Vehicle(c, hb.get_srcSystem(), hb.get_srcComponent(), speedup=1.0)
    v.handle(hb)
    v.wait_valid_position(30.0)
    return v


def _items(world, n: int):
    wps = np.array([[START[0], START[1] + 500.0 * i, START[2]] for i in range(n)])
    return mission_from_waypoints(wps, world, cruise_mps=60.0, takeoff=False, end="loiter", change_speed=False)


def test_partial_write_ardupilot_flavour_serves_it_px4_flavour_ignores_it(sim, case):
    from mission_planner.autopilots import ArduPilot
    ap = ArduPilot()
    c = _conn(sim.ports[2])
    try:
        cl = PymavlinkMissionClient(c, sim.vehicle(3).sysid, 1)
        items = ap.layout(_items(case.world, 4))            # home + 4 waypoints + loiter = 6
        upload_and_verify(cl, items, autopilot=ap)
        new = [replace(it, seq=3 + i, current=0) for i, it in enumerate(_items(case.world, 5).items)]
        # 6 on board: 3..6 in one write (one appended), then 7 and 8 one write each
        assert write_partial(cl, new, len(items)) == 9
        expected = items[:3] + new
        verify(ap.normalise(expected), cl.download(), home_at_seq0=True)
        # ArduPilot's own rule: an end past the count is refused with MAV_MISSION_ERROR
        c.mav.mission_write_partial_list_send(sim.vehicle(3).sysid, 1, 2, 11)
        ack = c.recv_match(type="MISSION_ACK", blocking=True, timeout=5.0)
        assert ack is not None and ack.type == 1
        with pytest.raises(ValueError):
            write_partial(cl, new, 2)                        # start past the count: nothing sent
        bad = [replace(new[0], seq=9, command=5004)]         # a fence item in a mission
        with pytest.raises(MissionRejected):
            write_partial(cl, bad, 9)
    finally:
        c.close()
    c = _conn(sim.ports[3])                                 # PX4: no answer at all
    try:
        cl = PymavlinkMissionClient(c, sim.vehicle(4).sysid, 1,
                                    TransferConfig(upload_patience_s=0.5, max_retries=2, adaptive=False))
        t0 = time.monotonic()
        with pytest.raises(LinkError, match="MISSION_WRITE_PARTIAL_LIST"):
            write_partial(cl, [replace(new[0], seq=0)], 0, attempts=1)
        assert time.monotonic() - t0 < 5.0
        assert sim.vehicle(4).mission.stored[0] == []
    finally:
        c.close()


def _fly(v: Vehicle, sim_s: float, watch=None) -> list:
    t0, seen = v.clock(), []
    end = time.monotonic() + 60.0                 # hang guard only
    while v.clock() - t0 < sim_s and time.monotonic() < end:
        v.pump(0.02)
        if watch is not None:
            seen.append(watch())
    return seen


@pytest.mark.sitl
@pytest.mark.parametrize("index", [0, 1], ids=["ardupilot-partial", "px4-full-interim"])
def test_leader_replaces_the_flying_mission(sim, case, index):
    """The leader flies north in AUTO/MISSION; a radar pops up across the route. ArduPilot: the
    new items go in behind the one being flown (partial write, first item first), the mode never
    changes. PX4 (no partial writes): an interim DO_REPOSITION onto the new path while the full
    upload runs, then the new mission current and MISSION again. Both fly clear of the pop-up."""
    sv = sim.vehicle(index + 1)
    v = _vehicle(sim.ports[index])
    transfer = _conn(sim.ports[index])
    try:
        sc = case
        mission = mission_from_waypoints(np.array([START, GOAL]), sc.world, cruise_mps=60.0, takeoff=False,
                                         end="loiter", change_speed=False)
        lead = Leader(v, sc, sc.world.frame, mission.home,
                      LeadConfig(interim="always", iterations=200), say=lambda s: None, transfer_conn=transfer)
        lead.start(mission)
        old = list(sv.mission.stored[0])
        _fly(v, 2.0)
        assert sv.mode == "AUTO"
        threat = sc.popups[0].threat
        lead.pending.append(_Pending(announcement_for(threat, sc.world.frame), v.clock()))
        modes: list[str] = []
        real_upload = lead.client.upload

        def upload(items):                      # the real upload; the vehicle's mode when it ends
            real_upload(items)
            modes.append(sv.mode)
        lead.client.upload = upload
        assert lead.service() == 1
        (rec,) = lead.replans
        assert rec["ok"], rec
        if index == 0:
            assert rec["write"] == "partial" and rec["interim"] == "first item"
            stored = sv.mission.stored[0]
            start = len(stored) - rec["items"]
            # the items up to the one flown when the replan started are the old ones, unchanged
            assert stored[1:start] == old[1:start] and len(stored) >= len(old)
            assert sv.ap.current == start and sv.mode == "AUTO" and modes == []   # no full upload
        else:
            assert rec["write"] == "full" and rec["interim"] == "reposition"
            assert modes == ["LOITER"]                 # held on the new path while uploading
        seen = _fly(v, 8.0, lambda: (sv.mode, float(threat.signed_distance(v.position_enu(sc.world.frame)[None])[0])))
        assert seen and seen[-1][0] == "AUTO" and sum(m != "AUTO" for m, _ in seen) <= 20
        assert min(d for _, d in seen) > 0.0
        assert lead.last_seq is not None and sv.ap.current <= lead.last_seq
    finally:
        transfer.close()
        v.conn.close()
