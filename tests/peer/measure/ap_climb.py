# ruff: noqa: E701, E702
"""ArduPlane: what TECS_CLMB_MAX, TECS_SINK_MAX and TECS_SINK_MIN do to a GUIDED altitude change.

Usage: PEERS_DIR=... python tests/peer/measure/ap_climb.py [SPEEDUP [TAKEOFF_CLMB_MAX]]  (prints the figures of
docs/real-autopilots/guidance.md, "ArduPlane: the climb and sink parameters"; writes
ap_climb_SPEEDUP.json in the current folder). Takes off in TAKEOFF mode, then holds a GUIDED
DO_REPOSITION over home and moves its altitude up and down by ``STEP_M``, once with the build's
defaults and once with each parameter set to ``SLOW``; the rate is the median vertical speed
(GLOBAL_POSITION_INT.vz) while the aircraft is 20-80 % of the way. With TAKEOFF_CLMB_MAX, TECS_CLMB_MAX
is set to it before the takeoff and only the takeoff's climb rate is measured."""
import json
import sys
import time

import numpy as np
from common import M, Obs, peers
SPEED = float(sys.argv[1]) if len(sys.argv) > 1 else 10
TAKEOFF_CLMB = float(sys.argv[2]) if len(sys.argv) > 2 else None
HOME = (-35.363261, 149.165230, 584.0, 353.0)
BASE_M, STEP_M, SLOW = 100.0, 150.0, 2.0
sitl = peers.start_arduplane(speedup=SPEED, home=HOME)
out = {"speedup": SPEED}
try:
    conn = peers.connect(sitl)
    o = Obs(conn, 1)
    conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)
    o.pump(0.5)
    o.wait(lambda: o.fix >= 3 and o.home is not None and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    for n in ("TECS_CLMB_MAX", "TECS_SINK_MAX", "TECS_SINK_MIN", "TECS_TIME_CONST", "TECS_PITCH_MAX",
              "TECS_PITCH_MIN", "PTCH_LIM_MAX_DEG", "PTCH_LIM_MIN_DEG", "AIRSPEED_CRUISE", "THR_MAX"):
        out[n] = o.get_param(n, SPEED); print(n, out[n], flush=True)
    for n, v in (("ARMING_CHECK", 0), ("TKOFF_ALT", BASE_M), ("TKOFF_THR_MINACC", 0)):
        o.set_param(n, v, SPEED)
    if TAKEOFF_CLMB is not None:
        out["set_TECS_CLMB_MAX"] = o.set_param("TECS_CLMB_MAX", TAKEOFF_CLMB, SPEED)
    o.cmd(M.MAV_CMD_DO_SET_MODE, (1, 13, 0), SPEED); o.wait(lambda: o.cm == 13, 5, SPEED)
    o.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), SPEED); o.wait(lambda: o.armed, 5, SPEED)
    vz, t_arm = [], o.t
    end = time.monotonic() + 120 / SPEED * 1.5 + 5
    while o.rel < 0.9 * BASE_M and time.monotonic() < end:
        o.pump(0.02)
        if 0.2 * BASE_M <= o.rel <= 0.8 * BASE_M: vz.append(-o.vel[2])
    out["takeoff"] = {"rate_mps": round(float(np.median(vz)), 2) if vz else None, "to_90pct_s": round(o.t - t_arm, 1)}
    print("takeoff", out["takeoff"], flush=True)
    if TAKEOFF_CLMB is not None:
        raise SystemExit
    lat, lon = int(o.home[0] * 1e7), int(o.home[1] * 1e7)

    def goto(alt):
        return o.cmd(M.MAV_CMD_DO_REPOSITION, (-1, 1, 0, 0), SPEED, as_int=True,
                     frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=lat, y=lon, z=alt)

    def change(a0, a1, limit_s=200.0):
        """Median vertical speed (m/s, + up) over 20-80 % of a GUIDED change from a0 to a1."""
        o.wait(lambda: abs(o.rel - a0) < 3, 60, SPEED)
        r = goto(a1); vz = []; t0 = o.t
        end = time.monotonic() + limit_s / SPEED * 1.5 + 5
        while abs(o.rel - a1) > 2 and time.monotonic() < end:
            o.pump(0.02)
            f = (o.rel - a0) / (a1 - a0)
            if 0.2 <= f <= 0.8: vz.append(-o.vel[2])
        return {"ack": r, "rate_mps": round(float(np.median(vz)), 2) if vz else None,
                "took_s": round(o.t - t0, 1), "samples": len(vz)}

    goto(BASE_M)
    hi = BASE_M + STEP_M
    out["default_climb"] = change(BASE_M, hi); print("default climb", out["default_climb"], flush=True)
    out["default_sink"] = change(hi, BASE_M); print("default sink", out["default_sink"], flush=True)
    out["set_TECS_CLMB_MAX"] = o.set_param("TECS_CLMB_MAX", SLOW, SPEED)
    out["slow_climb"] = change(BASE_M, hi); print("TECS_CLMB_MAX", SLOW, out["slow_climb"], flush=True)
    out["set_TECS_SINK_MAX"] = o.set_param("TECS_SINK_MAX", SLOW, SPEED)
    out["slow_sink"] = change(hi, BASE_M); print("TECS_SINK_MAX", SLOW, out["slow_sink"], flush=True)
    out["set_TECS_SINK_MIN"] = o.set_param("TECS_SINK_MIN", 1.0, SPEED)
    out["set_TECS_CLMB_MAX_fast"] = o.set_param("TECS_CLMB_MAX", 8.0, SPEED)
    out["fast_climb"] = change(BASE_M, hi); print("TECS_CLMB_MAX 8", out["fast_climb"], flush=True)
    out["set_TECS_SINK_MAX_fast"] = o.set_param("TECS_SINK_MAX", 8.0, SPEED)
    out["fast_sink"] = change(hi, BASE_M); print("TECS_SINK_MAX 8", out["fast_sink"], flush=True)
    out["texts"] = o.texts[-10:]
finally:
    sitl.stop()
    with open(f"ap_climb_{SPEED:g}.json", "w") as f:
        json.dump(out, f, indent=1, default=str)
print(json.dumps(out, default=str))
