"""MAVLink 2 signing: with a key, unsigned and forged frames are ignored, signed ones answered."""
from __future__ import annotations

import os
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_helpers import HOME
from sitl_sim import VehicleConfig

pytestmark = pytest.mark.sitl


class _V2Client:
    """A raw MAVLink 2 client (mavutil defaults to MAVLink 1, which cannot be signed)."""

    def __init__(self, port: int, sysid: int, key: bytes | None, verify_key: bytes) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.addr = ("127.0.0.1", port)
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
        if key is not None:
            self.tx.signing.secret_key = key
            self.tx.signing.sign_outgoing = True
            self.tx.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.rx.signing.secret_key = verify_key
        self.rx.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.tx), self.addr)
        self.tx.seq = (self.tx.seq + 1) & 0xFF

    def receive(self) -> list:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += [m for m in self.rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def test_signed_link_accepts_only_signed(make_sim):
    key = os.urandom(32)
    sim = make_sim([VehicleConfig(home=HOME, signing_key=key)], lockstep=True)
    port = sim.vehicles[0].port
    good = _V2Client(port, 255, key, key)
    forged = _V2Client(port, 254, os.urandom(32), key)
    plain = _V2Client(port, 253, None, key)
    cmd = mavlink.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
    for c in (good, forged, plain):
        c.send(cmd)
    sim.step(1.0)
    got = {c: c.receive() for c in (good, forged, plain)}
    good.rx_seen = got[good]
    acks = {c: [m for m in got[c] if m.get_type() == "COMMAND_ACK"] for c in (good, forged, plain)}
    assert len(acks[good]) == 1 and acks[good][0].result == mavlink.MAV_RESULT_UNSUPPORTED
    assert acks[good][0].get_signed()
    texts = [m.text for m in good.rx_seen if m.get_type() == "STATUSTEXT"]
    assert any("Signing: rejected" in t for t in texts), texts
    assert acks[forged] == [] and acks[plain] == []
    # a replayed (identical, already seen) signed frame is rejected too
    frame = cmd.pack(good.tx)
    good.sock.sendto(frame, good.addr)
    good.sock.sendto(frame, good.addr)
    sim.step(0.5)
    assert len([m for m in good.receive() if m.get_type() == "COMMAND_ACK"]) == 1
    assert sim.vehicles[0].endpoint.rejected_unsigned >= 3
    for c in (good, forged, plain):
        c.sock.close()
