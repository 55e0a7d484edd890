"""MAVLink 2 signing from the clients' side: one key-file format for sitl-sim and our clients,
and a signed vehicle that obeys only signed clients (ours, through ``connect_pymavlink``)."""
from __future__ import annotations

import os

import pytest
from hypothesis import given, settings, strategies as st

from mission_planner.autopilots import PX4
from mission_planner.errors import InputError
from mission_planner.mavlink.signing import read_signing_key
from sitl_sim.cli import _read_key as sitl_read_key

KEY = bytes(range(32))


def _both(path):
    """(client result, sitl result): the key, or the exception type's family."""
    try:
        mine = read_signing_key(path)
    except InputError as e:
        assert str(path) in str(e) and "--signing-key" in str(e) and "\n" not in str(e)
        mine = "refused"
    try:
        theirs = sitl_read_key(str(path))
    except (ValueError, OSError):
        theirs = "refused"
    return mine, theirs


@pytest.mark.parametrize("content", [
    KEY,                                    # raw
    b"0" * 32,                              # 32 bytes that look like hex: raw wins in both
    KEY.hex().encode(),                     # hex
    KEY.hex().upper().encode() + b"\n",     # upper case, newline
    b"  " + KEY.hex().encode() + b"\r\n",   # surrounding white space
    " ".join(f"{b:02x}" for b in KEY).encode(),   # spaced hex (bytes.fromhex allows it)
    KEY.hex()[:-2].encode(),                # 31 bytes of hex
    KEY.hex().encode() + b"00",             # 33 bytes of hex
    KEY + b"\x00",                          # 33 raw bytes
    KEY[:-1],                               # 31 raw bytes
    b"",                                    # empty
    b"zz" * 32,                             # not hex
    "é".encode() * 32,                      # not ASCII (64 bytes)
    KEY + KEY,                              # 64 raw bytes: not hex
])
def test_client_and_sitl_read_the_same_files(tmp_path, content):
    p = tmp_path / "key"
    p.write_bytes(content)
    mine, theirs = _both(p)
    assert mine == theirs
    if mine != "refused":
        assert len(mine) == 32


def test_missing_key_file_is_refused_by_both(tmp_path):
    assert _both(tmp_path / "nope") == ("refused", "refused")


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=80),
                 st.text("0123456789abcdefABCDEF \n", min_size=60, max_size=70).map(str.encode)))
def test_any_file_reads_alike(tmp_path_factory, content):
    p = tmp_path_factory.mktemp("k") / "key"
    p.write_bytes(content)
    mine, theirs = _both(p)
    assert mine == theirs


def test_connect_pymavlink_rejects_a_short_key():
    from mission_planner.mavlink.link import connect_pymavlink
    with pytest.raises(ValueError):
        connect_pymavlink("udpout://127.0.0.1:9", signing_key=b"short")


def free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _signer(key: bytes | None, ts: int, sysid: int = 1):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    m.mavlink20 = True
    if key is not None:
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = key, True, ts
    return m


def test_signed_connection_signs_refuses_unsigned_forged_replayed():
    """Unit level, no vehicle: our connection signs what it sends and turns unsigned, forged,
    replayed and stale frames into BAD_DATA -- and one forged frame with a far-future timestamp
    does not lock the genuine vehicle out (pymavlink 2.4.50's own check does: see signing.py)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from mission_planner.mavlink.link import connect_pymavlink
    conn = connect_pymavlink(f"udpin://127.0.0.1:{free_udp_port()}", signing_key=KEY)
    try:
        frame = conn.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(conn.mav)
        assert frame[0] == 0xFD and frame[2] & 0x01          # MAVLink 2, incompat flag SIGNED
        t = conn.mav.signing.timestamp
        hb = mavlink.MAVLink_heartbeat_message(1, 12, 0, 0, 4, 3)

        def parse(buf: bytes) -> str:
            m = conn.mav.parse_char(bytearray(buf))
            return m.get_type() if m is not None else "nothing"

        first = hb.pack(_signer(KEY, t + 5))
        assert parse(first) == "HEARTBEAT"
        assert parse(hb.pack(_signer(None, 0))) == "BAD_DATA"                   # unsigned
        assert parse(hb.pack(_signer(os.urandom(32), t + 6))) == "BAD_DATA"     # forged
        assert parse(hb.pack(_signer(os.urandom(32), t + 10**12))) == "BAD_DATA"  # forged, future
        assert parse(hb.pack(_signer(KEY, t + 100))) == "HEARTBEAT"            # not locked out
        assert parse(first) == "BAD_DATA"                                       # replay
        assert parse(hb.pack(_signer(KEY, t - 200 * 100_000, sysid=7))) == "BAD_DATA"  # stale stream
        assert parse(hb.pack(_signer(KEY, t + 200, sysid=7))) == "HEARTBEAT"
    finally:
        conn.close()


# ------------------------------------------------------------------ end to end against the SITL
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from pymavlink.dialects.v20 import common as C  # noqa: E402

from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.mission_transfer import PymavlinkMissionClient, differences  # noqa: E402
from mission_planner.mission import mission_from_waypoints  # noqa: E402
from mission_planner.mission_files import read_mission, write_mission  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)
MP = [sys.executable, "-m", "mission_planner.cli"]


def _mission(n_wp: int = 6, alt: float = 150.0):
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    wp = [(300.0 * k, 1500.0 + 800.0 * k, alt) for k in range(n_wp)]
    return mission_from_waypoints(np.array(wp), frame, cruise_mps=60.0)


import numpy as np  # noqa: E402


class _Raw:
    """A raw MAVLink 2 sender: unsigned, or signed with ``key`` from ``ts`` on."""

    def __init__(self, port: int, sysid: int, key: bytes | None = None, ts: int | None = None,
                 sock: socket.socket | None = None) -> None:
        self.sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.addr = ("127.0.0.1", port)
        self.mav = _signer(key, ts if ts is not None else _now_ts(), sysid)
        self.sent = 0

    def send(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.addr)
        self.sent += 1
        return buf

    def replies(self) -> list:
        p = C.MAVLink(None)
        p.robust_parsing = True
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += [m for m in p.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def _now_ts() -> int:
    import time
    return int((time.time() - 1420070400) * 1e5)


def _attacks(sysid: int, lat: int, lon: int) -> list:
    """Commands, mission items and setpoints an intruder would send (N = len)."""
    out = [C.MAVLink_command_long_message(sysid, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
           C.MAVLink_command_long_message(sysid, 1, C.MAV_CMD_DO_SET_MODE, 0, 1, 4, 5, 0, 0, 0, 0),
           C.MAVLink_command_long_message(sysid, 1, C.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0),
           C.MAVLink_command_int_message(sysid, 1, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, C.MAV_CMD_DO_REPOSITION,
                                         0, 0, -1, 1, 0, 0, lat + 100000, lon, 50.0),
           C.MAVLink_param_set_message(sysid, 1, b"SIM_SPEEDUP", 1000.0, C.MAV_PARAM_TYPE_REAL32),
           C.MAVLink_mission_clear_all_message(sysid, 1, 0),
           C.MAVLink_mission_count_message(sysid, 1, 1, 0),
           C.MAVLink_mission_item_int_message(sysid, 1, 0, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              C.MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 0, 0, 0, lat, lon, 10.0, 0),
           C.MAVLink_mission_set_current_message(sysid, 1, 3)]
    for k in range(5):
        out.append(C.MAVLink_set_position_target_global_int_message(
            0, sysid, 1, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111000000, lat - 200000 * (k + 1), lon,
            30.0, 0, 0, 5, 0, 0, 0, 0, 0))
    return out


@pytest.mark.sitl
def test_signed_vehicles_obey_no_unsigned_forged_or_replayed_frame():
    """Two vehicles, each with its own key. A genuine client (ours) flies vehicle 1 in GUIDED;
    unsigned, wrongly signed, other-vehicle-key, replayed and stale frames -- commands, mission
    items, params and setpoints -- change nothing and are all counted as rejected."""
    from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
    from mission_planner.mavlink.vehicle import Vehicle
    k1, k2 = os.urandom(32), os.urandom(32)
    sim = Simulator([VehicleConfig(home=HOME, signing_key=k1, airborne=(200.0, 0.0), fs_timeout_s=1e6),
                     VehicleConfig(home=HOME, signing_key=k2, airborne=(200.0, 0.0))],
                    speedup=20.0, base_port=0)
    sim.start()
    try:
        v1 = sim.vehicles[0]
        conn = connect_pymavlink(f"udpout://127.0.0.1:{v1.port}", signing_key=k1)
        own = Vehicle(conn, 1, speedup=20.0)
        own.handle(wait_heartbeat(conn, 1, timeout=5.0))
        own.wait_position()
        mission = _mission()
        PymavlinkMissionClient(conn, 1).upload(mission.for_flavour("px4"))
        lat, lon = int(own.tm.lla[0] * 1e7), int(own.tm.lla[1] * 1e7)
        for k in range(20):   # a genuine setpoint stream, then GUIDED
            own.send_position_target(np.array([own.tm.lla[0] + 0.01, own.tm.lla[1], own.tm.lla[2]]), None)
            own.pump(0.01)
        own.set_mode("offboard")
        genuine = v1.ap.setpoint
        assert v1.mode == "GUIDED" and genuine is not None
        # frames of the genuine client, recorded for replay
        rec = _Raw(v1.port, 255, k1)
        recorded = [rec.send(C.MAVLink_command_long_message(1, 1, C.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0))]
        own.wait(lambda: v1.mode == "LOITER", 10.0, "LOITER")
        assert "COMMAND_ACK" in {m.get_type() for m in rec.replies()}      # it was obeyed once
        own.set_mode("offboard")
        before = (v1.endpoint.rejected_unsigned, len(v1.ap.mission), v1.ap.setpoint.pos_ne, v1.mode,
                  v1.armed, sim.speedup, v1.mission_current)
        attackers = [_Raw(v1.port, 255), _Raw(v1.port, 255, os.urandom(32)), _Raw(v1.port, 255, k2),
                     _Raw(v1.port, 255, k1, ts=_now_ts() - 120 * 100_000)]       # stale stream
        sent = 0
        for a in attackers:
            for m in _attacks(1, lat, lon):
                a.send(m)
                sent += 1
        for buf in recorded * 3:                                               # replays
            rec.sock.sendto(buf, rec.addr)
            sent += 1
        for _ in range(30):                                                    # keep it flying GUIDED
            own.send_position_target(np.array([own.tm.lla[0] + 0.01, own.tm.lla[1], own.tm.lla[2]]),
                                     None)
            own.pump(0.01)
        own.pump(0.5)
        after = (v1.endpoint.rejected_unsigned, len(v1.ap.mission), v1.ap.setpoint.pos_ne, v1.mode,
                 v1.armed, sim.speedup, v1.mission_current)
        assert after[0] - before[0] == sent, (sent, after[0] - before[0])
        assert after[1] == before[1] and after[3:] == before[3:], (before, after)
        # setpoints of the attackers went south; the vehicle's target is still the genuine one
        assert after[2][0] >= before[2][0] - 1.0
        for a in attackers + [rec]:
            got = {m.get_type() for m in a.replies()}
            assert not got & {"COMMAND_ACK", "MISSION_REQUEST_INT", "MISSION_ACK", "PARAM_VALUE"}, got
        held = PymavlinkMissionClient(conn, 1).download()
        assert differences(PX4().normalise(mission.for_flavour("px4")), held) == []
        own.wait(lambda: any("Signing: rejected" in t for t in own.tm.statustext), 30.0, "STATUSTEXT")
        n = max(int(t.split()[2]) for t in own.tm.statustext if t.startswith("Signing: rejected"))
        assert n >= 1
        # and vehicle 2 refuses vehicle 1's key
        c2 = _Raw(sim.vehicles[1].port, 255, k1)
        c2.send(C.MAVLink_command_long_message(2, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
        own.pump(0.3)
        assert not [m for m in c2.replies() if m.get_type() == "COMMAND_ACK"]
        print(f"\nsigning: {sent} unsigned/forged/wrong-key/stale/replayed frames sent, "
              f"{after[0] - before[0]} rejected, 0 obeyed")
        conn.close()
    finally:
        sim.close()


def _sitl(tmp_path: Path, key_file: Path, speedup: float = 10.0, extra=()) -> tuple[subprocess.Popen, int]:
    port = 20000 + (os.getpid() * 7) % 20000
    proc = subprocess.Popen(["sitl-sim", "--speedup", str(speedup), "--base-port", str(port),
                             "--signing-key", str(key_file), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            executable=str(Path(sys.executable).with_name("sitl-sim")))
    for line in proc.stdout:
        if line.strip() == "ready":
            return proc, port
    raise AssertionError("sitl-sim did not start")


@pytest.mark.sitl
def test_upload_and_download_commands_work_signed_and_nothing_else_does(tmp_path):
    key = tmp_path / "key.hex"
    key.write_text(os.urandom(32).hex() + "\n")
    wrong = tmp_path / "wrong.bin"
    wrong.write_bytes(os.urandom(32))
    plan = tmp_path / "m.plan"
    write_mission(_mission(), plan)
    other = tmp_path / "other.waypoints"
    write_mission(_mission(9, 180.0), other)
    proc, port = _sitl(tmp_path, key)
    url = f"udpout://127.0.0.1:{port}"
    try:
        def mp(*args, timeout=60):
            return subprocess.run(MP + list(args), capture_output=True, text=True, timeout=timeout)
        r = mp("upload", str(plan), "--connect", url, "--signing-key", str(key))
        assert r.returncode == 0 and "uploaded and verified" in r.stdout, r.stderr
        # the three refused clients at once: each waits out its 3 s, none changes the vehicle
        bad_runs = {f"upload {bad}": subprocess.Popen(
            MP + ["upload", str(other), "--connect", url, "--timeout", "3", "--attempts", "1", *bad],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for bad in ([], ["--signing-key", str(wrong)])}
        bad_runs["download"] = subprocess.Popen(
            MP + ["download", "--connect", url, "--timeout", "3", "-o", str(tmp_path / "x.plan")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for what, p in bad_runs.items():
            _, err = p.communicate(timeout=60)
            assert p.returncode == 4, (what, p.returncode, err)
            if what.startswith("upload"):
                last = err.strip().splitlines()[-1]
                assert last.startswith("mission-planner upload: error: ") and "Traceback" not in err, err
        assert not (tmp_path / "x.plan").exists()
        out = tmp_path / "back.plan"
        r = mp("download", "--connect", url, "--signing-key", str(key), "-o", str(out))
        assert r.returncode == 0, r.stderr
        assert differences(PX4().normalise(_mission().for_flavour("px4")),
                           read_mission(out).for_flavour("px4")) == []
    finally:
        proc.terminate()
        proc.wait(10)
