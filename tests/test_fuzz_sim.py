"""Hostile input to the SITL's parse and dispatch, then a health check.

Inputs (one datagram each, often several frames per datagram; ``datagram``):
* random bytes;
* valid frames truncated at a random byte, or with random bits flipped (CRC then wrong);
* valid-CRC MAVLink 2 frames with random field values (random payload bytes, random length:
  MAVLink 2 trims trailing zeros) for every message the vehicle handles (its dispatch table,
  ``Vehicle._handlers``), addressed to the vehicle (target 1/1 or 0) most of the time, so that
  the handlers themselves run on garbage numbers (NaN, inf, huge counts, bad enums).

Three drivers of the same generator:
* real time over UDP against the running simulator thread (time-bounded, seeded);
* lock-step, one datagram at a time through the real receive path (seeded, deterministic): it
  fails on the first handler exception, when some handled type never reached dispatch, or when
  the vehicle no longer answers HEARTBEAT / PARAM_REQUEST_READ afterwards;
* atheris (the optional ``fuzz`` extra), coverage-guided, drawing the same structured inputs
  from its byte stream (``python tests/test_fuzz_sim.py -runs=N``).

A handler exception also fails any test through ``tests/conftest.py``.
"""
from __future__ import annotations

import os
import random
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as C
from pymavlink.generator.mavcrc import x25crc

if __name__ == "__main__":      # the atheris run: coverage-instrument the SITL as it is imported
    import atheris
    with atheris.instrument_imports(include=["sitl_sim"]):
        import sitl_sim  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parent / "sitl"))
from sitl_helpers import HOME, Link, zigzag_mission  # noqa: E402

from sitl_sim import Simulator, VehicleConfig  # noqa: E402
from sitl_sim.faults import handler_errors  # noqa: E402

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


def _drained(vehicle, quiet_s: float = 0.3, limit_s: float = 30.0) -> bool:
    """True once the vehicle's receive counters stop moving (the flood's backlog is handled): a
    new client's first datagram queues behind it, so its answers wait for that."""
    ep = vehicle.endpoint
    last, end = -1, time.monotonic() + limit_s
    while time.monotonic() < end:
        n = ep.rx_msgs + ep.rx_bad + ep.rx_foreign
        if n == last:
            return True
        last = n
        time.sleep(quiet_s)
    return False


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
        counts = {"garbage (random, truncated, flipped)": 0, "valid CRC, random fields": 0}
        per_msg = {c.msgname: 0 for c in classes}
        seq = 0
        end = time.monotonic() + FUZZ_SECONDS
        while time.monotonic() < end:
            seq += 1
            data, kinds = datagram(rng, classes, seq)
            for k in kinds:
                counts["garbage (random, truncated, flipped)" if k is None else "valid CRC, random fields"] += 1
                if k is not None:
                    per_msg[k] += 1
            try:
                sock.sendto(data, addr)
            except OSError:
                pass
            if seq % 200 == 0:
                time.sleep(0.002)          # let the vehicle drain its socket now and then
        total = sum(counts.values())
        assert _drained(v), "the vehicle never caught up with its socket backlog"
        assert sim._thread is not None and sim._thread.is_alive(), "the simulator thread died"
        print(f"\nfuzz: {total} inputs in {FUZZ_SECONDS:g} s (seed {SEED}): {counts}; "
              f"rx_bad {v.endpoint.rx_bad}, rx_foreign {v.endpoint.rx_foreign}, handled "
              f"{v.endpoint.rx_msgs}")
        assert total > 1000 and min(per_msg.values()) > 0, per_msg
        assert v.endpoint.rx_msgs > 1000                     # garbage did not stop the parser
        assert handler_errors() == [], handler_errors()[0]
        assert not [t for _, t in v.statustexts if t.startswith("error handling")]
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


class ProviderRng:
    """The few ``random.Random`` methods the generators use, drawn from atheris'
    ``FuzzedDataProvider``: the coverage-guided fuzzer then steers the same structured inputs."""

    def __init__(self, fdp) -> None:
        self.fdp = fdp

    def random(self) -> float:
        return self.fdp.ConsumeProbability()

    def randint(self, a: int, b: int) -> int:
        return self.fdp.ConsumeIntInRange(a, b)

    def randrange(self, a: int, b: int | None = None) -> int:
        lo, hi = (0, a) if b is None else (a, b)
        return self.fdp.ConsumeIntInRange(lo, max(lo, hi - 1))

    def choice(self, seq):
        return seq[self.fdp.ConsumeIntInRange(0, len(seq) - 1)]

    def getrandbits(self, k: int) -> int:
        return self.fdp.ConsumeIntInRange(0, (1 << k) - 1)


class DispatchTarget:
    """A lock-stepped vehicle fed one datagram at a time through its real receive path
    (socket, ``Endpoint`` parse, ``Vehicle`` dispatch), sim time stepping now and then."""

    STEP_EVERY = 20                      # inputs between physics steps (timers see garbage state)

    def __init__(self) -> None:
        self.sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], lockstep=True, base_port=0)
        self.vehicle = self.sim.vehicles[0]
        self.classes = handled_classes(self.vehicle)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", self.vehicle.port)
        self.inputs = 0
        self.seq = 0
        self.accepted: dict[str, int] = {c.msgname: 0 for c in self.classes}

    def feed(self, rng) -> None:
        """One structured datagram from ``rng``: handler errors are raised here, not swallowed."""
        self.seq += 1
        data, kinds = datagram(rng, self.classes, self.seq)
        ep = self.vehicle.endpoint
        before = ep.rx_msgs
        self.sock.sendto(data, self.addr)
        self.sim.poll()
        if ep.rx_msgs > before and len(kinds) == 1 and kinds[0] is not None:
            self.accepted[kinds[0]] += 1         # a valid frame of this type reached dispatch
        self.inputs += 1
        if self.inputs % self.STEP_EVERY == 0:
            self.sim.step()
        errors = handler_errors()
        if errors:
            raise AssertionError(f"a handler raised on fuzz input {self.inputs} ({data.hex()}):\n{errors[0]}")

    def check_health(self) -> None:
        """A fresh client gets a HEARTBEAT and PARAM_VALUE; the vehicle kept its socket."""
        link = Link(self.sim)
        try:
            link.wait("HEARTBEAT", sim_timeout=3.0)
            link.mav.param_request_read_send(self.vehicle.sysid, 1, b"", 0)
            assert link.wait("PARAM_VALUE", lambda m: m.param_index == 0, sim_timeout=5.0)
        finally:
            link.close()

    def close(self) -> None:
        self.sock.close()
        self.sim.close()


def datagram(rng, classes: list, seq: int) -> tuple[bytes, list]:
    """1-5 pieces in one datagram: random bytes, truncated or bit-flipped frames, valid-CRC
    frames with random fields. Returns the bytes and, per piece, the message name of a valid
    frame (else None)."""
    pieces, kinds = [], []
    for _ in range(rng.choice((1, 1, 1, 2, 5))):
        r = rng.random()
        if r < 0.15:
            pieces.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
            kinds.append(None)
            continue
        cls = rng.choice(classes)
        f = random_valid(cls, rng, seq)
        if r < 0.35:
            pieces.append(corrupt(f, rng))
            kinds.append(None)
        else:
            pieces.append(f)
            kinds.append(cls.msgname)
    return b"".join(pieces), kinds


SEEDED_INPUTS = int(os.environ.get("FUZZ_INPUTS", "8000"))


@pytest.mark.sitl
def test_structured_fuzz_of_parse_and_dispatch():
    """Seeded structured fuzz through the real receive path; every handler stays quiet, every
    handled message type reaches dispatch, and the vehicle answers afterwards."""
    rng = random.Random(SEED)
    target = DispatchTarget()
    try:
        assert {"COMMAND_LONG", "MISSION_ITEM_INT", "PARAM_SET", "SET_POSITION_TARGET_GLOBAL_INT"} <= \
            set(target.accepted)
        for _ in range(SEEDED_INPUTS):
            target.feed(rng)
        assert min(target.accepted.values()) > 0, target.accepted     # the fuzz reached every handler
        assert handler_errors() == []
        target.check_health()
    finally:
        target.close()


@pytest.mark.sitl
def test_atheris_coverage_guided_fuzz(tmp_path):
    """With the ``fuzz`` extra installed: atheris drives the same structured inputs (its own
    process, as libFuzzer exits when done); a handler exception or a failed health check is a
    crash, a non-zero exit. libFuzzer writes any crash input into ``tmp_path``."""
    pytest.importorskip("atheris")
    runs, every = 20000, 2000
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), f"-runs={runs}", "-seed=1"],
                       capture_output=True, text=True, timeout=240, cwd=tmp_path,
                       env={**os.environ, "FUZZ_HEALTH_EVERY": str(every)})
    assert r.returncode == 0, r.stderr[-4000:]
    assert f"Done {runs} runs" in r.stderr, r.stderr[-2000:]
    assert r.stderr.count("fuzz: healthy after") >= runs // every - 1, r.stderr[-2000:]
    cov = re.search(r"DONE +cov: (\d+)", r.stderr)
    assert cov and int(cov.group(1)) > 100, r.stderr[-2000:]     # the SITL was instrumented


def fuzz_main() -> None:  # pragma: no cover - run by the test above, or by hand with libFuzzer flags
    """Coverage-guided fuzzing (atheris) of parse + dispatch: ``python tests/test_fuzz_sim.py
    [-runs=N] [-max_total_time=S]``; a handler exception or a failed health check is a crash."""
    import atheris
    target = DispatchTarget()
    every = int(os.environ.get("FUZZ_HEALTH_EVERY", "1000"))

    def one(data: bytes) -> None:
        target.feed(ProviderRng(atheris.FuzzedDataProvider(data)))
        if target.inputs % every == 0:
            target.check_health()
            print(f"fuzz: healthy after {target.inputs} inputs", file=sys.stderr, flush=True)

    atheris.Setup(sys.argv, one)
    atheris.Fuzz()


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


if __name__ == "__main__":  # pragma: no cover
    fuzz_main()
