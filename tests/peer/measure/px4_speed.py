# ruff: noqa: E701, E702
"""PX4 SIH airplane in OFFBOARD path mode: which handle changes the flown speed, with what lag,
and how a PI loop on the trim airspeed closes a moving slot.

Usage: PEERS_DIR=... python tests/peer/measure/px4_speed.py [SPEEDUP]  (prints the figures of
docs/real-autopilots/guidance.md, "PX4: the speed channel"; writes px4_speed_SPEEDUP.json here)."""
import json
import math
import sys

import numpy as np
from common import M, GeoPoint, LocalFrame, Obs, peers
SPEED = float(sys.argv[1]) if len(sys.argv) > 1 else 10
HOME = (-35.363261, 149.165230, 584.0)
MASK_POSVEL = 3520          # position + velocity (path mode)
sitl = peers.start_px4(speedup=SPEED, home=HOME)
out = {}
try:
    conn = peers.connect(sitl)
    S = sitl.sysid
    o = Obs(conn, S)
    for mid, hz in ((33, 10), (74, 10), (24, 2), (242, 1)):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
    for mid in (31, 32, 30, 83, 85, 36, 105, 331):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, -1, 0, 0, 0, 0, 0)
    o.wait(lambda: o.fix >= 3 and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    o.cmd(M.MAV_CMD_REQUEST_MESSAGE, (242,), SPEED)
    o.wait(lambda: o.home is not None, 60, SPEED)
    lims = {n: o.get_param(n, SPEED) for n in ("FW_AIRSPD_MIN", "FW_AIRSPD_TRIM", "FW_AIRSPD_MAX")}
    print("limits", lims, flush=True); out["limits"] = lims
    frame = LocalFrame(GeoPoint(*o.home)); home_alt = o.home[2]
    for i in range(40):
        if o.armed: break
        o.cmd(M.MAV_CMD_NAV_TAKEOFF, (-1, 0, 0, math.nan, math.nan, math.nan, home_alt + 120), SPEED, wait=False)
        o.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), SPEED, wait=False)
        o.pump(1 / SPEED)
    t_arm = o.t
    o.wait(lambda: o.rel > 0.9 * 120, 120, SPEED); print("airborne after", o.t - t_arm, flush=True)
    # the takeoff ends in hold (main 4, sub 3); start from level flight there
    o.wait(lambda: (o.cm >> 16) & 0xFFFF == 0x0304, 120, SPEED); t1 = o.t
    o.wait(lambda: o.t - t1 > 10.0, 30, SPEED); print("hold: rel", o.rel, "air", o.air, "thr", o.throttle, flush=True)

    def sp(lla, vel_ned):
        conn.mav.set_position_target_global_int_send(int(o.t * 1000), S, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                     MASK_POSVEL, int(round(lla[0] * 1e7)), int(round(lla[1] * 1e7)),
                                                     float(lla[2] - home_alt), *vel_ned, 0, 0, 0, 0, 0)
    AZ = math.radians(45.0); U = np.array([math.sin(AZ), math.cos(AZ), 0.0])
    line0 = frame.to_enu(o.lla)

    def fly(dur, speed_law=None, handle="trim", vel_mag=15.0, label=""):
        """Path mode along the line (azimuth 45 deg through line0), dur sim-s; speed_law(ts, pos) ->
        a speed to command on ``handle`` ('trim' | 'change_speed'); returns the trace."""
        t0 = o.t; nxt = 0.0; nxt_speed = 0.0; last = None; trace = []
        while o.t - t0 < dur:
            o.pump(0.01); ts = o.t - t0
            if ts < nxt: continue
            nxt = ts + 0.1
            p = frame.to_enu(o.lla)
            s_along = float((p - line0)[:2] @ U[:2])
            tgt = line0 + U * (s_along + 5.0)
            sp(frame.to_geodetic(tgt), (U[1] * vel_mag, U[0] * vel_mag, 0.0))
            if (o.cm >> 16) & 0xFF != 6 and int(ts * 10) % 10 == 0:
                o.cmd(M.MAV_CMD_DO_SET_MODE, (1, 6, 0), SPEED, wait=False)
            v_cmd = None
            if speed_law is not None and ts >= nxt_speed:
                nxt_speed = ts + 0.2
                v_cmd = speed_law(ts, p)
                if last is None or abs(v_cmd - last) > 0.1:
                    if handle == "trim":
                        conn.mav.param_set_send(S, 1, b"FW_AIRSPD_TRIM", v_cmd, M.MAV_PARAM_TYPE_REAL32)
                    else:
                        o.cmd(M.MAV_CMD_DO_CHANGE_SPEED, (0, v_cmd, -1, 0), SPEED, wait=False)
                    last = v_cmd
            gs = float(np.hypot(o.vel[0], o.vel[1]))
            trace.append((ts, o.air, gs, s_along, (o.cm >> 16) & 0xFF, last, o.throttle, o.rel))
        return trace

    def step_stats(trace, v0, v1, t_step):
        """airspeed 63 % / 90 % rise times after the step at t_step, and the mean of the last 10 s."""
        d = v1 - v0
        t63 = next((x[0] - t_step for x in trace if x[0] >= t_step and (x[1] - v0) / d >= 0.63), math.nan)
        t90 = next((x[0] - t_step for x in trace if x[0] >= t_step and (x[1] - v0) / d >= 0.9), math.nan)
        end = trace[-1][0]
        tail = [x for x in trace if x[0] > end - 10]
        print("   trace", [(round(x[0]), round(x[1], 1), round(x[2], 1), round(x[7]), x[6]) for x in trace[::max(1, len(trace) // 8)]])
        return {"t63_s": t63, "t90_s": t90, "air_end": float(np.mean([x[1] for x in tail])),
                "ground_end": float(np.mean([x[2] for x in tail])),
                "throttle_end": float(np.mean([x[6] for x in tail])), "rel_alt_end": float(np.mean([x[7] for x in tail])),
                "offboard_pct": 100.0 * float(np.mean([x[4] == 6 for x in trace]))}
    trim0 = lims["FW_AIRSPD_TRIM"] or 15.0
    # the default trim (15) is more than the SIH airplane flies level: it sank at ~7.5 m/s airspeed
    # after its takeoff; start from a trim it can hold
    conn.mav.param_set_send(S, 1, b"FW_AIRSPD_TRIM", 12.0, M.MAV_PARAM_TYPE_REAL32)
    tr = fly(30.0, None); out["settled"] = step_stats(tr, 10.0, 12.0, 0.0)
    print("settled at trim 12", out["settled"], flush=True)
    a0 = out["settled"]["air_end"]
    # handle 1: the velocity's magnitude (25 m/s); handle 2: DO_CHANGE_SPEED 13.5
    tr = fly(25.0, None, vel_mag=25.0); out["vel_mag_25"] = step_stats(tr, a0, 25.0, 0.0)
    print("velocity 25 m/s:", out["vel_mag_25"], flush=True)
    tr = fly(25.0, lambda ts, p: 13.5, handle="change_speed"); out["change_speed_13.5"] = step_stats(tr, a0, 13.5, 0.0)
    print("DO_CHANGE_SPEED 13.5:", out["change_speed_13.5"], flush=True)
    # handle 3: FW_AIRSPD_TRIM steps (level flight): which airspeed each trim gives, and how fast
    for v1 in (13.5, 20.0, 11.0, 12.0):
        v0 = o.air
        tr = fly(25.0, lambda ts, p, v1=v1: v1)
        out[f"trim_{v1:g}"] = step_stats(tr, v0, v1, 0.0)
        print(f"FW_AIRSPD_TRIM {v1:g} (from airspeed {v0:.1f}):", out[f"trim_{v1:g}"], flush=True)
    # closing a moving slot 200 m ahead with the follower's own speed loop (PX4's AlongTrackSpeed)
    from mission_planner.autopilots.px4 import AlongTrackSpeed
    lo, hi = lims["FW_AIRSPD_MIN"] or 10.0, lims["FW_AIRSPD_MAX"] or 20.0
    for name, hi_used in (("band to FW_AIRSPD_MAX", hi), ("band to 14 (the airframe's top speed)", 14.0)):
        p = frame.to_enu(o.lla); s0 = float((p - line0)[:2] @ U[:2]) + 200.0
        v_slot = 11.5; loop = AlongTrackSpeed()

        def law(ts, pos, loop=loop, s0=s0, hi_used=hi_used):
            slot_p = line0 + U * (s0 + v_slot * ts)
            v_enu = np.array([o.vel[1], o.vel[0], -o.vel[2]])
            return loop.update(ts, pos, v_enu, (slot_p, U * v_slot), hi_used, lo, hi_used)
        tr = fly(120.0, law)
        errs = [(x[0], s0 + v_slot * x[0] - x[3]) for x in tr]
        half = [abs(e) for t, e in errs if t > 60.0]
        out[f"close {name}"] = {"median_m": float(np.median(half)), "max_m": float(max(half)),
                                "trace": [(round(t), round(e)) for t, e in errs[::max(1, len(errs) // 16)]]}
        print(f"close, {name}:", out[f"close {name}"], flush=True)
        conn.mav.param_set_send(S, 1, b"FW_AIRSPD_TRIM", 12.0, M.MAV_PARAM_TYPE_REAL32)
        fly(20.0, None)
    json.dump(out, open(f"px4_speed_{int(SPEED)}.json", "w"), indent=1)
finally:
    sitl.stop()
