# ruff: noqa: E701, E702
"""One PX4 SIH airplane taken off the way ``PX4.takeoff`` does it (NAV_TAKEOFF, then arm), left in
the hold its takeoff ends in, logged for a while: what it does after the climb.

Usage: PEERS_DIR=... python tests/peer/measure/px4_sink.py [SPEEDUP] [SIM_S] [NAME=VALUE ...]
(NAME=VALUE: parameters set at launch, e.g. a fix under test). Prints one line a sim second
(nav state from the HEARTBEAT, altitude, climb, airspeed, ground speed, throttle, pitch, battery),
every STATUSTEXT, the vehicle's own ``vehicle_status``/``tecs_status`` (PX4's listener) every
few sim seconds, and the PX4 console tail at the end (docs/real-autopilots/guidance.md)."""
import math
import sys

from common import M, Obs, listener, peers

SPEED = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
SIM_S = float(sys.argv[2]) if len(sys.argv) > 2 else 150.0
RESET = "--reset" in sys.argv[3:]
PARAMS = dict((kv.split("=")[0], float(kv.split("=")[1])) for kv in sys.argv[3:] if "=" in kv)
HOME = (-35.363261, 149.165230, 584.0)
TAKEOFF_ALT = 100.0
#: PX4 main/sub modes (custom_mode bytes 2, 3) as names
MODES = {(4, 2): "takeoff", (4, 3): "hold", (4, 4): "mission", (4, 5): "rtl", (4, 6): "land", (6, 0): "offboard",
         (4, 1): "ready", (4, 7): "rtgs", (4, 8): "follow", (4, 9): "precland", (1, 0): "manual", (3, 1): "posctl"}


class Rec(Obs):
    """Obs plus the status messages of a failsafe hunt."""
    def __init__(self, conn, sysid):
        super().__init__(conn, sysid)
        self.ext = (0, 0); self.batt = (0, 0.0); self.health = 0; self.pitch = 0.0; self.climb = 0.0
    def handle(self, m):
        t = m.get_type()
        if t == "EXTENDED_SYS_STATE": self.ext = (m.vtol_state, m.landed_state)
        elif t == "SYS_STATUS":
            self.batt = (m.battery_remaining, m.voltage_battery / 1000)
            self.health = m.onboard_control_sensors_enabled & ~m.onboard_control_sensors_health
        elif t == "ATTITUDE": self.pitch = math.degrees(m.pitch); self.t = max(self.t, m.time_boot_ms / 1000)
        elif t == "VFR_HUD": self.air, self.gs, self.throttle, self.climb = m.airspeed, m.groundspeed, m.throttle, m.climb
        elif t == "STATUSTEXT":
            self.texts.append((round(self.t, 1), m.text)); print(f"  [{self.t:.1f}] STATUSTEXT {m.text}", flush=True)
        else: super().handle(m)



sitl = peers.start_px4(speedup=SPEED, home=HOME, params=PARAMS or None)
try:
    conn = peers.connect(sitl)
    S = sitl.sysid
    o = Rec(conn, S)
    for mid, hz in ((33, 5), (74, 5), (24, 1), (1, 2), (245, 2), (30, 5), (2, 1)):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
    for mid in (31, 32, 83, 85, 36, 105, 331, 141, 230, 241, 65, 147, 111, 87):
        conn.mav.command_long_send(S, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, -1, 0, 0, 0, 0, 0)
    o.wait(lambda: o.fix >= 3 and o.lla is not None and abs(o.lla[0]) > 1, 120, SPEED)
    o.cmd(M.MAV_CMD_REQUEST_MESSAGE, (242,), SPEED)
    o.wait(lambda: o.home is not None, 60, SPEED)
    print("before takeoff: tecs_status", listener(sitl, "tecs_status", ("altitude_reference",)), flush=True)
    if RESET:
        # OFFBOARD with attitude setpoints: no altitude control, so the fixed-wing controller does
        # not run TECS; after more than its 1 s gap TECS re-initialises at the current altitude
        t0 = o.t; nxt = 0.0; t_in = None
        while t_in is None or o.t - t_in < 2.0:
            o.pump(0.01)
            if o.t >= nxt:
                nxt = o.t + 0.1
                conn.mav.set_attitude_target_send(int(o.t * 1000), S, 1, 0b111, [1, 0, 0, 0], 0, 0, 0, 0.0)
                if o.t - t0 > 1.0 and (o.cm >> 16) & 0xFF != 6 and int(o.t * 10) % 10 == 0:
                    o.cmd(M.MAV_CMD_DO_SET_MODE, (1, 6, 0), SPEED, wait=False)
            if t_in is None and (o.cm >> 16) & 0xFF == 6:
                t_in = o.t; print(f"OFFBOARD (attitude) at {o.t:.1f}", flush=True)
            if o.t - t0 > 30: print("OFFBOARD not entered", flush=True); break
    t_arm = None
    for i in range(60):
        if o.armed: break
        if (o.cm >> 16) & 0xFFFF != 0x0204:
            o.cmd(M.MAV_CMD_NAV_TAKEOFF, (-1, 0, 0, math.nan, math.nan, math.nan, o.home[2] + TAKEOFF_ALT), SPEED, wait=False)
        else:
            o.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), SPEED, wait=False)
        o.pump(1 / SPEED)
    t_arm = o.t
    print(f"armed at {t_arm:.1f}", flush=True)
    nxt = o.t; nxt_l = o.t
    while o.t - t_arm < SIM_S:
        o.pump(0.02)
        if o.t >= nxt:
            nxt = o.t + 1.0
            mode = MODES.get(((o.cm >> 16) & 0xFF, (o.cm >> 24) & 0xFF), hex(o.cm))
            print(f"t={o.t - t_arm:6.1f} {mode:8s} armed={int(o.armed)} landed={o.ext[1]} rel={o.rel:6.1f} "
                  f"climb={o.climb:5.1f} air={o.air:5.1f} gs={o.gs:5.1f} thr={o.throttle:3d} pitch={o.pitch:5.1f} "
                  f"batt={o.batt[0]}%/{o.batt[1]:.2f}V unhealthy={o.health:#x}", flush=True)
        if o.t >= nxt_l:
            nxt_l = o.t + 5.0
            print("   vehicle_status", listener(sitl, "vehicle_status", ("nav_state", "failsafe", "arming_state")), flush=True)
            print("   tecs_status", listener(sitl, "tecs_status", ("altitude_reference", "height_rate_reference",
                  "true_airspeed_sp", "true_airspeed_filtered", "equivalent_airspeed_sp", "throttle_sp", "pitch_sp_rad",
                  "underspeed_ratio", "fast_descend_ratio")), flush=True)
            print("   position_sp", listener(sitl, "position_setpoint_triplet", ("type", "alt", "cruising_speed", "loiter_radius")), flush=True)
    names = ("FW_AIRSPD_MIN", "FW_AIRSPD_TRIM", "FW_AIRSPD_MAX", "FW_AIRSPD_STALL", "FW_THR_TRIM", "FW_THR_MAX",
             "COM_DL_LOSS_T", "NAV_DLL_ACT", "COM_RCL_EXCEPT", "NAV_RCL_ACT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT",
             "FW_TKO_PITCH_MIN", "RWTO_TKOFF", "COM_POS_FS_DELAY", "BAT1_N_CELLS", "SIM_BAT_DRAIN", "SIM_BAT_MIN_PCT",
             "COM_LOW_BAT_ACT", "BAT_LOW_THR", "BAT_CRIT_THR", "BAT_EMERGEN_THR", "FW_T_SINK_MAX", "FW_T_CLMB_MAX",
             "FW_LND_ANG", "NAV_FW_ALT_RAD", "GF_ACTION", "COM_FAIL_ACT_T", "FW_PSP_OFF", "RWTO_PSP")
    lims = {n: o.get_param(n, SPEED) for n in names}
    print("params", lims, flush=True)
    print("---- PX4 console tail", flush=True)
    print(sitl.log_tail(80))
finally:
    sitl.stop()
