"""The storage model: what real ArduPlane and PX4 hold of a mission, on the client side
(``mission_planner.autopilots.storage``) and in the bundled SITL's flavours (``sitl_sim``), both
checked against the readback measured on the real autopilots (``tests/data/*.json``, see
docs/real-autopilots/missions.md) and against each other."""
from __future__ import annotations

import itertools
import json
import math
import sys
import time
from pathlib import Path

import pytest

import sitl_sim
from mission_planner.autopilots import ArduPilot, PX4
from mission_planner.errors import VehicleError
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import (MissionRefused, MissionRejected, TransferConfig,
                                                      PymavlinkMissionClient, differences,
                                                      upload_and_verify)
from mission_planner.mission import MissionItem
from sitl_sim.flavours import get_flavour
from sitl_sim.mission import MissionItem as SitlItem, stored_item

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_world import LockstepConn, World  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
ROUNDTRIP = json.loads((DATA / "mission-roundtrip.json").read_text())
PROBE = json.loads((DATA / "mission-probe-2026-12-15.json").read_text())
HOME = (47.397742, 8.545594, 488.0)
NAN = math.nan


def _num(v):
    return NAN if v is None else float(v)


def _item(seq: int, d: dict) -> MissionItem:
    return MissionItem(seq, d["frame"], d["command"], 0, d.get("autocontinue", 1),
                       _num(d["p1"]), _num(d["p2"]), _num(d["p3"]), _num(d["p4"]),
                       x=d["x"], y=d["y"], z=_num(d["z"]))


def _home() -> MissionItem:
    return MissionItem(0, 0, 16, x=round(HOME[0] * 1e7), y=round(HOME[1] * 1e7), z=HOME[2])


def _cases():
    """(autopilot, sent items laid out, ack, held item or None) from both measurements."""
    out = []
    ap, px = ArduPilot(), PX4()
    whole = ROUNDTRIP["arduplane_4.7dev"]["mission"]["items"]
    out.append(("roundtrip ardupilot whole", ap, [_item(i, e["sent"]) for i, e in enumerate(whole)], 0,
                [_item(i, e["held"]) for i, e in enumerate(whole)]))
    sent_px4 = [_item(i - 1, e["sent"]) for i, e in enumerate(whole) if i > 0]
    for e in ROUNDTRIP["px4_1.16dev_sih_airplane"]["per_item"]:
        sent = next(s for s, w in zip(sent_px4, whole[1:]) if w["label"] == e["label"])
        held = None if e["held"] is None else [_item(0, dict(e["held"], autocontinue=1))]
        out.append((f"roundtrip px4 {e['label']}", px, [MissionItem(0, sent.frame, sent.command, 0, 1,
                                                                    *sent.params, x=sent.x, y=sent.y, z=sent.z)],
                    e["ack"], held))
    for key, autopilot in (("arduplane", ap), ("px4", px)):
        for e in PROBE[key]["per_item"]:
            pre = [_home()] if autopilot.home_at_seq0 else []
            sent = pre + [_item(len(pre), e["sent"])]
            held = None
            if e.get("held") is not None:
                held = pre + [_item(len(pre), e["held"])]
            out.append((f"probe {key} {e['label']}", autopilot, sent, e["ack"], held))
    return out


CASES = _cases()


@pytest.mark.parametrize("label, autopilot, sent, ack, held", CASES, ids=[c[0] for c in CASES])
def test_client_model_matches_real_readback(label, autopilot, sent, ack, held):
    refusal = autopilot.refusal(sent)
    if ack != 0:
        assert refusal is not None and refusal.code == ack, refusal
        return
    assert refusal is None
    # home at seq 0 is the vehicle's own: its position is not the model's business
    assert differences(autopilot.normalise(sent), held, home_at_seq0=autopilot.home_at_seq0) == []


def _sitl(item: MissionItem, flavour: str) -> MissionItem:
    st = get_flavour(flavour).mission_storage
    s = stored_item(SitlItem(item.seq, item.frame, item.command, 0, item.autocontinue, *item.params,
                             item.x, item.y, item.z), st)
    return MissionItem(s.seq, s.frame, s.command, 0, s.autocontinue, s.param1, s.param2, s.param3,
                       s.param4, x=s.x, y=s.y, z=s.z)


def test_client_and_sitl_tables_agree_on_a_grid():
    values = [-300.7, -250.5, -1.5, 0.0, 0.5, 2.5, 9.5, 255.9, 300.0, 355.0, 1e5]
    commands = [16, 17, 18, 19, 20, 21, 22, 31, 93, 112, 177, 178, 183, 189, 201, 206]
    n = 0
    for autopilot, flavour in ((ArduPilot(), "ardupilot"), (PX4(), "px4")):
        for cmd, frame, (a, b) in itertools.product(commands, (0, 2, 3, 5, 6),
                                                    itertools.combinations(values, 2)):
            it = MissionItem(0, frame, cmd, 0, 0, a, b, -a, b / 3.0, x=473977420, y=85455940,
                             z=abs(a) + 0.123)
            want = autopilot.storage.normalise_item(it)
            assert differences([want], [_sitl(it, flavour)]) == [], (flavour, it)
            n += 1
    assert n > 1000


@pytest.mark.parametrize("autopilot, key", [(ArduPilot(), "arduplane_4.7dev"),
                                            (PX4(), "px4_1.16dev_sih_airplane")])
def test_fence_storage_matches_real_readback(autopilot, key):
    fence = ROUNDTRIP[key]["fence"]["items"]
    sent = [_item(i, e["sent"]) for i, e in enumerate(fence)]
    held = [_item(i, e["held"]) for i, e in enumerate(fence)]
    assert differences(autopilot.storage.normalise_fence(sent), held) == []
    st = get_flavour("ardupilot" if autopilot.home_at_seq0 else "px4").mission_storage
    for s, h in zip(sent, held):
        got = stored_item(SitlItem(s.seq, s.frame, s.command, 0, s.autocontinue, *s.params, s.x, s.y,
                                   s.z, mission_type=1), st)
        assert (got.frame, got.autocontinue, got.param2) == (h.frame, h.autocontinue, h.param2)


def test_px4_refusal_is_client_side_and_names_the_item():
    class NoVehicle:
        def upload(self, items):
            raise AssertionError("nothing may be sent")

        def download(self):
            raise AssertionError("nothing may be sent")
    items = [MissionItem(0, 6, 22, x=1, y=1, z=50), MissionItem(1, 6, 18, param1=2, x=1, y=1, z=50)]
    with pytest.raises(MissionRefused, match="MAV_MISSION_UNSUPPORTED for item 1") as e:
        upload_and_verify(NoVehicle(), items, autopilot=PX4())
    assert isinstance(e.value, VehicleError) and e.value.exit_code == 5


# ------------------------------------------------------------------ the bundled SITL, over UDP
@pytest.fixture(scope="module")
def two_sitls():
    """Both flavours, lock-stepped: the client's waits move the clock (``LockstepConn``), so the
    vehicle's transfer timeouts and the client's are both sim seconds, whatever the machine's load."""
    cfg = dict(home=HOME + (0.0,), mission_ready_s=0.0, gps_ready_s=0.0)
    sim = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="ardupilot", **cfg),
                                       sitl_sim.VehicleConfig(flavour="px4", **cfg)],
                             lockstep=True, base_port=0)
    with sim:
        yield World(sim)


# A lossless local link: the test is about what the flavours store and answer, so the client
# never resends an item for a slow answer.
_PATIENT = TransferConfig(item_timeout_s=3.0, min_timeout_s=3.0, max_timeout_s=6.0)


def _client(sim_or_world, i):
    """A client of vehicle ``i``: on the sim clock for a lock-stepped ``World``, else wall clock."""
    world = sim_or_world if isinstance(sim_or_world, World) else None
    sim = world.sim if world else sim_or_world
    conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.vehicles[i].port}")
    clock = world.clock if world else time.monotonic
    if world:
        conn = LockstepConn(conn, world)
    hb = wait_heartbeat(conn, i + 1, 5, clock=clock)
    return conn, PymavlinkMissionClient(conn, i + 1, hb.get_srcComponent(), config=_PATIENT, clock=clock)


@pytest.mark.sitl
def test_sitl_flavours_store_the_probe_like_the_real_autopilots(two_sitls):
    """Every measured case through our SITL: same ACK code, same readback (float32)."""
    clients = {0: _client(two_sitls, 0), 1: _client(two_sitls, 1)}
    try:
        checked = 0
        for label, autopilot, sent, ack, held in CASES:
            conn, client = clients[0 if autopilot.home_at_seq0 else 1]
            if ack != 0:
                with pytest.raises(MissionRejected) as e:
                    client.upload(sent)
                assert e.value.code == ack, label
                continue
            client.upload(sent)
            got = client.download()
            assert differences(held, got, home_at_seq0=autopilot.home_at_seq0) == [], label
            if autopilot.home_at_seq0:      # our SITL's home item, in centimetres like ArduPlane's
                assert got[0].frame == 0 and abs(got[0].z - HOME[2]) < 0.01
            checked += 1
        assert checked >= 40
        # the whole PX4 probe: refused at the LOITER_TURNS item, as measured (ack 3, item 8)
        conn, client = clients[1]
        whole = ROUNDTRIP["arduplane_4.7dev"]["mission"]["items"][1:]
        with pytest.raises(MissionRejected, match="rejected item 8") as e:
            client.upload([_item(i, w["sent"]) for i, w in enumerate(whole)])
        assert e.value.code == ROUNDTRIP["px4_1.16dev_sih_airplane"]["mission_whole"]["ack"]
    finally:
        for conn, _ in clients.values():
            conn.close()


@pytest.mark.sitl
def test_sitl_ardupilot_no_space_at_boot_then_accepts():
    """ArduPlane's boot: NO_SPACE right after boot, accepted later; the client retries it."""
    sim = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="ardupilot", home=HOME + (0.0,))],
                             speedup=2, base_port=0)
    with sim:
        conn, client = _client(sim, 0)
        try:
            items = ArduPilot().layout(__import__("mission_planner.mission", fromlist=["Mission"]).Mission(
                (MissionItem(0, 6, 16, x=473987420, y=85455940, z=100.0),)))
            with pytest.raises(MissionRejected) as e:
                client.upload(items)
            assert e.value.code == 4                         # MAV_MISSION_NO_SPACE
            notes = []
            got = upload_and_verify(client, items, autopilot=ArduPilot(), progress=notes.append)
            assert len(got) == 2 and any("booting" in n for n in notes)
            assert sim.vehicles[0].t >= get_flavour("ardupilot").mission_storage.boot_no_space_s
            # no GPS fix yet at this point (measured ~9 sim-s): position reads 0,0
            m = conn.recv_match(type="GPS_RAW_INT", blocking=True, timeout=3)
            assert m is not None and (m.fix_type < 3) == (sim.vehicles[0].t < 9.0)
        finally:
            conn.close()
