"""MAVLink 2 signing keys on the client side.

Receiving: pymavlink 2.4.50's ``MAVLink.check_signature`` records a stream's timestamp *before*
it checks the signature, so one forged frame with a far-future timestamp and the victim's
(link id, system, component) makes every genuine frame after it "old" -- a one-packet denial of
service (tests/test_signing_clients.py shows it). ``enable_signing`` installs
``check_signature_first`` on the connection: signature first, then the replay rule.

The key file format is the one ``sitl-sim --signing-key FILE`` reads (``sitl_sim.cli``): exactly
32 raw bytes, or 64 hex digits (surrounding whitespace allowed). ``sitl_sim`` must not import
``mission_planner`` and the reverse would tie the client to the simulator, so each side has its
own reader; ``tests/test_signing_clients.py`` checks that both accept and refuse the same files.
"""
from __future__ import annotations

import hashlib
import struct
import types
from pathlib import Path

from ..errors import InputError

__all__ = ["KEY_BYTES", "read_signing_key", "enable_signing", "check_signature_first"]

KEY_BYTES = 32
_FIELD = "--signing-key"


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret in ``path``; ``InputError`` (exit 2) naming the file otherwise."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise InputError(f"cannot read the key: {e.strerror or e}", file=str(path),
                         field=_FIELD) from None
    if len(raw) == KEY_BYTES:
        return raw
    try:
        key = bytes.fromhex(raw.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise InputError(f"expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits "
                         f"({len(raw)} bytes read)", file=str(path), field=_FIELD)
    return key


_TS = struct.Struct("<IH")
_NEW_STREAM_SLACK = 6000 * 1000       # 60 s in 10 us units: pymavlink's bound for a new stream


def check_signature_first(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's signature check with the order fixed: a frame whose signature is wrong
    changes nothing; a genuine one must be newer than its stream's last (or, for a new stream,
    at most 60 s older than our clock)."""
    sg = mav.signing
    h = hashlib.new("sha256")
    h.update(sg.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    lo, hi = _TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = lo + (hi << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = sg.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False                       # replayed or reordered behind a newer frame
    elif timestamp + _NEW_STREAM_SLACK < sg.timestamp:
        return False                           # a recording of an old session
    sg.stream_timestamps[stream] = timestamp
    sg.timestamp = max(sg.timestamp, timestamp)
    return True


def enable_signing(conn, key: bytes) -> None:
    """Sign everything ``conn`` (a pymavlink mavfile) sends; accept only validly signed frames."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink 2 signing key is {KEY_BYTES} bytes, got {len(key)}")
    # allow_unsigned_callback None: unsigned frames are refused (BAD_DATA), not merely counted
    conn.setup_signing(bytes(key), sign_outgoing=True)
    conn.mav.check_signature = types.MethodType(check_signature_first, conn.mav)
