"""The simulator's own packing and unpacking of its hot messages equals pymavlink's, on random
messages: ``Endpoint.encode`` of a builder tuple (precompiled struct, CRC extra, zero-truncation)
gives pymavlink's bytes, and ``lite_decode`` (the followers' setpoint and marker) gives the
field values of pymavlink's ``decode``. In-process, no sockets: well under a second."""
from __future__ import annotations

import math
import random
import struct

from pymavlink.dialects.v20 import common as C

from sitl_sim.endpoint import Endpoint, LiteMessage, cut_frames, lite_decode


def _rand_field(rng: random.Random, ftype: str):
    if ftype == "float":
        # float32 values (what the wire carries), zero often: zero-truncation must match
        return 0.0 if rng.random() < 0.3 else struct.unpack("<f", struct.pack("<f", rng.uniform(-1e6, 1e6)))[0]
    if ftype == "double":
        return 0.0 if rng.random() < 0.3 else rng.uniform(-1e9, 1e9)
    bits = int("".join(ch for ch in ftype if ch.isdigit()))
    if rng.random() < 0.3:
        return 0
    if ftype.startswith("u"):
        return rng.randrange(2 ** bits)
    return rng.randrange(-2 ** (bits - 1), 2 ** (bits - 1))


def _random_message(rng: random.Random, cls):
    return cls(*[_rand_field(rng, t) for t in cls.fieldtypes])


def test_encode_of_builder_tuples_equals_pymavlink_pack():
    """Every array-free message the vehicles stream, with random fields and sequence numbers."""
    rng = random.Random(3)
    ep = Endpoint(1, 1, "127.0.0.1", 0)
    try:
        classes = [C.MAVLink_global_position_int_message, C.MAVLink_attitude_message, C.MAVLink_heartbeat_message,
                   C.MAVLink_sys_status_message, C.MAVLink_system_time_message, C.MAVLink_gps_raw_int_message,
                   C.MAVLink_vfr_hud_message, C.MAVLink_mission_current_message,
                   C.MAVLink_extended_sys_state_message,
                   C.MAVLink_mission_item_reached_message]      # one field: the picker's other branch
        for _ in range(300):
            cls = rng.choice(classes)
            if any(cls.array_lengths):
                continue
            msg = _random_message(rng, cls)
            fields = tuple(getattr(msg, n) for n in cls.fieldnames)
            ref = C.MAVLink(None, srcSystem=1, srcComponent=1)
            ep.mav.seq = ref.seq = rng.randrange(256)
            want = bytes(msg.pack(ref))
            got = ep.encode((cls, *fields))
            assert got == want, cls.msgname
    finally:
        ep.close()


def test_lite_decode_equals_pymavlink_decode():
    """The setpoint and the marker: random fields, senders and sequence numbers, zero-truncated
    payloads; each datagram also goes through ``cut_frames`` as on the receive path."""
    rng = random.Random(5)
    n = 0
    for _ in range(400):
        cls = rng.choice([C.MAVLink_set_position_target_global_int_message, C.MAVLink_system_time_message])
        msg = _random_message(rng, cls)
        sender = C.MAVLink(None, srcSystem=rng.randrange(1, 256), srcComponent=rng.randrange(256))
        sender.seq = rng.randrange(256)
        frame = bytes(msg.pack(sender))
        ref = C.MAVLink(None).decode(bytearray(frame))
        (cut,) = cut_frames(frame)
        got = lite_decode(cut)
        assert isinstance(got, LiteMessage)
        assert got.get_type() == ref.get_type()
        assert (got.get_srcSystem(), got.get_srcComponent()) == (ref.get_srcSystem(), ref.get_srcComponent())
        for name in cls.fieldnames:
            a, b = getattr(got, name), getattr(ref, name)
            assert type(a) is type(b) and (a == b or (math.isnan(a) and math.isnan(b))), (name, a, b)
        n += len(frame) < 12 + cls.unpacker.size      # a truncated payload
    assert n > 50


def test_lite_decode_leaves_everything_else_to_pymavlink():
    mav = C.MAVLink(None, srcSystem=255, srcComponent=190)
    assert lite_decode(bytes(C.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav))) is None
    assert lite_decode(bytes(C.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))) is None
    v1 = C.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    assert lite_decode(bytes(C.MAVLink_system_time_message(0, 5).pack(v1, force_mavlink1=True))) is None
    mav.signing.secret_key = bytes(32)
    mav.signing.sign_outgoing = True
    assert lite_decode(bytes(C.MAVLink_system_time_message(0, 5).pack(mav))) is None
