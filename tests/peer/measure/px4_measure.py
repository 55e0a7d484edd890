# ruff: noqa: E701, E702
"""PX4 SIH airplane: takeoff, the OFFBOARD speed channels, slot tracking.

Usage: PEERS_DIR=... python tests/peer/measure/px4_measure.py [SPEEDUP]  (prints the figures of
docs/real-autopilots/guidance.md; writes px4_measure_SPEEDUP.json in the current folder)."""
import json
import math
import sys

import numpy as np
from common import M, GeoPoint, LocalFrame, Obs, peers
SPEED = float(sys.argv[1]) if len(sys.argv) > 1 else 10
HOME = (-35.363261, 149.165230, 584.0)
sitl = peers.start_px4(speedup=SPEED, home=HOME)
out = {}
MASK_POS = 3576
MASK_POSVEL = 3576 & ~0b111000   # 3520
try:
    conn = peers.connect(sitl)
    S = sitl.sysid
    o = Obs(conn, S)
    for mid, hz in ((33, 10), (74, 5), (24, 2), (242, 1), (30, 5)):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6/hz, 0, 0, 0, 0, 0)
    ok = o.wait(lambda: o.fix >= 3 and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    print("fix", ok, "sim t", o.t, flush=True); out["fix_sim_s"] = o.t
    o.cmd(M.MAV_CMD_REQUEST_MESSAGE, (242,), SPEED)
    o.wait(lambda: o.home is not None, 60, SPEED); print("home", o.home, "t", o.t)
    for n in ("FW_AIRSPD_TRIM", "FW_AIRSPD_MIN", "FW_AIRSPD_MAX", "NAV_LOITER_RAD", "MIS_TAKEOFF_ALT", "COM_OF_LOSS_T",
              "FW_LAUN_DETCN_ON", "RWTO_TKOFF", "FW_R_LIM", "NAV_ACC_RAD"):
        print(n, o.get_param(n, SPEED), flush=True)
    # wait until armable: poll
    frame = LocalFrame(GeoPoint(*o.home)); home_alt = o.home[2]
    t0 = o.t
    for i in range(30):
        r = o.cmd(M.MAV_CMD_NAV_TAKEOFF, (-1, 0, 0, math.nan, math.nan, math.nan, home_alt + 120), SPEED)
        ra = o.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), SPEED)
        print("takeoff", r, "arm", ra, "t", o.t, "cm", hex(o.cm), flush=True)
        if ra == 0: break
        o.pump(2 / SPEED)
    o.wait(lambda: o.armed, 5, SPEED); t_arm = o.t; print("armed at", t_arm)
    o.wait(lambda: o.rel > 20, 60, SPEED); print("rel>20 after", o.t - t_arm)
    o.wait(lambda: o.rel > 0.9 * 120, 120, SPEED); out["takeoff_s"] = o.t - t_arm
    print("90% takeoff alt after", o.t - t_arm, "cm", hex(o.cm), "air", o.air, flush=True)
    o.pump(10 / SPEED); print("10 s later cm", hex(o.cm), "rel", o.rel, "air", o.air)
    def sp(lla, vel_ned, mask):
        conn.mav.set_position_target_global_int_send(int(o.t*1000), S, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            int(round(lla[0]*1e7)), int(round(lla[1]*1e7)), float(lla[2] - home_alt), *vel_ned, 0, 0, 0, 0, 0)
    def run(name, dur=200.0, vslot=15.0, lead_s=0.0, path=False, trim_gain=0.0, vel_scale=1.0, chg_speed=False):
        p = frame.to_enu(o.lla)
        az = math.radians(45); u = np.array([math.sin(az), math.cos(az), 0.0])
        s0 = p + np.array([-300, -300, 0.0]); s0[2] = 150
        t0 = o.t; errs = []; nxt = 0.0; nxt_trim = 0.0; last_trim = None; switched = False
        while o.t - t0 < dur:
            o.pump(0.02); ts = o.t - t0
            slot = s0 + u * vslot * ts; pp = frame.to_enu(o.lla); e = slot - pp
            errs.append((ts, float(np.linalg.norm(e[:2])), o.air, (o.cm >> 16) & 0xFF))
            if ts >= nxt:
                nxt = ts + 0.1
                tgt = slot + u * vslot * lead_s
                vn, ve = u[1] * vslot * vel_scale, u[0] * vslot * vel_scale
                sp(frame.to_geodetic(tgt), (vn, ve, 0.0) if path else (0, 0, 0), MASK_POSVEL if path else MASK_POS)
                if not switched and ts > 1.0:
                    o.cmd(M.MAV_CMD_DO_SET_MODE, (1, 6, 0), SPEED, wait=False); switched = True
            if (trim_gain or chg_speed) and ts >= nxt_trim:
                nxt_trim = ts + 1.0
                along = float(e[:2] @ u[:2])
                v = float(np.clip(vslot + trim_gain * along, 11, 25))
                if last_trim is None or abs(v - last_trim) > 0.3:
                    if chg_speed:
                        o.cmd(M.MAV_CMD_DO_CHANGE_SPEED, (0, v, -1, 0), SPEED, wait=False)
                    else:
                        conn.mav.param_set_send(S, 1, b"FW_AIRSPD_TRIM", v, M.MAV_PARAM_TYPE_REAL32)
                    last_trim = v
        h = [x[1] for x in errs if x[0] > dur / 2]
        res = {"median": float(np.median(h)), "rms": float(np.sqrt(np.mean(np.square(h)))), "max": float(max(h)),
               "offboard_pct": 100.0 * sum(1 for x in errs if x[0] > dur/2 and x[3] == 6) / max(1, len(h)),
               "air_mean": float(np.mean([x[2] for x in errs if x[0] > dur/2]))}
        print(name, res, flush=True)
        print("   trace", [(round(x[0]), round(x[1]), round(x[2],1)) for x in errs[:: max(1, len(errs)//20)]], flush=True)
        return res
    # speed channels: path mode with velocity magnitudes 10 and 25 (is the magnitude flown?)
    out["pos_only_slot"] = run("pos_only_slot", dur=150)
    out["path_slot_v"] = run("path_slot", dur=150, path=True)
    out["path_slot_v_x1.7"] = run("path_slot_vel_x1.7", dur=100, path=True, vel_scale=1.7)
    out["path_chg_speed"] = run("path_lead0_dochangespeed", dur=150, path=True, trim_gain=0.05, chg_speed=True)
    out["path_trim"] = run("path_lead0_trim0.05", dur=200, path=True, trim_gain=0.05)
    out["path_lead10_trim"] = run("path_lead10_trim0.05", dur=200, path=True, lead_s=10, trim_gain=0.05)
    print("trim now", o.get_param("FW_AIRSPD_TRIM", SPEED))
    json.dump(out, open(f"px4_measure_{int(SPEED)}.json", "w"), indent=1)
finally:
    sitl.stop()
