"""The follower's hot paths give exactly what the general ones do: Vehicle.pump's UDP path
(datagrams cut into frames, skipped ids not decoded) hands on what pymavlink's own
per-message path does, over a real UDP socket; a single vector's frame swap is the array one."""
import math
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
    that registers it, and every command a module registers must be in the table (read from
    the modules' sources: importing them all is the cost the table avoids)."""
    import importlib.util
    import re

    from mission_planner import cli

    registered = {}
    for module in cli.COMMANDS:
        src = open(importlib.util.find_spec(module).origin).read()
        for name in re.findall(r'\bsub\.add_parser\(\s*"([^"]+)"', src):
            registered[name] = module
    assert registered == cli.COMMAND_MODULES
    args = cli.build_parser([cli.COMMAND_MODULES["scenario"]]).parse_args(["scenario", "list"])
    assert args.command == "scenario"


# --------------------------------------------------------------------------- plain-float guidance
from fractions import Fraction  # noqa: E402

from mission_planner import floats  # noqa: E402
from mission_planner.autopilots import px4 as px4mod  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402


def test_float_helpers_give_numpys_bits():
    rng = np.random.default_rng(7)
    for _ in range(1000):
        a = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 4, size=3)
        b = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 4, size=3)
        x, y = a.tolist(), b.tolist()
        assert floats.dot2(x[0], x[1], y[0], y[1]) == float(a[:2] @ b[:2])
        assert floats.dot3(*x, *y) == float(a.dot(b))
        assert floats.norm3(*x) == float(np.linalg.norm(a))
        assert floats.fma(x[0], y[0], x[1]) == float(Fraction(x[0]) * Fraction(y[0]) + Fraction(x[1]))
    assert floats.fma(0.0, 5.0, -0.0) == 0.0 and floats.fma(math.inf, 1.0, 1.0) == math.inf
    # zeros and signed zeros in the chain (a rotation's structural zeros: BLAS starts from +0),
    # and an infinite operand
    for x, y in (([0.0, -0.0, 3.0], [5.0, 0.0, -0.0]), ([-0.0, -0.0, -0.0], [1.0, 1.0, 1.0]),
                 ([-0.0, 0.0, -0.0], [1.0, -1.0, 1.0]), ([math.inf, 1.0, 1.0], [1.0, 1.0, 1.0])):
        with np.errstate(all="ignore"):
            want = float(np.array(x).dot(np.array(y)))
        got = floats.dot3(*x, *y)
        assert got == want or (math.isnan(got) and math.isnan(want)), (x, y, got, want)
        assert math.copysign(1.0, got) == math.copysign(1.0, want) or math.isnan(want)


def test_slot_product_in_floats_gives_blas_bits():
    """``floats.rotate3`` and ``apf.ideal_position_one`` against numpy's ``(1, 3) @ (3, 3).T``
    (``apf.ideal_positions``): random leaders, slots and rotations of both kinds, pitch 0 too."""
    from mission_planner import apf
    rng = np.random.default_rng(8)
    assert floats.ROTATE_FORM != "numpy"          # this machine's order is one of ours
    for k in range(1500):
        lp = rng.normal(size=3) * 10.0 ** rng.uniform(0, 4)
        off = rng.normal(size=(1, 3)) * 10.0 ** rng.uniform(0, 3)
        az, pitch = float(rng.uniform(-7, 7)), (float(rng.uniform(-0.5, 0.5)) if k % 3 else 0.0)
        rot = ("geometric", "paper")[k % 2]
        want = apf.ideal_positions(lp, az, pitch, off, rot)[0].tolist()
        assert list(apf.ideal_position_one(lp.tolist(), az, pitch, off[0].tolist(), rot)) == want


class _OldSpeed(px4mod.AlongTrackSpeed):
    """The along-track loop as it was, in numpy (the reference)."""

    def _command(self, dt, p, v, slot, lo, hi):
        if slot is None:
            return None
        slot_p, slot_v = np.asarray(slot[0], float), np.asarray(slot[1], float)
        v_slot = float(np.hypot(slot_v[0], slot_v[1]))
        err = (slot_p - np.asarray(p, float))[:2]
        if v_slot < 1.0 or float(np.hypot(*err)) > px4mod.SPEED_LOOP_RANGE_M:
            return None
        u = slot_v[:2] / v_slot
        along = float(err @ u)
        flown = float(np.asarray(v, float)[:2] @ u)
        damping = self.kd * (v_slot - flown)
        raw = v_slot + self.kp * along + damping + self.integral
        topped = along > 0 and self._last_cmd is not None and flown < self._last_cmd - px4mod.SPEED_TRACK_TOL_MPS
        if not ((raw >= hi and along > 0) or (raw <= lo and along < 0) or topped):
            bound = max(1.0, px4mod.SPEED_I_MAX_FRAC * v_slot)
            self.integral = float(np.clip(self.integral + self.ki * along * dt, -bound, bound))
        return float(min(max(v_slot + self.kp * along + damping + self.integral, lo), hi))


class _OldGuidance(px4mod.PX4Guidance):
    """PX4Guidance's speed command, weave and setpoint as they were, in numpy (the reference)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._speed = _OldSpeed()

    set_slot = px4mod.Guidance.set_slot          # the slot as arrays, as the reference read it

    def speed_command(self, now, p, vel):
        fallback = self.clamp_speed(float(np.linalg.norm(vel)))
        lo, hi = self.speed_limits
        return self._speed.update(now, p, self.vehicle.velocity_enu(), self.slot, fallback, lo, hi)

    def stretched(self, now, p, vel, speed):
        if self.slot is None or self.speed_limits is None:
            return vel
        slot_p, slot_v = self.slot
        v_slot = float(np.hypot(slot_v[0], slot_v[1]))
        if v_slot < 1.0:
            return vel
        along = float((slot_p - p)[:2] @ (slot_v[:2] / v_slot))
        own_v = self.vehicle.velocity_enu()
        a = self._stretch.angle(now, along, speed <= self.speed_limits[0] + 1e-6, v_slot,
                                float(np.hypot(own_v[0], own_v[1])))
        if a == 0.0:
            return vel
        c, s_ = math.cos(a), math.sin(a)
        out = np.array(vel, float)
        out[0], out[1] = c * vel[0] - s_ * vel[1], s_ * vel[0] + c * vel[1]
        return out

    def send(self, now, p, vel):
        speed = self.speed_command(now, p, vel)
        vel = self.stretched(now, p, vel, speed)
        ahead = p + vel / self.rate_hz
        ahead[2] = p[2] + vel[2] * px4mod.ALT_LEAD_S
        self.vehicle.send_position_target(self.frame.to_geodetic(ahead), enu_to_ned(vel))
        self.vehicle.set_param(px4mod.TRIM_PARAM, speed, confirm=False)


class _Recorder:
    """What PX4Guidance asks of a vehicle, recorded (its velocity set by the test)."""

    def __init__(self) -> None:
        from mission_planner.mavlink.vehicle import Telemetry
        self.tm = Telemetry()
        self.out: list = []

    def velocity_enu(self):
        return ned_to_enu(self.tm.vel_ned)

    def send_position_target(self, lla, vel_ned) -> None:
        self.out.append(("target", *[float(x) for x in lla], *[float(x) for x in vel_ned]))

    def set_param(self, name, value, confirm=True) -> None:
        self.out.append(("param", name, value))

    def in_mode(self, name) -> bool:
        return True


def test_px4_guidance_in_floats_gives_the_numpy_numbers():
    """Random walks of a follower around a moving slot (inside and outside the speed loop's
    range, ahead of the slot at the minimum speed so that the weave runs): every setpoint and
    trim bit for bit the numpy reference's, and the loop's integral too."""
    frame = LocalFrame(GeoPoint(-35.36, 149.16, 600.0))
    rng = np.random.default_rng(11)
    weaves = 0
    for run in range(4):
        a, b = _Recorder(), _Recorder()
        new = px4mod.PX4Guidance(px4mod.PX4(), a, frame, 10.0, lambda: True)
        old = _OldGuidance(px4mod.PX4(), b, frame, 10.0, lambda: True)
        for g in (new, old):
            g.speed_limits, g.cruise = (45.0, 80.0), 60.0
            g._stretch.hold_s = 0.0
        slot = rng.normal(size=3) * 1000.0
        p = slot + rng.normal(size=3) * (30.0 if run % 2 else 300.0)
        heading = rng.uniform(-math.pi, math.pi)
        for k in range(160):
            t = 0.1 * k
            sv = np.array([55.0 * math.cos(heading), 55.0 * math.sin(heading), rng.normal()])
            slot = slot + sv * 0.1
            vel = sv + rng.normal(size=3) * 5.0
            own_v = vel + rng.normal(size=3)
            if run % 3 == 0 and k > 100:
                # ahead of the slot and faster than it: the trim at the minimum, the weave on
                p = slot + sv / 55.0 * 100.0 + rng.normal(size=3)
                own_v = sv * 1.3
            for rec in (a, b):
                rec.tm.vel_ned = enu_to_ned(own_v)
            for g in (new, old):
                g.set_slot(slot, sv)
            new.send(t, p.copy(), vel.copy())
            old.send(t, p.copy(), vel.copy())
            assert new._speed.integral == old._speed.integral
            p = p + own_v * 0.1
            heading += rng.normal() * 0.02
        got = [o for o in a.out if o[0] == "target"]
        want = [o for o in b.out if o[0] == "target"]
        assert got == want and len(got) == 160
        trims = [o[2] for o in a.out if o[0] == "param"]
        assert trims and set(trims) <= {o[2] for o in b.out if o[0] == "param"}
        weaves += new._stretch._flip_at is not None
    assert weaves >= 2                                  # the weave's branch ran


def test_stop_many_tells_every_child_before_waiting(tmp_path):
    """The demo stops its followers together: each child here exits (code 0) only once every
    child has been sent SIGTERM -- with one stop after the other the first would wait for the
    others until the SIGKILL after the grace."""
    import sys

    from mission_planner.procs import Children

    told = tmp_path / "told"
    stub = ("import os, signal, sys, time\n"
            "def on_term(*_):\n"
            f"    open({str(told)!r}, 'a').write(sys.argv[1] + '\\n')\n"
            "    t0 = time.monotonic()\n"
            f"    while len(open({str(told)!r}).read().split()) < 3 and time.monotonic() - t0 < 30:\n"
            "        time.sleep(0.01)\n"
            "    sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, on_term)\n"
            "print('up', flush=True)\n"
            "while True:\n"
            "    time.sleep(1)\n")
    with Children(grace_s=30.0) as kids:
        children = [kids.start(f"c{i}", [sys.executable, "-c", stub, f"c{i}"]) for i in range(3)]
        for c in children:
            c.wait_for_line("up", timeout_s=30.0)
        assert kids.stop_many(children) == [0, 0, 0]
    assert sorted(told.read_text().split()) == ["c0", "c1", "c2"]


def test_on_position_sees_every_position_on_either_path():
    """The observer records its tracks by ``Vehicle.on_position``: the fast unpack and
    pymavlink's decode must call it with the same samples, in the same order."""
    from mission_planner.mavlink.vehicle import FAST_IDS

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    port = tx.getsockname()[1]
    seen = {}
    vs = []
    for fast in (True, False):
        v = Vehicle(connect_pymavlink(f"udpout://127.0.0.1:{port}"), 1)
        v.fast_ids = FAST_IDS if fast else frozenset()
        got = seen.setdefault(fast, [])
        v.on_position = lambda ms, lla, vel, got=got: got.append((ms, lla.tolist(), vel.tolist()))
        v.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        vs.append((v, tx.recvfrom(1000)[1]))
    for d in _stream(_frames(300, 5), 5):
        for _, addr in vs:
            tx.sendto(d, addr)
    time.sleep(0.05)
    for v, _ in vs:
        v.pump(0.05)
    tx.close()
    assert len(seen[True]) > 30 and seen[True] == seen[False]


def test_log_row_is_csv_writers_text(tmp_path):
    """``Follower._write_log`` writes the text ``csv.writer`` wrote for the same row (the old
    path, kept here as the reference): random rows with signed zeros, NaN and infinities."""
    import csv

    from mission_planner.apf import OneCommand
    from mission_planner.floats import dot3
    from mission_planner.follower import Follower, _rounded

    rng = random.Random(5)

    def num():
        return rng.choice([0.0, -0.0, math.inf, -math.inf, math.nan, rng.uniform(-1e5, 1e5),
                           rng.uniform(-1e-3, 1e-3), rng.gauss(0.0, 50.0)])

    def v3():
        return (num(), num(), num())

    class _F:
        state = "following"

    f = _F()
    path, ref_path = tmp_path / "new.csv", tmp_path / "old.csv"
    f._log_file = open(path, "w", newline="")
    f._log = csv.writer(f._log_file)
    ref_file = open(ref_path, "w", newline="")
    ref = csv.writer(ref_file)
    for k in range(400):
        cmd = OneCommand(v3(), v3(), v3(), num(), v3(), v3(), v3(), v3(), num(), False, num(), [], [],
                         False, False, num())
        p, lp, v, lv = v3(), v3(), v3(), v3()
        others = [v3() for _ in range(k % 3)]
        now, az = rng.uniform(0.0, 900.0), rng.uniform(-4.0, 4.0)
        f.state = rng.choice(["joining", "following", "holding"])
        Follower._write_log(f, now, p, lp, cmd, others, v, lv, az)
        # the row as the csv writer path built it
        px, py, pz = p
        peer_d = min((math.sqrt((q[0] - px) * (q[0] - px) + (q[1] - py) * (q[1] - py) + (q[2] - pz) * (q[2] - pz))
                      for q in others), default=math.nan)
        vx, vy, vz = cmd.velocity
        pos = _rounded((px, py, pz, *lp, *cmd.ideal), 100.0)
        vels = _rounded((vx, vy, vz, *v, *lv), 1000.0)
        dx, dy, dz = lp[0] - px, lp[1] - py, lp[2] - pz
        ref.writerow([f"{now:.2f}", f.state, *pos, round(cmd.slot_error, 2), *cmd.formation, *cmd.leader,
                      *cmd.neighbours, *cmd.threat, round(cmd.threat_weight, 3), round(cmd.nearest_threat_m, 2),
                      round(math.sqrt(dot3(dx, dy, dz, dx, dy, dz)), 2), peer_d, *vels[:3],
                      round(math.sqrt(dot3(vx, vy, vz, vx, vy, vz)), 3), *vels[3:], round(math.degrees(az), 2)])
    f._log_file.close()
    ref_file.close()
    assert path.read_bytes() == ref_path.read_bytes()
