"""MAVLink 2 signing from the clients' side: one key-file format for sitl-sim and our clients,
and a signed vehicle that obeys only signed clients (ours, through ``connect_pymavlink``)."""
from __future__ import annotations

import os

import pytest
from hypothesis import given, settings, strategies as st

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
