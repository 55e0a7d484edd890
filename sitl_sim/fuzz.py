"""Structured fuzzing of the SITL's receive path: ``sitl-sim fuzz --datagrams N --seed S``.

One lock-stepped vehicle (airborne, loitering) is fed seeded, structured datagrams over real UDP
through its real receive path (socket, ``Endpoint`` stream parser, pymavlink decode, the
vehicle's dispatch table), sim time stepping every few inputs so the timers and the physics run
on whatever state the inputs left. The inputs, one datagram each, from several peers:

* random bytes;
* valid frames truncated at a random byte, or with random bits flipped (the CRC then fails);
* valid-CRC MAVLink 2 frames with random field values and random (trimmed) lengths for every
  message type the vehicle handles, addressed to it most of the time, with the commands it
  knows, so the handlers themselves run on garbage numbers (NaN, inf, huge counts, bad enums);
* valid frames split across 2-4 datagrams on a peer that sends nothing else: every byte of
  them must come out of the stream parser as a whole frame again.

Reported: inputs per wall second, handler exceptions (``sitl_sim.faults``), crashes (an
exception out of the receive path or the physics), health checks (a client still gets
HEARTBEAT, PARAM_VALUE and a COMMAND_ACK), the process's RSS at the start, each health check and
the end, and how many frames of each handled type reached its handler. Exit 0 when all is
clean, 1 otherwise, 2 on bad arguments.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import resource
import socket
import struct
import sys
import time
from dataclasses import asdict, dataclass, field

from pymavlink.dialects.v20 import common as C
from pymavlink.generator.mavcrc import x25crc

from .faults import handler_errors
from .simulator import Simulator
from .vehicle import VehicleConfig

HOME = (47.397742, 8.545594, 488.0, 0.0)
_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")
#: commands the vehicle knows, drawn most of the time so their handlers see odd parameters
KNOWN_COMMANDS = (400, 176, 20, 21, 22, 192, 178, 300, 224, 511, 512, 410, 520, 43003, 246, 17, 252)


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


def _randbytes(rng, n: int) -> bytes:
    fast = getattr(rng, "randbytes", None)
    return fast(n) if fast is not None else bytes(rng.getrandbits(8) for _ in range(n))


def random_valid(cls, rng, seq: int, addressed: float = 0.85) -> bytes:
    """A valid-CRC frame of ``cls`` with random field values, addressed to system 1 (target 1
    or 0) with probability ``addressed``."""
    size = cls.unpacker.size
    payload = bytearray(_randbytes(rng, size))
    offs = _offsets(cls)
    if rng.random() < addressed:
        for name in ("target_system", "target_component"):
            if name in offs:
                payload[offs[name][0]] = rng.choice((0, 1))
        if "mission_type" in offs and rng.random() < 0.7:
            payload[offs["mission_type"][0]] = 0
        if "command" in offs and rng.random() < 0.6:
            struct.pack_into("<H", payload, offs["command"][0], rng.choice(KNOWN_COMMANDS))
    n = rng.randint(1, size) if rng.random() < 0.3 else size    # trimmed / short payloads
    return frame(cls, bytes(payload[:n]), seq)


def corrupt(buf: bytes, rng) -> bytes:
    """``buf`` truncated at a random byte, or with 1-4 random bits flipped."""
    b = bytearray(buf)
    if rng.random() < 0.5:
        return bytes(b[: rng.randrange(0, len(b))])
    for _ in range(rng.randint(1, 4)):
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return bytes(b)


def datagram(rng, classes: list, seq: int) -> tuple[bytes, list]:
    """1-5 pieces in one datagram: random bytes, truncated or bit-flipped frames, valid-CRC
    frames with random fields. Returns the bytes and, per piece, the message name of a valid
    frame (else None)."""
    pieces, kinds = [], []
    for _ in range(rng.choice((1, 1, 1, 2, 5))):
        r = rng.random()
        if r < 0.15:
            pieces.append(_randbytes(rng, rng.randint(1, 300)))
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


def split(buf: bytes, rng) -> list[bytes]:
    """``buf`` cut into 2-4 non-empty pieces (fewer when it is shorter)."""
    k = min(len(buf), rng.randint(2, 4))
    cuts = sorted(rng.sample(range(1, len(buf)), k - 1)) if k > 1 else []
    return [buf[a:b] for a, b in zip([0, *cuts], [*cuts, len(buf)])]


def rss_mb() -> float:
    """This process's resident set size now (Linux /proc; else the peak)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@dataclass
class FuzzReport:
    """What one fuzz run saw (``ok``: no handler error, no crash, every health check passed,
    every handled type reached its handler, every split frame reassembled)."""

    seed: int
    datagrams: int = 0
    frames_valid: int = 0            # valid-CRC frames sent (whole or split)
    pieces_garbage: int = 0          # random / truncated / flipped pieces
    split_frames: int = 0
    split_datagrams: int = 0
    split_bytes_skipped: int = 0     # bytes of split frames the parser did not return as frames
    wall_s: float = 0.0
    sim_s: float = 0.0
    inputs_per_s: float = 0.0
    handler_errors: int = 0
    first_handler_error: str = ""
    crashes: int = 0
    crash: str = ""
    health_checks: int = 0
    health_failures: int = 0
    rss_mb: list[float] = field(default_factory=list)      # start, each health check, end
    peak_rss_mb: float = 0.0
    handled: dict[str, int] = field(default_factory=dict)  # handler calls per message type
    rx_msgs: int = 0
    rx_bad: int = 0
    rx_foreign: int = 0

    @property
    def ok(self) -> bool:
        return (not self.handler_errors and not self.crashes and not self.health_failures
                and self.health_checks > 0 and min(self.handled.values(), default=0) > 0
                and self.split_bytes_skipped == 0)

    def summary(self) -> str:
        """A few human lines."""
        never = sorted(k for k, v in self.handled.items() if v == 0)
        return "\n".join([
            f"fuzz: {self.datagrams} datagrams (seed {self.seed}) in {self.wall_s:.1f} wall s, "
            f"{self.inputs_per_s:.0f} inputs/s, {self.sim_s:.0f} sim s",
            f"  {self.frames_valid} valid-CRC frames with random fields, {self.pieces_garbage} garbage "
            f"pieces; {self.split_frames} frames split over {self.split_datagrams} datagrams, "
            f"{self.split_bytes_skipped} of their bytes lost",
            f"  vehicle: {self.rx_msgs} messages accepted, {self.rx_bad} bad frames, {self.rx_foreign} "
            f"for others; handler calls min {min(self.handled.values(), default=0)} per type over "
            f"{len(self.handled)} types" + (f" (never: {', '.join(never)})" if never else ""),
            f"  handler errors {self.handler_errors}, crashes {self.crashes}, health checks "
            f"{self.health_checks - self.health_failures}/{self.health_checks} passed",
            f"  RSS start {self.rss_mb[0]:.1f} MB, end {self.rss_mb[-1]:.1f} MB, peak {self.peak_rss_mb:.1f} MB"
            if self.rss_mb else "  RSS -",
            *( [f"  first handler error: {self.first_handler_error}"] if self.first_handler_error else []),
            *( [f"  crash: {self.crash}"] if self.crash else []),
            f"  verdict: {'clean' if self.ok else 'FAILED'}",
        ])


class FuzzTarget:
    """A lock-stepped vehicle fed datagrams through its real receive path (see the module doc)."""

    STEP_EVERY = 20          # inputs between physics steps (timers see garbage state)
    PEERS = 3                # sockets sending the mixed inputs

    def __init__(self) -> None:
        self.sim = Simulator([VehicleConfig(home=HOME, airborne=(150.0, 0.0))], lockstep=True, base_port=0)
        self.vehicle = self.sim.vehicles[0]
        self.classes = handled_classes(self.vehicle)
        self.handled: dict[str, int] = {c.msgname: 0 for c in self.classes}
        self._count_handlers()
        self.addr = ("127.0.0.1", self.vehicle.port)
        self.socks = [self._sock() for _ in range(self.PEERS)]
        self.split_sock = self._sock()
        self.health_sock = self._sock()
        self.health_mav = C.MAVLink(None, srcSystem=254, srcComponent=190)
        self.health_mav.robust_parsing = True
        self.seq = 0
        self.inputs = 0

    @staticmethod
    def _sock() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def _count_handlers(self) -> None:
        """Wrap each dispatch-table entry with a counter: proof the fuzz reached every handler."""
        table = self.vehicle._handlers
        for name, h in list(table.items()):
            def counted(m, addr, _h=h, _name=name):
                self.handled[_name] += 1
                return _h(m, addr)
            table[name] = counted

    def _peer_stream(self, sock: socket.socket):
        peer = self.vehicle.endpoint.peers.get(sock.getsockname())
        return None if peer is None else peer.stream

    def feed(self, rng, report: FuzzReport) -> None:
        """One input (a datagram, or a split frame's datagrams); exceptions propagate (a crash)."""
        self.seq += 1
        if rng.random() < 0.05:
            f = random_valid(rng.choice(self.classes), rng, self.seq, addressed=1.0)
            parts = split(f, rng)
            for p in parts:
                self.split_sock.sendto(p, self.addr)
                self.sim.poll()
            report.split_frames += 1
            report.split_datagrams += len(parts)
            report.frames_valid += 1
        else:
            data, kinds = datagram(rng, self.classes, self.seq)
            self.socks[self.seq % self.PEERS].sendto(data, self.addr)
            self.sim.poll()
            valid = sum(k is not None for k in kinds)
            report.frames_valid += valid
            report.pieces_garbage += len(kinds) - valid
        self.inputs += 1
        if self.inputs % self.STEP_EVERY == 0:
            self.sim.step()

    def drain(self) -> None:
        """Throw away the telemetry the vehicle sent the fuzzing peers."""
        for s in (*self.socks, self.split_sock):
            while True:
                try:
                    s.recv(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    break

    def healthy(self, sim_timeout_s: float = 3.0) -> bool:
        """A client gets a HEARTBEAT, PARAM_VALUE index 0 and a COMMAND_ACK within sim time."""
        s, mav = self.health_sock, self.health_mav
        while True:          # what queued since the last check
            try:
                s.recv(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                break
        sysid = self.vehicle.sysid
        for m in (C.MAVLink_heartbeat_message(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
                  C.MAVLink_param_request_read_message(sysid, 1, b"", 0),
                  C.MAVLink_command_long_message(sysid, 1, C.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 C.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)):
            s.sendto(m.pack(mav), self.addr)
        seen = {"HEARTBEAT": False, "PARAM_VALUE": False, "COMMAND_ACK": False}
        end = self.sim.sim_time + sim_timeout_s
        while self.sim.sim_time < end and not all(seen.values()):
            self.sim.step()
            while True:
                try:
                    data = s.recv(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    break
                for m in mav.parse_buffer(data) or []:
                    if m.get_srcSystem() != sysid:
                        continue
                    t = m.get_type()
                    if t == "HEARTBEAT":
                        seen[t] = True
                    elif t == "PARAM_VALUE" and m.param_index == 0:
                        seen[t] = True
                    elif t == "COMMAND_ACK" and m.command == C.MAV_CMD_REQUEST_MESSAGE:
                        seen[t] = m.result == C.MAV_RESULT_ACCEPTED
        return all(seen.values())

    def close(self) -> None:
        for s in (*self.socks, self.split_sock, self.health_sock):
            s.close()
        self.sim.close()


def run_fuzz(datagrams: int, seed: int, health_every: int = 50_000, progress=None) -> FuzzReport:
    """Feed ``datagrams`` seeded inputs to a fresh vehicle; stops at the first crash."""
    rng = random.Random(seed)
    errors0 = len(handler_errors())
    report = FuzzReport(seed=seed, rss_mb=[rss_mb()])
    target = FuzzTarget()
    t0 = time.monotonic()
    try:
        for i in range(1, datagrams + 1):
            try:
                target.feed(rng, report)
            except Exception as exc:   # an exception out of the receive path: a crash
                report.crashes += 1
                report.crash = f"input {i}: {type(exc).__name__}: {exc}"
                break
            report.datagrams = i
            if i % 1000 == 0:
                target.drain()
            if i % health_every == 0 or i == datagrams:
                report.health_checks += 1
                report.health_failures += not target.healthy()
                report.rss_mb.append(rss_mb())
                if progress is not None:
                    el = time.monotonic() - t0
                    print(f"fuzz: {i}/{datagrams} ({i / el:.0f}/s), handler errors "
                          f"{len(handler_errors()) - errors0}, RSS {report.rss_mb[-1]:.1f} MB",
                          file=progress, flush=True)
        if report.split_frames:
            st = target._peer_stream(target.split_sock)
            # every split frame is valid: a byte the parser skipped, or still holds, was lost
            # (-1: the split peer was forgotten, which must not happen with this few peers)
            report.split_bytes_skipped = -1 if st is None else st.skipped + st.bad_frames + len(st.buf)
        ep = target.vehicle.endpoint
        report.rx_msgs, report.rx_bad, report.rx_foreign = ep.rx_msgs, ep.rx_bad, ep.rx_foreign
        report.sim_s = target.sim.sim_time
        report.handled = dict(target.handled)
    finally:
        report.wall_s = time.monotonic() - t0
        target.close()
    errs = handler_errors()[errors0:]
    report.handler_errors = len(errs)
    report.first_handler_error = str(errs[0]).splitlines()[0] if errs else ""
    report.inputs_per_s = report.datagrams / max(report.wall_s, 1e-9)
    if len(report.rss_mb) == 1:
        report.rss_mb.append(rss_mb())
    # ru_maxrss and /proc's current RSS count slightly differently: the peak is the larger
    report.peak_rss_mb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, *report.rss_mb)
    return report


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:   # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _count(text: str) -> int:
    try:
        v = int(float(text)) if "e" in text.lower() else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


def main(argv: list[str] | None = None) -> int:
    """``sitl-sim fuzz``: exit 0 clean, 1 on a handler error, crash or failed health check."""
    p = _Parser(prog="sitl-sim fuzz", description="Seeded structured fuzzing of the SITL's receive "
                "path (one lock-stepped vehicle over loopback UDP); prints inputs/s, handler errors, "
                "crashes, health checks and RSS.")
    p.add_argument("--datagrams", type=_count, default=100_000, help="inputs to send (default 100000; 1e6 works)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--health-every", type=_count, default=50_000, metavar="N",
                   help="check the vehicle still answers every N inputs (default 50000)")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")
    a = p.parse_args(argv)
    if a.json:
        folder = os.path.dirname(os.path.abspath(a.json))
        if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            p.error(f"--json {a.json}: folder {folder} does not exist or is not writable")
    r = run_fuzz(a.datagrams, a.seed, a.health_every, progress=sys.stderr)
    print(r.summary(), flush=True)
    if a.json:
        tmp = f"{a.json}.tmp"
        with open(tmp, "w") as f:
            json.dump({**asdict(r), "ok": r.ok}, f, indent=1)
        os.replace(tmp, a.json)
    return 0 if r.ok else 1
