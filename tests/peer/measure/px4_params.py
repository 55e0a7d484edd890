# ruff: noqa: E701, E702
"""The PX4 SIH airplane's altitude-controller (TECS) rate parameters and a stray mission request.

Usage: PEERS_DIR=... python tests/peer/measure/px4_params.py [SPEEDUP]

Prints (docs/real-autopilots/guidance.md, "the climb and sink parameters"):
  * the defaults of FW_T_CLMB_MAX, FW_T_SINK_MAX, FW_T_SINK_MIN, FW_T_CLMB_R_SP, FW_T_SINK_R_SP;
  * the PARAM_VALUE echo of a PARAM_SET of each;
  * how fast TECS's altitude reference ramps on the ground (PX4's own listener, ``tecs_status``)
    at the default FW_T_CLMB_R_SP and after a PARAM_SET of it;
  * what a MISSION_REQUEST_INT with no download open is answered with (nothing stored, then a
    stored two-item mission);
  * the climb flown in hold for a +60 m DO_REPOSITION at FW_T_CLMB_R_SP 3, then at 6 (after the
    reset and takeoff that ``PX4.takeoff`` does).
"""
import math
import sys
import time


from common import M, Obs, listener, peers

SPEED = float(sys.argv[1]) if len(sys.argv) > 1 and sys.argv[1][0].isdigit() else 5.0
MISSION_ONLY = "--mission-only" in sys.argv
HOME = (-35.363261, 149.165230, 584.0)
NAMES = ("FW_T_CLMB_MAX", "FW_T_SINK_MAX", "FW_T_SINK_MIN", "FW_T_CLMB_R_SP", "FW_T_SINK_R_SP", "FW_T_ALT_TC")



def ref(sitl):
    """TECS's altitude reference (m AMSL), or None."""
    s = listener(sitl, "tecs_status", ("altitude_reference",))
    try:
        return float(s.split(":")[1])
    except (IndexError, ValueError):
        return None


def ramp(o, sitl, sim_s):
    """The reference's rate (m/s) over ``sim_s`` of the vehicle's clock."""
    t0, r0 = o.t, ref(sitl)
    o.wait(lambda: o.t - t0 >= sim_s, sim_s, SPEED)
    t1, r1 = o.t, ref(sitl)
    return (r0, r1, (r1 - r0) / max(t1 - t0, 1e-6)) if r0 is not None and r1 is not None else None


def listen_mission(o, sim_s):
    got = []
    c = o.c
    t0 = o.t
    end = time.monotonic() + sim_s / SPEED * 2 + 2
    while o.t - t0 < sim_s and time.monotonic() < end:
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_srcSystem() != o.sysid: continue
        o.handle(m)
        if m.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_COUNT"):
            got.append((m.get_type(), getattr(m, "seq", None), getattr(m, "type", None)))
    return got


sitl = peers.start_px4(speedup=SPEED, home=HOME)
try:
    conn = peers.connect(sitl)
    S = sitl.sysid
    o = Obs(conn, S)
    for mid, hz in ((33, 5), (74, 5), (24, 1), (1, 2), (2, 1)):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
    for mid in (31, 32, 83, 85, 36, 105, 331, 141, 230, 241, 65, 147, 111, 87, 30):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, -1, 0, 0, 0, 0, 0)
    o.wait(lambda: o.fix >= 3 and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    o.cmd(M.MAV_CMD_REQUEST_MESSAGE, (242,), SPEED)
    o.wait(lambda: o.home is not None, 60, SPEED)
    if not MISSION_ONLY:
        print(f"t={o.t:.1f} defaults", {n: o.get_param(n, SPEED) for n in NAMES}, flush=True)
        print("ramp at the default FW_T_CLMB_R_SP (ref0, ref1, m/s):", ramp(o, sitl, 5.0), flush=True)
        print("PARAM_SET FW_T_CLMB_R_SP 6 ->", o.set_param("FW_T_CLMB_R_SP", 6.0, SPEED), flush=True)
        print("ramp after it:", ramp(o, sitl, 5.0), flush=True)
        for n, v in (("FW_T_CLMB_MAX", 8.0), ("FW_T_SINK_MAX", 7.0), ("FW_T_SINK_R_SP", 4.0),
                     ("FW_T_CLMB_R_SP", 20.0), ("FW_T_SINK_MIN", 2.5)):
            print(f"PARAM_SET {n} {v:g} ->", o.set_param(n, v, SPEED), flush=True)
        print("ramp with FW_T_CLMB_R_SP 20 > FW_T_CLMB_MAX 8:", ramp(o, sitl, 5.0), flush=True)
        for n, v in (("FW_T_CLMB_MAX", 5.0), ("FW_T_SINK_MAX", 5.0), ("FW_T_SINK_R_SP", 2.0),
                     ("FW_T_CLMB_R_SP", 3.0), ("FW_T_SINK_MIN", 2.0)):
            o.set_param(n, v, SPEED)
    # a stray MISSION_REQUEST_INT: nothing stored, no transfer open
    conn.mav.mission_request_int_send(S, 1, 0, 0)
    print("MISSION_REQUEST_INT 0, nothing stored, no transfer open:", listen_mission(o, 3.0), flush=True)
    # store a two-item mission
    lat, lon = HOME[0], HOME[1]
    items = [(lat + 0.002, lon, 100.0), (lat + 0.004, lon, 100.0)]
    conn.mav.mission_count_send(S, 1, len(items), 0)
    sent = set(); end = time.monotonic() + 30
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_srcSystem() != S: continue
        o.handle(m)
        if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            la, lo, al = items[m.seq]
            conn.mav.mission_item_int_send(S, 1, m.seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                           int(m.seq == 0), 1, 0, 0, 0, math.nan, int(la * 1e7), int(lo * 1e7), al, 0)
            sent.add(m.seq)
        elif m.get_type() == "MISSION_ACK":
            print("upload MISSION_ACK", m.type, "items asked", sorted(sent), flush=True); break
    for seq in (0, 1):
        conn.mav.mission_request_int_send(S, 1, seq, 0)
        print(f"MISSION_REQUEST_INT {seq}, mission stored, no transfer open:", listen_mission(o, 3.0), flush=True)
    conn.mav.mission_request_send(S, 1, 0, 0)
    print("MISSION_REQUEST 0 (float), no transfer open:", listen_mission(o, 3.0), flush=True)
    # a whole download, then a stray request after it
    conn.mav.mission_request_list_send(S, 1, 0)
    print("MISSION_REQUEST_LIST:", listen_mission(o, 2.0), flush=True)
    for seq in (0, 1):
        conn.mav.mission_request_int_send(S, 1, seq, 0)
        print(f"  MISSION_REQUEST_INT {seq} in the download:", listen_mission(o, 2.0), flush=True)
    conn.mav.mission_ack_send(S, 1, 0, 0)
    conn.mav.mission_request_int_send(S, 1, 0, 0)
    print("MISSION_REQUEST_INT 0 after the download's ACK:", listen_mission(o, 3.0), flush=True)
    if MISSION_ONLY:
        raise SystemExit(0)
    # fly: the reset and takeoff PX4.takeoff does, then two +60 m climbs in hold
    from mission_planner.autopilots import by_name
    from mission_planner.mavlink.vehicle import Vehicle
    v = Vehicle(conn, S, speedup=SPEED, autopilot="px4")
    v.wait_valid_position()
    print("reset:", by_name("px4").before_takeoff(v), flush=True)
    v.takeoff(100.0)
    v.wait(lambda: v.tm.relative_alt > 90 and v.in_mode("loiter"), 120, "the climb-out")
    print(f"t={v.clock():.1f} in hold at {v.tm.relative_alt:.1f} m", flush=True)
    for rsp in (3.0, 6.0):
        print(f"PARAM_SET FW_T_CLMB_R_SP {rsp:g} ->", o.set_param("FW_T_CLMB_R_SP", rsp, SPEED), flush=True)
        v.wait(lambda: True, 1, "")
        start_alt, t0 = v.tm.relative_alt, v.clock()
        tgt = v.tm.lla.copy(); tgt[2] = v.home_alt() + start_alt + 60.0
        v.reposition(tgt, ack=False)
        samples = []
        while v.clock() - t0 < 30.0:
            v.wait(lambda: v.clock() - t0 >= len(samples) + 1, 5, "a sim second")
            samples.append((round(v.clock() - t0, 1), round(v.tm.relative_alt, 1), round(-v.tm.vel_ned[2], 2)))
        print(f"climb with FW_T_CLMB_R_SP {rsp:g} from {start_alt:.1f} m (t, rel alt, climb):", samples, flush=True)
        rates = [s[2] for s in samples[3:15]]
        print(f"   mean climb over 3-15 s: {sum(rates) / len(rates):.2f} m/s", flush=True)
finally:
    sitl.stop()
