# ruff: noqa: E701, E702
"""Shared helpers of the guidance measurement scripts (docs/real-autopilots/guidance.md)."""
import subprocess
import sys
import time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np  # noqa: E402
import peers  # noqa: E402,F401
from pymavlink import mavutil  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402,F401
M = mavutil.mavlink

class Obs:
    def __init__(self, conn, sysid):
        self.c, self.sysid = conn, sysid
        self.lla = None; self.rel = 0.0; self.vel = np.zeros(3); self.t = 0.0
        self.fix = 0; self.cm = 0; self.armed = False; self.air = 0.0; self.gs = 0.0
        self.home = None; self.texts = []; self.acks = []; self.params = {}
        self.yaw = 0.0; self.throttle = 0
    def pump(self, dt=0.0):
        end = time.monotonic() + dt
        while True:
            m = self.c.recv_match(blocking=False)
            if m is None:
                left = end - time.monotonic()
                if left <= 0: return
                self.c.select(min(left, 0.05)); continue
            if m.get_srcSystem() != self.sysid: continue
            self.handle(m)
    def handle(self, m):
        t = m.get_type()
        if t == "GLOBAL_POSITION_INT":
            self.lla = np.array([m.lat*1e-7, m.lon*1e-7, m.alt*1e-3]); self.rel = m.relative_alt*1e-3
            self.vel = np.array([m.vx, m.vy, m.vz])*0.01; self.t = max(self.t, m.time_boot_ms/1000)
        elif t == "GPS_RAW_INT": self.fix = m.fix_type
        elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.cm = m.custom_mode; self.armed = bool(m.base_mode & 128)
        elif t == "VFR_HUD": self.air, self.gs, self.throttle = m.airspeed, m.groundspeed, m.throttle
        elif t == "HOME_POSITION": self.home = (m.latitude*1e-7, m.longitude*1e-7, m.altitude*1e-3)
        elif t == "STATUSTEXT":
            self.texts.append((round(self.t,1), m.text)); print(f"  [{self.t:.1f}] {m.text}", flush=True)
        elif t == "COMMAND_ACK": self.acks.append((m.command, m.result))
        elif t == "PARAM_VALUE": self.params[m.param_id] = m.param_value
        elif t == "ATTITUDE": self.yaw = m.yaw
        elif t == "SYSTEM_TIME": self.t = max(self.t, m.time_boot_ms/1000)
    def wait(self, pred, sim_s, speed):
        end = time.monotonic() + sim_s / speed * 1.5 + 2
        while not pred():
            if time.monotonic() > end: return False
            self.pump(0.02)
        return True
    def cmd(self, command, p, speed, as_int=False, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=0, y=0, z=0.0, wait=True):
        p = list(p) + [0]*(7-len(p)); self.acks.clear()
        if as_int:
            self.c.mav.command_int_send(self.sysid, 1, frame, command, 0, 0, *p[:4], x, y, z)
        else:
            self.c.mav.command_long_send(self.sysid, 1, command, 0, *p)
        if not wait: return None
        self.wait(lambda: any(a[0] == command for a in self.acks), 3, speed)
        r = [a[1] for a in self.acks if a[0] == command]
        return r[0] if r else None
    def set_param(self, name, val, speed, ptype=M.MAV_PARAM_TYPE_REAL32):
        self.params.pop(name, None)
        for _ in range(3):
            self.c.mav.param_set_send(self.sysid, 1, name.encode(), float(val), ptype)
            if self.wait(lambda: name in self.params, 2, speed): break
        return self.params.get(name)
    def get_param(self, name, speed):
        self.params.pop(name, None)
        for _ in range(3):
            self.c.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            if self.wait(lambda: name in self.params, 2, speed): break
        return self.params.get(name)


def listener(sitl, topic, keys):
    """Fields ``keys`` of one uORB ``topic`` message, read with PX4's own listener."""
    dist = peers.stage(peers.find("px4"))
    try:
        out = subprocess.run([str(dist / "bin" / "px4-listener"), "--instance", str(sitl.instance), topic, "-n", "1"],
                             capture_output=True, text=True, timeout=10, cwd=str(sitl.workdir)).stdout
    except subprocess.TimeoutExpired:
        return "timeout"
    return " ".join(ln.strip().replace(" ", "") for ln in out.splitlines()
                    if ":" in ln and ln.strip().split(":")[0] in keys)
