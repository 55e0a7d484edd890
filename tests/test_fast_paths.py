"""The follower's hot paths give exactly what the general ones do: Vehicle.pump's UDP path
(datagrams cut into frames, skipped ids not decoded) hands on what pymavlink's own
per-message path does, over a real UDP socket; a single vector's frame swap is the array one."""
import random
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from mission_planner.frames import enu_to_ned, ned_to_enu
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import Vehicle


def _frames(n: int, seed: int) -> list[bytes]:
    """A vehicle's telemetry mix (sysid 1 and a stranger, sysid 7), framed by pymav2."""
    rng = random.Random(seed)
    enc = {s: mav2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 7)}
    out = []
    for k in range(n):
        mav = enc[1 if rng.random() < 0.8 else 7]
        kind = rng.randrange(5)
        if kind == 0:
            m = mav2.MAVLink_heartbeat_message(1, 12, 129, rng.randrange(1 << 20), 4, 3)
        elif kind == 1:
            m = mav2.MAVLink_global_position_int_message(100 * k, rng.randrange(-10**9, 10**9),
                                                            rng.randrange(-10**9, 10**9), 500000, 1000, 3, -4, 5, 900)
        elif kind == 2:
            m = mav2.MAVLink_attitude_message(100 * k, rng.random(), rng.random(), rng.random(), 0.1, 0.2, 0.3)
        elif kind == 3:
            m = mav2.MAVLink_statustext_message(6, f"text {k}".encode(), 0, 0)
        else:
            m = mav2.MAVLink_sys_status_message(1, 1, 1, 250, 12600, 1500, 95, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        out.append(bytes(m.pack(mav)))
    return out


def _stream(frames: list[bytes], seed: int) -> list[bytes]:
    """Datagrams: mostly whole frames, some several per datagram, some frames split across two,
    some garbage and a corrupted CRC between them."""
    rng = random.Random(seed)
    blob = bytearray()
    for f in frames:
        r = rng.random()
        if r < 0.05:
            blob += b"\x00\x13garbage\xfd"          # a stray start byte, too
        elif r < 0.08:
            f = f[:-1] + bytes([f[-1] ^ 0xFF])       # bad CRC: dropped by both paths
        blob += f
    out, i = [], 0
    while i < len(blob):
        n = rng.choice([len(frames[0]), 40, 100, 300, 7, 1400])
        out.append(bytes(blob[i:i + n]))
        i += n
    # then whole frames, several to a datagram, as autopilots send them
    k = 0
    while k < len(frames):
        n = rng.randrange(1, 6)
        out.append(b"".join(frames[k:k + n]))
        k += n
    return out


def _seen(v: Vehicle) -> list:
    got = []
    v.on_message = lambda m: got.append((m.get_type(), m.get_srcSystem(), m.get_seq(),
                                         tuple(getattr(m, f) for f in m.get_fieldnames())))
    return got


@pytest.mark.parametrize("seed", [1, 2])
def test_udp_pump_hands_on_what_pymavlink_does(seed):
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    port = tx.getsockname()[1]
    fast = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1)
    slow = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1)
    slow._udp = False                          # pymavlink's recv_match, a message at a time
    assert fast._udp
    got_fast, got_slow = _seen(fast), _seen(slow)
    fed = []                                   # bytes that went through pymavlink's stream parser
    parse = fast.conn.mav.parse_buffer
    fast.conn.mav.parse_buffer = lambda b: (fed.append(len(b)), parse(b))[1]
    addrs = []
    for v in (fast, slow):
        v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)        # the sender learns where we are
        addrs.append(tx.recvfrom(1000)[1])
    datagrams = _stream(_frames(400, seed), seed)
    for chunk in range(0, len(datagrams), 50):          # several pumps, each with a backlog
        for d in datagrams[chunk:chunk + 50]:
            for a in addrs:
                tx.sendto(d, a)
        time.sleep(0.05)
        for v in (fast, slow):
            v.pump(0.05)
    tx.close()
    assert len(got_slow) > 500
    # the whole-frame half was cut by headers, not fed to the stream parser
    assert 0 < sum(fed) < 0.7 * sum(len(d) for d in datagrams)
    assert got_fast == got_slow
    assert fast.tm.time_boot_ms == slow.tm.time_boot_ms and np.array_equal(fast.tm.lla, slow.tm.lla)


def test_skipped_ids_are_not_handed_on():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    v = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{tx.getsockname()[1]}"), 1)
    v.skip_ids = frozenset((mav2.MAVLINK_MSG_ID_ATTITUDE,))
    got = _seen(v)
    v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
    addr = tx.recvfrom(1000)[1]
    tx.sendto(b"".join(_frames(60, 3)), addr)
    time.sleep(0.05)
    v.pump(0.05)
    tx.close()
    kinds = {k for k, *_ in got}
    assert "GLOBAL_POSITION_INT" in kinds and "HEARTBEAT" in kinds
    assert "ATTITUDE" not in kinds and v.tm.yaw == 0.0


def test_one_vector_frame_swap_is_the_array_swap():
    rows = np.random.default_rng(4).normal(size=(50, 3)) * 1e3
    rows[0] = (0.0, -0.0, 0.0)
    for f in (enu_to_ned, ned_to_enu):
        many = f(rows)
        for r, m in zip(rows, many):
            one = f(r)
            assert one.shape == (3,) and one.dtype == np.float64
            assert one.tobytes() == m.tobytes()           # bit for bit, signed zeros included
    assert enu_to_ned([1, 2, 3]).tolist() == [2.0, 1.0, -3.0]


def test_each_command_is_found_in_its_module():
    """``cli.main`` imports only the named command's module: the table must name the module
    that registers it, and every registered command must be in the table."""
    import argparse

    from mission_planner import cli

    full = cli.build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(cli.COMMAND_MODULES)
    for name, module in cli.COMMAND_MODULES.items():
        one = cli.build_parser([module])
        got = next(a for a in one._actions if isinstance(a, argparse._SubParsersAction))
        assert name in got.choices
        assert got.choices[name].format_help() == sub.choices[name].format_help()
