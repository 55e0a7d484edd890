"""Measure how the real autopilots store missions: ``python tests/peer/probe_missions.py [OUT.json]``.

Starts the real ArduPlane and PX4 SITL builds (``peers.py``), then with raw pymavlink:

* boot: from the first HEARTBEAT, one probe upload per second until it is ACCEPTED (the ACK
  codes and the vehicle's boot time of each), and GPS_RAW_INT.fix_type /
  GLOBAL_POSITION_INT lat/lon until the fix is 3D;
* storage: the probe mission (``PROBE`` below; the items of ``tests/data/mission-roundtrip.json``
  plus the commands our exporter emits and a few it does not) uploaded whole, then each item
  alone, each downloaded back: what was sent, the ACK, what the vehicle holds.

The JSON it prints (or writes to OUT) is what ``docs/real-autopilots/missions.md`` reports.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peers  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)
NAN = math.nan


def _it(label, frame, command, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0, autocontinue=1,
        current=0):
    return {"label": label, "frame": frame, "command": command, "p1": p1, "p2": p2, "p3": p3,
            "p4": p4, "x": x, "y": y, "z": z, "autocontinue": autocontinue, "current": current}


#: The probe (no home item: ArduPlane gets HOME_ITEM in front).
PROBE = [
    _it("TAKEOFF p1 pitch 9.5 p4 yaw 2.13", 6, 22, 9.5, 0, 0, 2.1309822, 474022420, 85522419, 800.4899),
    _it("DO_CHANGE_SPEED airspeed 60", 2, 178, 0, 60.0, -1, 0),
    _it("DO_CHANGE_SPEED groundspeed 61.5 throttle 30.5", 2, 178, 1, 61.5, 30.5, 0),
    _it("WAYPOINT hold 2.5 accept 30.5 yaw 45.25", 6, 16, 2.5, 30.5, 0, 45.25, 474067420, 85535714, 850.1234),
    _it("WAYPOINT pass-radius 12.5", 6, 16, 0, 0, 12.5, 0, 474112420, 85549010, 900.0),
    _it("LOITER_TO_ALT heading-req 1 radius -250.5 xtrack 1", 6, 31, 1, -250.5, 0, 1, 474157420, 85562306, 1100.75),
    _it("LOITER_TO_ALT radius 300", 6, 31, 0, 300.0, 0, 0, 474202420, 85562306, 1200.0),
    _it("LOITER_TIME 30.5 s radius -200.25 xtrack 1", 6, 19, 30.5, 0, -200.25, 1, 474247420, 85575602, 1200.0),
    _it("LOITER_TURNS 2.5 radius 350.5", 6, 18, 2.5, 0, 350.5, 1, 474292420, 85575602, 1200.0),
    _it("WAYPOINT frame GLOBAL_RELATIVE_ALT(3)", 3, 16, 0, 0, 0, 0, 474337420, 85588898, 1300.0),
    _it("WAYPOINT frame 6 again", 6, 16, 0, 0, 0, 0, 474382420, 85588898, 1350.0),
    _it("WAYPOINT frame GLOBAL (AMSL)", 0, 16, 0, 0, 0, 0, 474427420, 85588898, 1900.0),
    _it("WAYPOINT frame GLOBAL_INT (AMSL, 5)", 5, 16, 0, 0, 0, 0, 474432420, 85588898, 1900.0),
    _it("DO_JUMP to 3, 2 times", 2, 177, 3, 2, 0, 0),
    _it("WAYPOINT autocontinue 0", 6, 16, 0, 0, 0, 0, 474437420, 85598898, 1350.0, autocontinue=0),
    _it("DO_CHANGE_SPEED NaN params (PX4 clients)", 2, 178, 0, 55.0, NAN, NAN),
    _it("DO_SET_SERVO 9 pwm 1500.5", 2, 183, 9, 1500.5, 0, 0),
    _it("CONDITION_DELAY 5.5 s", 2, 112, 5.5, 0, 0, 0),
    _it("NAV_DELAY 7.5 s", 2, 93, 7.5, -1, -1, -1),
    _it("DO_LAND_START", 6, 189, 0, 0, 0, 0, 474467420, 85615489, 0.0),
    _it("LOITER_UNLIM radius 441.7", 6, 17, 0, 0, 441.7, 0.5, 474517420, 85615489, 1527.2283),
    _it("unknown command 31999", 2, 31999, 1, 2, 3, 4),
    _it("NAV_LAND at 0 rel, abort alt 25.5 yaw 12.5", 6, 21, 25.5, 0, 0, 12.5, 474547420, 85635489, 0.0),
    _it("RTL", 2, 20),
]


def _home_item():
    return _it("home (AMSL)", 0, 16, 0, 0, 0, 0, int(round(HOME[0] * 1e7)), int(round(HOME[1] * 1e7)), HOME[2])


def _f(v):
    return None if isinstance(v, float) and math.isnan(v) else v


def _held(m) -> dict:
    return {"frame": m.frame, "command": m.command, "current": m.current,
            "autocontinue": m.autocontinue, "p1": _f(m.param1), "p2": _f(m.param2),
            "p3": _f(m.param3), "p4": _f(m.param4), "x": m.x, "y": m.y, "z": _f(m.z)}


class Raw:
    """The mission protocol by hand, reporting the vehicle's own answers."""

    def __init__(self, conn, sysid: int) -> None:
        self.conn, self.sysid = conn, sysid

    def recv(self, types, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=max(0.01, end - time.monotonic()))
            if m is not None and m.get_srcSystem() == self.sysid:
                return m
        return None

    def upload(self, items, timeout=10.0) -> dict:
        mav = self.conn.mav
        n = len(items)
        mav.mission_count_send(self.sysid, 1, n, 0)
        last = -1
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            m = self.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 1.0)
            if m is None:
                if last < 0:
                    mav.mission_count_send(self.sysid, 1, n, 0)
                continue
            if m.get_type() == "MISSION_ACK":
                if m.mission_type != 0:
                    continue
                if m.type == 0 and last < n - 1:
                    continue
                return {"ack": m.type, "last_requested": last, "s": round(time.monotonic() - t0, 3)}
            s = m.seq
            if not 0 <= s < n:
                continue
            last = max(last, s)
            it = items[s]
            mav.mission_item_int_send(self.sysid, 1, s, it["frame"], it["command"],
                                      1 if s == 0 else 0, it["autocontinue"], it["p1"], it["p2"],
                                      it["p3"], it["p4"], it["x"], it["y"], it["z"], 0)
        return {"ack": None, "last_requested": last}

    def download(self) -> list[dict] | None:
        mav = self.conn.mav
        mav.mission_request_list_send(self.sysid, 1, 0)
        c = self.recv(["MISSION_COUNT"], 3.0)
        if c is None:
            return None
        out = []
        for s in range(c.count):
            m = None
            for _ in range(5):
                mav.mission_request_int_send(self.sysid, 1, s, 0)
                m = self.recv(["MISSION_ITEM_INT"], 1.0)
                if m is not None and m.seq == s:
                    break
            if m is None:
                return out
            out.append(_held(m))
        mav.mission_ack_send(self.sysid, 1, 0, 0)
        return out


def _boot_time_s(conn, sysid) -> float | None:
    m = conn.recv_match(type="SYSTEM_TIME", blocking=True, timeout=1.5)
    return None if m is None else round(m.time_boot_ms / 1000.0, 2)


def probe_boot(conn, sysid, items, *, max_tries: int = 60) -> dict:
    """Upload from the first HEARTBEAT on, every ~2 s, until ACCEPTED (then download it); the GPS
    state meanwhile."""
    raw = Raw(conn, sysid)
    tries = []
    gps = []
    first = raw.upload(items, timeout=5.0)       # at once: before anything else is asked
    first["boot_s"] = _boot_time_s(conn, sysid)
    tries.append(first)
    accepted = first["ack"] == 0
    if accepted:
        first["held"] = raw.download()
    _streams(conn, sysid)
    for _ in range(max_tries):
        boot = _boot_time_s(conn, sysid)
        g = conn.recv_match(type="GPS_RAW_INT", blocking=True, timeout=1.0)
        p = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
        gps.append({"boot_s": boot, "fix_type": None if g is None else g.fix_type,
                    "gpi_lat": None if p is None else p.lat, "gpi_lon": None if p is None else p.lon})
        if not accepted:
            r = raw.upload(items, timeout=5.0)
            r["boot_s"] = boot
            tries.append(r)
            accepted = r["ack"] == 0
            if accepted:
                r["held"] = raw.download()
        if accepted and g is not None and g.fix_type >= 3 and p is not None and p.lat != 0:
            break
        time.sleep(0.2)
    return {"uploads": tries, "gps": gps}


def probe_storage(conn, sysid, home_item: dict | None) -> dict:
    raw = Raw(conn, sysid)
    pre = [home_item] if home_item else []
    whole = pre + PROBE
    out: dict = {"whole": raw.upload(whole)}
    if out["whole"]["ack"] == 0:
        out["whole"]["held"] = raw.download()
    # each item alone (after the home item where there is one)
    per = []
    for it in PROBE:
        r = raw.upload(pre + [it])
        entry = {"label": it["label"], "sent": {k: _f(v) for k, v in it.items() if k != "label"},
                 "ack": r["ack"]}
        if r["ack"] == 0:
            got = raw.download()
            entry["held"] = got[len(pre)] if got and len(got) > len(pre) else None
            if pre and got:
                entry["held_seq0"] = got[0]
        per.append(entry)
    out["per_item"] = per
    # without the exotic ones the whole mission should pass on PX4 too
    return out


def _streams(conn, sysid):
    from pymavlink import mavutil
    conn.mav.request_data_stream_send(sysid, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 5, 1)
    for mid, hz in ((24, 2), (33, 5), (2, 1)):
        conn.mav.command_long_send(sysid, 1, 511, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)


def main(argv: list[str]) -> int:
    result: dict = {"what": __doc__.splitlines()[0], "home": HOME, "probe": PROBE}
    ap = peers.start_arduplane(speedup=10, home=HOME)
    try:
        t0 = time.monotonic()
        conn = peers.connect(ap)
        first_hb = round(time.monotonic() - t0, 2)
        boot = probe_boot(conn, ap.sysid, [_home_item()] + PROBE[:3])
        boot["first_heartbeat_wall_s"] = first_hb
        result["arduplane"] = {"boot": boot, "storage": probe_storage(conn, ap.sysid, _home_item())}
        conn.close()
    finally:
        ap.stop()
    px = peers.start_px4(speedup=10, home=HOME[:3])
    try:
        t0 = time.monotonic()
        conn = peers.connect(px)
        first_hb = round(time.monotonic() - t0, 2)
        boot = probe_boot(conn, px.sysid, PROBE[:3])
        boot["first_heartbeat_wall_s"] = first_hb
        result["px4"] = {"boot": boot, "storage": probe_storage(conn, px.sysid, None)}
        conn.close()
    finally:
        px.stop()
    text = json.dumps(result, indent=1)
    if len(argv) > 1:
        Path(argv[1]).write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
