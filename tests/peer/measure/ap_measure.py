# ruff: noqa: E701, E702
"""ArduPlane: takeoff on command, GUIDED DO_REPOSITION tracking of a moving virtual slot.

Usage: PEERS_DIR=... python tests/peer/measure/ap_measure.py [SPEEDUP]  (prints the figures of
docs/real-autopilots/guidance.md; writes ap_measure_SPEEDUP.json in the current folder)."""
import json
import math
import sys
import time

import numpy as np
from common import M, GeoPoint, LocalFrame, Obs, peers
SPEED = float(sys.argv[1]) if len(sys.argv) > 1 else 10
STRAT = sys.argv[2] if len(sys.argv) > 2 else "all"
HOME = (-35.363261, 149.165230, 584.0, 353.0)
sitl = peers.start_arduplane(speedup=SPEED, home=HOME)
out = {}
try:
    conn = peers.connect(sitl)
    o = Obs(conn, 1)
    w0 = time.monotonic()
    conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
    o.pump(0.5)
    ok = o.wait(lambda: o.fix >= 3 and o.home is not None and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    print("fix/home", ok, "sim t", o.t, "wall", time.monotonic() - w0, flush=True); out["fix_sim_s"] = o.t
    for n, v in (("ARMING_CHECK", 0), ("TKOFF_ALT", 120), ("TKOFF_THR_MINACC", 0)):
        print(n, "->", o.set_param(n, v, SPEED), flush=True)
    print("WP_LOITER_RAD", o.get_param("WP_LOITER_RAD", SPEED), "NAVL1_PERIOD", o.get_param("NAVL1_PERIOD", SPEED),
          "GUID_TIMEOUT?", o.get_param("GUIDED_P", SPEED), flush=True)
    # NAV_TAKEOFF as a command while disarmed/armed on the ground
    r = o.cmd(M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 120), SPEED); print("NAV_TAKEOFF cmd (ground, disarmed):", r)
    r = o.cmd(M.MAV_CMD_DO_SET_MODE, (1, 13, 0), SPEED); print("set TAKEOFF mode ack", r)
    o.wait(lambda: o.cm == 13, 5, SPEED); print("mode now", o.cm)
    r = o.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), SPEED); print("arm ack", r)
    o.wait(lambda: o.armed, 5, SPEED)
    t_arm = o.t; print("armed at", t_arm, flush=True)
    r = o.cmd(M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 120), SPEED); print("NAV_TAKEOFF cmd (ground, armed):", r)
    o.wait(lambda: o.rel > 20, 60, SPEED); print("rel>20 after", o.t - t_arm)
    o.wait(lambda: o.rel > 0.9 * 120, 120, SPEED); t_air = o.t - t_arm
    print("reached 90% TKOFF_ALT after", t_air, "mode", o.cm, "air", o.air, flush=True); out["takeoff_s"] = t_air
    o.pump(10 / SPEED); print("10 s later mode", o.cm, "rel", o.rel)
    frame = LocalFrame(GeoPoint(*o.home))
    home_alt = o.home[2]
    # GUIDED_CHANGE_SPEED response (in GUIDED, after a reposition)
    p = frame.to_enu(o.lla)
    r = o.cmd(M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, 0), SPEED, as_int=True,
              x=int(o.lla[0]*1e7), y=int(o.lla[1]*1e7) + 20000, z=150.0)
    print("reposition ack", r, "mode", o.cm)
    for v in (15, 28, 22):
        r = o.cmd(M.MAV_CMD_GUIDED_CHANGE_SPEED, (0, v, 0, 0), SPEED, as_int=True, frame=0)
        o.pump(20 / SPEED); print(f"GUIDED_CHANGE_SPEED {v}: ack {r} airspeed {o.air:.1f} gs {o.gs:.1f} thr {o.throttle}", flush=True)
        out[f"airspeed_cmd_{v}"] = o.air
    # virtual slot tracking
    def run(strat, dur=200.0, vslot=20.0, lead_s=0.0, speed_gain=0.0, period=1.0):
        p = frame.to_enu(o.lla)
        # slot starts 400 m behind-left of the plane, moving on a straight line heading north-east
        az = math.radians(45)
        u = np.array([math.sin(az), math.cos(az), 0.0])
        s0 = p + np.array([-300, -300, 0.0]); s0[2] = 150
        t0 = o.t; errs = []; nxt = 0.0
        last_speed = None
        while o.t - t0 < dur:
            o.pump(0.02)
            ts = o.t - t0
            slot = s0 + u * vslot * ts
            p = frame.to_enu(o.lla)
            e = slot - p
            errs.append((ts, float(np.linalg.norm(e[:2])), o.air, o.cm))
            if ts >= nxt:
                nxt = ts + period
                tgt = slot + u * vslot * lead_s
                if strat == "lead+speed":
                    along = float(e[:2] @ u[:2])
                    sp = float(np.clip(vslot + speed_gain * along, 12, 30))
                    if last_speed is None or abs(sp - last_speed) > 0.5:
                        o.cmd(M.MAV_CMD_GUIDED_CHANGE_SPEED, (0, sp, 0, 0), SPEED, as_int=True, frame=0, wait=False)
                        last_speed = sp
                lla = frame.to_geodetic(tgt)
                o.cmd(M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, 0), SPEED, as_int=True,
                      x=int(round(lla[0]*1e7)), y=int(round(lla[1]*1e7)), z=float(lla[2] - home_alt + 0*home_alt), wait=False)
        h = [x[1] for x in errs if x[0] > dur / 2]
        res = {"median": float(np.median(h)), "rms": float(np.sqrt(np.mean(np.square(h)))), "max": float(max(h)),
               "guided_pct": 100.0 * sum(1 for x in errs if x[0] > dur/2 and x[3] == 15) / max(1, len(h)),
               "air_mean": float(np.mean([x[2] for x in errs if x[0] > dur/2]))}
        print(strat, f"lead {lead_s} gain {speed_gain} period {period}", res, flush=True)
        # trace every 10 s
        print("   trace", [(round(x[0]), round(x[1])) for x in errs[:: max(1, len(errs)//20)]], flush=True)
        return res
    o.cmd(M.MAV_CMD_GUIDED_CHANGE_SPEED, (0, 20, 0, 0), SPEED, as_int=True, frame=0)
    out["slot_target"] = run("slot", lead_s=0.0)
    out["lead10"] = run("lead", lead_s=10.0)
    out["lead10_speed"] = run("lead+speed", lead_s=10.0, speed_gain=0.05)
    out["lead20_speed"] = run("lead+speed", lead_s=20.0, speed_gain=0.05)
    out["lead10_speed_p0.2"] = run("lead+speed", lead_s=10.0, speed_gain=0.05, period=0.2)
    json.dump(out, open(f"ap_measure_{int(SPEED)}.json", "w"), indent=1)
finally:
    sitl.stop()
