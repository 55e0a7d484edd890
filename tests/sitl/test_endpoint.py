"""The telemetry fast path frames exactly what pymavlink would."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_helpers import HOME
from sitl_sim import VehicleConfig


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_fast_frames_are_byte_identical_to_pymavlink(make_sim, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME, airborne=(123.4, 57.0))], lockstep=True)
    sim.run_until(7.3)
    v = sim.vehicles[0]
    ep = v.endpoint
    ref = mavlink.MAVLink(None, srcSystem=v.sysid, srcComponent=1)
    fast = 0
    for mid, builder in v._builders.items():
        obj = builder()
        msg = obj[0](*obj[1:]) if isinstance(obj, tuple) else obj
        fast += isinstance(obj, tuple)
        ref.seq = ep.mav.seq
        expected = msg.pack(ref)
        got = ep.encode(obj)
        assert got == expected, msg.get_type()
        parsed = mavlink.MAVLink(None).parse_char(got)
        assert parsed is not None and parsed.get_msgId() == mid
    assert fast >= 8


# -- the UDP input is a stream ------------------------------------------------------------------------
import socket  # noqa: E402

from sitl_sim.endpoint import StreamParser  # noqa: E402


def _packed():
    """Frames as a client packs them: MAVLink 2 (short and long), MAVLink 1, signed MAVLink 2."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = [mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav),
           mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav),
           mavlink.MAVLink_mission_item_int_message(1, 1, 7, 6, 16, 0, 1, 0, 0, 0, 0, 473977420, 85455940,
                                                    120.0, 0).pack(mav)]
    v1 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    v1.mavlink20 = lambda: False
    out.append(mavlink.MAVLink_param_request_list_message(1, 1).pack(v1, force_mavlink1=True))
    signed = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    out.append(mavlink.MAVLink_command_long_message(1, 1, 511, 0, 33, 1e5, 0, 0, 0, 0, 0).pack(signed))
    assert out[3][0] == 0xFE and out[4][2] & 1
    return out


def test_stream_parser_reassembles_at_every_split():
    frames = _packed()
    data = b"".join(frames)
    for k in range(len(data) + 1):                      # two pieces, split at every byte offset
        p = StreamParser()
        assert p.feed(data[:k]) + p.feed(data[k:]) == frames, k
    for k in range(1, len(frames[0])):                  # three pieces around the first frame's end
        p = StreamParser()
        n0 = len(frames[0])
        assert p.feed(data[:k]) + p.feed(data[k:n0 + k]) + p.feed(data[n0 + k:]) == frames, k
    p = StreamParser()                                  # one byte at a time
    assert [f for b in data for f in p.feed(bytes([b]))] == frames and p.skipped == 0 and not p.buf


def test_stream_parser_skips_garbage_between_frames():
    frames = _packed()
    bad_crc = bytearray(frames[0])
    bad_crc[-1] ^= 0xFF
    junk = [b"hello\x00\xfe", b"\xfd\xff\x00\x00", bytes(bad_crc), frames[2][:-1], b"\xfe\xfd\xfd", b"\x55" * 300]
    data = b"".join(j + f for j, f in zip(junk, frames)) + b"\xfd\x10"
    for k in range(0, len(data) + 1, 7):
        p = StreamParser()
        assert p.feed(data[:k]) + p.feed(data[k:]) == frames, k
        assert p.skipped > 50 and p.bad_frames >= 3
    p = StreamParser()
    p.feed(b"\xfe\xff" + b"\x00" * 100000)             # a partial never grows the buffer without bound
    assert len(p.buf) <= p.max_buffer


@pytest.mark.sitl
def test_udp_frames_split_across_datagrams_are_executed(make_sim):
    """A real autopilot's UDP link is a byte stream: a command split over datagrams (at any byte),
    byte by byte, or several in one datagram after junk, is executed once and acknowledged."""
    sim = make_sim([VehicleConfig(home=HOME, airborne=(100.0, 0.0))], lockstep=True)
    v = sim.vehicles[0]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.settimeout(2.0)
    addr = ("127.0.0.1", v.port)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink.MAVLink(None)

    def acks(n: int = 1) -> list[int]:
        """The COMMAND_ACKs answering what was sent (wait for ``n``; n=0: a short look)."""
        sim.poll()                   # lock-step: the vehicle reads and answers here, synchronously
        got: list[int] = []
        # loopback delivers a datagram before ``sendto`` returns, so whatever ``poll`` answered is
        # waiting already: the short look needs no wait (non-blocking), the others a hang guard
        raw.settimeout(0.0 if n == 0 else 1.0)
        while len(got) < max(n, 1):
            try:
                data, _ = raw.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                break
            got += [m.command for m in rx.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
        return got

    def frame(cmd: int) -> bytes:    # unknown command ids: each gets its own COMMAND_ACK (UNSUPPORTED)
        return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)

    length = len(frame(31000))
    for k in range(1, length):
        f = frame(31000 + k)
        raw.sendto(f[:k], addr)
        assert acks(0) == [], k                          # half a frame is not a command
        raw.sendto(f[k:], addr)
        assert acks() == [31000 + k], k
    f = frame(31500)
    for b in f:
        raw.sendto(bytes([b]), addr)
    assert acks() == [31500]
    raw.sendto(b"\xfd\xff\x00junk" + frame(31601) + b"\x00\xfe" + frame(31602) + frame(31603)[:9], addr)
    raw.sendto(frame(31603)[9:], addr)
    assert acks(3) == [31601, 31602, 31603]
    raw.close()


def test_fast_decode_equals_pymavlink_decode():
    """The simulator's receive path decodes plain messages itself (``fast_decode``): the same
    message object as pymavlink's ``decode`` -- fields, header, buffers -- for MAVLink 2 frames
    (zero-truncated payloads included) and MAVLink 1; arrays, strings and signed frames are left
    to pymavlink."""
    import random

    from sitl_sim.endpoint import fast_decode
    rng = random.Random(7)
    C = mavlink
    msgs = [C.MAVLink_set_position_target_global_int_message(123456, 1, 1, 6, 0b110111111000, 473977420, 85455940,
                                                             512.25, 1.5, -2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            C.MAVLink_system_time_message(0, 4294967295), C.MAVLink_system_time_message(0, 0),
            C.MAVLink_command_long_message(1, 1, C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, -1, 0, 0, 0, 0, 0),
            C.MAVLink_command_int_message(1, 0, 6, C.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, float("nan"),
                                          473977420, -85455940, 700.0),
            C.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), C.MAVLink_mission_count_message(1, 1, 12, 0),
            C.MAVLink_timesync_message(0, -123456789012), C.MAVLink_mission_request_int_message(1, 1, 300, 0)]
    for _ in range(40):
        msgs.append(C.MAVLink_set_position_target_global_int_message(
            rng.randrange(2**32), 1, 1, 6, rng.randrange(2**16), rng.randrange(-2**31, 2**31),
            rng.randrange(-2**31, 2**31), rng.uniform(-1e3, 1e4), *(rng.uniform(-50, 50) for _ in range(8))))
    for proto in (2, 1):
        for m in msgs:
            sender = C.MAVLink(None, srcSystem=rng.randrange(1, 256), srcComponent=rng.randrange(256))
            sender.seq = rng.randrange(256)
            if proto == 1:
                if m.id > 255:
                    continue
                sender.WIRE_PROTOCOL_VERSION = "1.0"
            frame = bytes(m.pack(sender, force_mavlink1=proto == 1))
            ref = C.MAVLink(None).decode(bytearray(frame))
            got = fast_decode(frame)
            assert got is not None, m.get_type()
            assert type(got) is type(ref) and got.to_dict() == ref.to_dict() or \
                repr(got.to_dict()) == repr(ref.to_dict()), (got.to_dict(), ref.to_dict())
            assert vars(got._header) == vars(ref._header)
            assert (got._msgbuf, got._payload, got._crc, got._signed) == (ref._msgbuf, ref._payload, ref._crc,
                                                                           ref._signed)
            assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == \
                (ref.get_srcSystem(), ref.get_srcComponent(), ref.get_seq())
    # what it leaves to pymavlink
    mav = C.MAVLink(None, srcSystem=255, srcComponent=190)
    assert fast_decode(bytes(C.MAVLink_param_set_message(1, 1, b"FW_AIRSPD_TRIM", 60.0, 9).pack(mav))) is None
    assert fast_decode(bytes(C.MAVLink_statustext_message(6, b"hello", 0, 0).pack(mav))) is None
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    assert fast_decode(bytes(C.MAVLink_system_time_message(0, 5).pack(mav))) is None


def test_whole_frame_cut_equals_the_stream_parser():
    """``cut_frames`` (the receive path's shortcut for a datagram of whole frames) gives the
    parser's frames exactly, or declines (None) and leaves the datagram to the parser: fuzzed
    datagrams (garbage, cut and bit-flipped frames, valid frames of every handled type), the
    packed frames above (MAVLink 1, signed) and clean multi-frame datagrams."""
    import random

    from sitl_sim import fuzz
    from sitl_sim.endpoint import cut_frames
    rng = random.Random(11)
    classes = list(mavlink.mavlink_map.values())
    cases = [b"".join(_packed()[:3]), _packed()[3], _packed()[4], b"", b"\xfd", b"\xfe\x00"]
    for seq in range(800):
        cases.append(fuzz.datagram(rng, classes, seq & 0xFF)[0])
        cases.append(b"".join(fuzz.random_valid(rng.choice(classes), rng, seq & 0xFF)
                              for _ in range(rng.randint(1, 4))))
    cut = 0
    for data in cases:
        got = cut_frames(data)
        want = StreamParser().feed(data)
        if got is not None:
            cut += 1
            assert got == want, data.hex()
            assert b"".join(got) == data
    assert cut > 800             # every clean datagram took the shortcut
