"""Hostile input to the SITL: a seeded, time-bounded fuzz over UDP, then a health check.

Inputs (one datagram each, sometimes several frames per datagram):
* random bytes;
* valid frames truncated at a random byte, or with random bits flipped (CRC then wrong);
* valid-CRC MAVLink 2 frames with random field values (random payload bytes, random length:
  MAVLink 2 trims trailing zeros) for every message the vehicle handles (its dispatch table,
  ``Vehicle._handlers``), addressed to the vehicle (target 1/1 or 0) most of the time, so that
  the handlers themselves run on garbage numbers (NaN, inf, huge counts, bad enums).

Afterwards the simulator thread is alive, HEARTBEAT keeps its 1 Hz (sim), and a fresh client
gets normal answers: PARAM_VALUE, a mission download, COMMAND_ACK. The number of inputs and the
handler exceptions the vehicle caught (it reports them as STATUSTEXT) are printed.
"""
from __future__ import annotations

import os
import random
import re
import socket
import struct
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as C
from pymavlink.generator.mavcrc import x25crc

sys.path.insert(0, str(Path(__file__).resolve().parent / "sitl"))
from sitl_helpers import HOME, Link, zigzag_mission  # noqa: E402

from sitl_sim import Simulator, VehicleConfig  # noqa: E402

FUZZ_SECONDS = float(os.environ.get("FUZZ_SECONDS", "6"))
SEED = int(os.environ.get("FUZZ_SEED", "20240611"))
_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")


def handled_classes(vehicle) -> list:
    """The pymavlink classes of every message type in the vehicle's dispatch table."""
    by_name = {cls.msgname: cls for cls in C.mavlink_map.values()}
    return [by_name[name] for name in sorted(vehicle._handlers)]


def _offsets(cls) -> dict[str, tuple[int, int]]:
    """field -> (wire offset, size) from the class's struct format (arrays are one token)."""
    tokens = _TOKEN.findall(cls.unpacker.format.lstrip("<"))
    out, off = {}, 0
    for name, (count, ch) in zip(cls.ordered_fieldnames, tokens):
        size = struct.calcsize(f"<{count}{ch}")
        out[name] = (off, size)
        off += size
    return out


def frame(cls, payload: bytes, seq: int, sysid: int = 255, compid: int = 190) -> bytes:
    """A MAVLink 2 frame with a valid CRC around ``payload`` (no zero trimming here)."""
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid,
                      cls.id & 0xFFFF, cls.id >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def random_valid(cls, rng: random.Random, seq: int) -> bytes:
    """A valid-CRC frame of ``cls`` with random field values, usually addressed to system 1."""
    size = cls.unpacker.size
    payload = bytearray(rng.getrandbits(8) for _ in range(size))
    offs = _offsets(cls)
    if rng.random() < 0.85:
        for name, value in (("target_system", rng.choice((0, 1))), ("target_component", rng.choice((0, 1)))):
            if name in offs:
                payload[offs[name][0]] = value
        if "mission_type" in offs and rng.random() < 0.7:
            payload[offs["mission_type"][0]] = 0
        if "command" in offs and rng.random() < 0.6:     # commands the vehicle knows, odd params
            cmd = rng.choice((400, 176, 20, 21, 22, 192, 178, 300, 224, 511, 512, 410, 520, 43003,
                              246, 17, 252))
            struct.pack_into("<H", payload, offs["command"][0], cmd)
    n = rng.randint(1, size) if rng.random() < 0.3 else size    # trimmed / short payloads
    return frame(cls, bytes(payload[:n]), seq)


def corrupt(buf: bytes, rng: random.Random) -> bytes:
    b = bytearray(buf)
    if rng.random() < 0.5:
        return bytes(b[: rng.randrange(0, len(b))])              # truncated
    for _ in range(rng.randint(1, 4)):
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)      # bit flips
    return bytes(b)


@pytest.mark.sitl
@pytest.mark.slow
def test_fuzz_then_the_vehicle_still_answers():
    rng = random.Random(SEED)
    sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], speedup=20.0, base_port=0)
    sim.start()
    link = None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        v = sim.vehicles[0]
        classes = handled_classes(v)
        assert {"COMMAND_LONG", "MISSION_ITEM_INT", "SET_POSITION_TARGET_GLOBAL_INT", "PARAM_SET"} <= \
            {c.msgname for c in classes}
        addr = ("127.0.0.1", v.port)
        counts = {"random bytes": 0, "truncated/corrupted": 0, "valid CRC, random fields": 0}
        per_msg = {c.msgname: 0 for c in classes}
        seq = 0
        end = time.monotonic() + FUZZ_SECONDS
        while time.monotonic() < end:
            frames = []
            for _ in range(rng.choice((1, 1, 1, 2, 5))):
                r = rng.random()
                seq += 1
                if r < 0.15:
                    frames.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
                    counts["random bytes"] += 1
                else:
                    cls = rng.choice(classes)
                    f = random_valid(cls, rng, seq)
                    if r < 0.35:
                        f = corrupt(f, rng)
                        counts["truncated/corrupted"] += 1
                    else:
                        counts["valid CRC, random fields"] += 1
                        per_msg[cls.msgname] += 1
                    frames.append(f)
            try:
                sock.sendto(b"".join(frames), addr)
            except OSError:
                pass
            if seq % 200 == 0:
                time.sleep(0.002)          # let the vehicle drain its socket now and then
        total = sum(counts.values())
        time.sleep(0.2)
        assert sim._thread is not None and sim._thread.is_alive(), "the simulator thread died"
        errors = [t for _, t in v.statustexts if t.startswith("error handling")]
        print(f"\nfuzz: {total} inputs in {FUZZ_SECONDS:g} s (seed {SEED}): {counts}; "
              f"rx_bad {v.endpoint.rx_bad}, rx_foreign {v.endpoint.rx_foreign}, handled "
              f"{v.endpoint.rx_msgs}; handler exceptions caught: {len(errors)} {sorted(set(errors))[:5]}")
        assert total > 1000 and min(per_msg.values()) > 0, per_msg
        # a fresh client: heartbeat at rate, params, mission upload + download, command ack
        link = Link(sim)
        link.wait("HEARTBEAT")
        t0 = sim.sim_time
        hbs = [m for m in link.run_for(10.0) if m.get_type() == "HEARTBEAT"]
        rate = len(hbs) / (sim.sim_time - t0)
        assert rate >= 0.8, (rate, v._interval.get(0), sim.speedup)   # never slowed (faster is allowed)
        assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0) == C.MAV_RESULT_ACCEPTED  # default
        link.drain()
        t0 = sim.sim_time
        rate = sum(m.get_type() == "HEARTBEAT" for m in link.run_for(10.0)) / (sim.sim_time - t0)
        assert 0.8 <= rate <= 1.2, rate
        link.mav.param_request_read_send(1, 1, b"", 0)
        assert link.wait("PARAM_VALUE", sim_timeout=5.0).param_index == 0
        items, _ = zigzag_mission("px4", n_waypoints=5)
        link.mav.mission_clear_all_send(1, 1, 0)
        link.wait("MISSION_ACK", sim_timeout=5.0)
        assert link.upload(items).type == C.MAV_MISSION_ACCEPTED
        assert [(m.seq, m.x, m.y) for m in link.download()] == [(i.seq, i.x, i.y) for i in items]
        assert link.command(31999) == C.MAV_RESULT_UNSUPPORTED
        assert link.command(C.MAV_CMD_REQUEST_MESSAGE, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
            C.MAV_RESULT_ACCEPTED
        assert sim._thread.is_alive()
    finally:
        sock.close()
        if link is not None:
            link.close()
        sim.close()


def test_atheris_harness_when_installed():
    """Optional coverage-guided harness over the vehicle's parse + dispatch (``Vehicle.on_readable``
    fed through a socket pair would be slow; this feeds ``Endpoint._parse`` and the handlers)."""
    atheris = pytest.importorskip("atheris")
    sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], lockstep=True, base_port=0)
    try:
        v = sim.vehicles[0]
        from sitl_sim.endpoint import _Peer
        peer = _Peer(v.endpoint._new_parser())
        runs = [0]

        def one(data: bytes) -> None:
            runs[0] += 1
            for m in v.endpoint._parse(peer, data):
                h = v._handlers.get(m.get_type())
                if h is not None:
                    h(m, ("127.0.0.1", 9))

        for _ in range(2000):        # a bounded smoke run of the same entry point
            one(os.urandom(random.randint(1, 280)))
        assert runs[0] == 2000 and atheris is not None
    finally:
        sim.close()


def fuzz_main() -> None:  # pragma: no cover - run by hand: python tests/test_fuzz_sim.py
    """Coverage-guided fuzzing with atheris (pip install atheris) of parse + dispatch."""
    import atheris
    with atheris.instrument_imports():
        from sitl_sim.endpoint import _Peer
    sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], lockstep=True, base_port=0)
    v = sim.vehicles[0]
    peer = _Peer(v.endpoint._new_parser())

    def one(data: bytes) -> None:
        for m in v.endpoint._parse(peer, data):
            h = v._handlers.get(m.get_type())
            if h is not None:
                h(m, ("127.0.0.1", 9))

    atheris.Setup(sys.argv, one)
    atheris.Fuzz()


if __name__ == "__main__":  # pragma: no cover
    fuzz_main()


@pytest.mark.sitl
def test_heartbeat_cannot_be_silenced_by_message_interval():
    """Found by the fuzz: one SET_MESSAGE_INTERVAL(HEARTBEAT, huge) from any peer silenced the
    vehicle for every ground station. Faster is fine; slower than 1 Hz or off is DENIED."""
    sim = Simulator([VehicleConfig(home=HOME)], lockstep=True, base_port=0)
    link = Link(sim)
    try:
        for us in (-1, 5e6, 1e14):
            assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, us) == C.MAV_RESULT_DENIED
        assert link.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 5e5) == C.MAV_RESULT_ACCEPTED
        hbs = [m for m in link.run_for(10.0) if m.get_type() == "HEARTBEAT"]
        assert 19 <= len(hbs) <= 22
    finally:
        link.close()
        sim.close()
