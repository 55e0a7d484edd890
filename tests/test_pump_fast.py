"""``Vehicle.fast_ids``: GLOBAL_POSITION_INT, ATTITUDE, GPS_RAW_INT, VFR_HUD, HOME_POSITION and MISSION_CURRENT unpacked straight into the telemetry
cache leave it exactly as pymavlink's decode + ``handle`` do, datagram by datagram, over a real
UDP socket: whole and split frames, garbage, bad CRCs, other systems, MAVLink 1 frames and
MAVLink 2 payloads cut short by their trailing zeros."""
import random
import socket

import numpy as np
from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import FAST_IDS, Vehicle
try:
    from test_fast_paths import _frames, _stream
except ImportError:                     # run as `python -m tests.test_pump_fast`
    from tests.test_fast_paths import _frames, _stream


def _more_frames(seed: int) -> list[bytes]:
    """Zero-truncated MAVLink 2 payloads (a level, still aircraft; no fix), GPS_RAW_INT and
    VFR_HUD, and MAVLink 1 frames (no extension fields)."""
    rng = random.Random(seed)
    v2 = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    v1 = mav1.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(90):
        mod, mav = (mav1, v1) if k % 3 == 0 else (mav2, v2)
        t = 50_000 + 100 * k
        r = rng.random()
        if r < 0.3:
            m = mod.MAVLink_global_position_int_message(t, rng.randrange(-10**9, 10**9), 0, 0,
                                                        rng.choice([0, 1500]), 0, 0, 0, 0)
        elif r < 0.6:
            m = mod.MAVLink_attitude_message(t, rng.random(), 0.0, rng.choice([0.0, -1.5]), 0.0, 0.0, 0.0)
        elif r < 0.7:
            m = mod.MAVLink_gps_raw_int_message(t * 1000, rng.choice([0, 2, 3]), 470000000, 80000000, 0,
                                                100, 100, 0, 0, rng.choice([0, 9]))
        elif r < 0.8:
            m = mod.MAVLink_vfr_hud_message(rng.choice([0.0, 21.5]), 20.0, 90, 50, 300.0, 0.0)
        elif r < 0.9:
            m = mod.MAVLink_home_position_message(rng.randrange(-10**9, 10**9), rng.choice([0, 80000000]),
                                                  rng.choice([0, 584000]), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                  0.0, 0.0, 0.0)
        else:
            m = mod.MAVLink_mission_current_message(rng.choice([0, 3, 300]))
        out.append(bytes(m.pack(mav)))
    return out


def _cache(v: Vehicle) -> tuple:
    tm = v.tm
    return (None if tm.lla is None else tm.lla.tolist(), tm.relative_alt, tm.vel_ned.tolist(), tm.roll,
            tm.pitch, tm.yaw, tm.body_rates, tm.time_boot_ms, tm.last_position_clock_s, tm.custom_mode, tm.fix_type, tm.airspeed,
            None if tm.home is None else tm.home.tolist(), tm.mission_current)


def test_fast_ids_leave_the_cache_as_decode_does():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    port = tx.getsockname()[1]
    fast = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1)
    ref = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1)
    fast.fast_ids = FAST_IDS
    decoded = {}
    for v in (fast, ref):
        def counting(b, decode=v.conn.mav.decode, seen=decoded.setdefault(id(v), [])):
            seen.append(b[7] if b[0] == 0xFD else b[5])
            return decode(b)
        v.conn.mav.decode = counting
    addrs = []
    for v in (fast, ref):
        v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        addrs.append(tx.recvfrom(1000)[1])
    frames = _frames(300, 4) + _more_frames(4)
    datagrams = _stream(frames, 4)
    changes = 0
    for d in datagrams:
        for a in addrs:
            tx.sendto(d, a)          # loopback: in the receiver's buffer when sendto returns
        before = _cache(ref)
        fast.pump()
        ref.pump()
        assert _cache(fast) == _cache(ref)
        changes += _cache(ref) != before
    tx.close()
    assert changes > 80
    # the whole GLOBAL_POSITION_INT / ATTITUDE frames went past pymavlink's decode (the split
    # ones and those after garbage go through its stream parser, which decodes them)
    n_fast, n_ref = (sum(k in FAST_IDS for k in decoded[id(v)]) for v in (fast, ref))
    assert n_fast < n_ref - 80, (n_fast, n_ref)


def test_a_listener_sees_every_message_again():
    """With ``on_message`` set (a command waiting for its ACK, say) nothing is taken past it."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    v = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{tx.getsockname()[1]}"), 1)
    v.fast_ids = FAST_IDS
    got = []
    v.on_message = lambda m: got.append(m.get_type())
    v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
    addr = tx.recvfrom(1000)[1]
    tx.sendto(b"".join(_frames(60, 3)), addr)
    v.pump()
    tx.close()
    assert {"GLOBAL_POSITION_INT", "ATTITUDE"} <= set(got)
    assert np.isfinite(v.tm.yaw) and v.tm.lla is not None


def test_skipped_ids_stay_skipped():
    """``skip_ids`` wins over ``fast_ids`` (the follower skips its peers' ATTITUDE)."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    v = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{tx.getsockname()[1]}"), 1)
    v.fast_ids = FAST_IDS
    v.skip_ids = frozenset((mav2.MAVLINK_MSG_ID_ATTITUDE,))
    v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
    addr = tx.recvfrom(1000)[1]
    tx.sendto(b"".join(_frames(60, 3)), addr)
    v.pump()
    tx.close()
    assert v.tm.lla is not None and v.tm.yaw == 0.0 and v.tm.body_rates == (0.0, 0.0, 0.0)


def test_send_fast_writes_pymavlinks_bytes():
    """``send_fast`` against ``mav.send(msg)``: the same frames (trailing zeros dropped, an
    all-zero payload kept at one byte), sequence numbers and counters."""
    from mission_planner.mavlink.vehicle import send_fast

    class Sink:
        def __init__(self) -> None:
            self.out: list[bytes] = []

        def write(self, b) -> None:
            self.out.append(bytes(b))

    rng = random.Random(8)
    a, b = Sink(), Sink()
    mav_a, mav_b = (mav2.MAVLink(s, srcSystem=255, srcComponent=190) for s in (a, b))
    for k in range(300):
        if k % 3 == 0:
            cls, fields = mav2.MAVLink_system_time_message, (rng.choice([0, 10**12]), rng.choice([0, k, 0xFFFFFFFF]))
        else:
            cls = mav2.MAVLink_set_position_target_global_int_message
            fields = (rng.choice([0, 1000 * k]), 2, 1, 6, rng.choice([3520, 3576]), rng.randrange(-10**9, 10**9),
                      rng.choice([0, rng.randrange(-10**9, 10**9)]), rng.uniform(-50, 900),
                      *(rng.choice([0.0, rng.uniform(-30, 30)]) for _ in range(3)), 0, 0, 0, 0, 0)
        send_fast(mav_a, cls, *fields)
        mav_b.send(cls(*fields))
    assert a.out == b.out
    assert (mav_a.seq, mav_a.total_packets_sent, mav_a.total_bytes_sent) == \
        (mav_b.seq, mav_b.total_packets_sent, mav_b.total_bytes_sent)
    assert any(len(f) < 12 + 12 for f in a.out[0::3])          # some payloads were cut short


def main() -> None:
    """``python -m tests.test_pump_fast``: CPU microseconds to read one lock-step instant
    (GLOBAL_POSITION_INT + ATTITUDE in one datagram) on four links, pymavlink's decode vs
    ``fast_ids``, side by side in one run (process time; no assertion: machines vary)."""
    import time
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    port = tx.getsockname()[1]
    vs = [Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1) for _ in range(4)]
    addrs = []
    for v in vs:
        v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        addrs.append(tx.recvfrom(1000)[1])
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def run(fast: bool, n: int = 3000) -> float:
        for v in vs:
            v.fast_ids = FAST_IDS if fast else frozenset()
        spent = 0.0
        for k in range(n):
            d = bytes(mav2.MAVLink_global_position_int_message(100 * k, 470000000 + k, 80000000, 500000, 300000,
                                                               3000, -400, 5, 900).pack(enc)
                      + mav2.MAVLink_attitude_message(100 * k, 0.1, 0.2, 1.3, 0.01, 0.02, 0.03).pack(enc))
            for a in addrs:
                tx.sendto(d, a)
            t0 = time.process_time()
            for v in vs:
                v.pump()
            spent += time.process_time() - t0
        return spent / n * 1e6
    for _ in range(2):
        print(f"one instant on 4 links: decode {run(False):.1f} us, fast_ids {run(True):.1f} us")


if __name__ == "__main__":
    main()


def test_send_fast_on_a_signed_link_signs():
    """A signed link takes pymavlink's path, with the link's own (MAVLink 2) dialect even when
    the class passed is another dialect's (``mavutil.mavlink`` may be MAVLink 1's): the frame is
    MAVLink 2 and signed, as ``mav.system_time_send`` would write it."""
    from pymavlink.dialects.v10 import ardupilotmega as v1

    from mission_planner.mavlink.vehicle import send_fast
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    for key in (None, bytes(range(32))):
        conn = connect_pymavlink(f"udpout://127.0.0.1:{tx.getsockname()[1]}", signing_key=key)
        send_fast(conn.mav, v1.MAVLink_system_time_message, 0, 1234)
        frame = tx.recvfrom(1000)[0]
        assert frame[0] == 0xFD and bool(frame[2] & 1) == (key is not None)
        conn.mav.system_time_send(0, 1234)
        assert len(tx.recvfrom(1000)[0]) == len(frame)
    tx.close()
