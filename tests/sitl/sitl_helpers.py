"""Client-side helpers for the SITL tests (written once): a pymavlink link, mission builders.

``Link.wait`` advances the simulator itself when the simulator is in lock-step (so every wait is
in sim time and deterministic), and waits on the socket when the real-time loop runs.
"""
from __future__ import annotations

import math
import socket
import time
from typing import Callable, Iterable

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator, VehicleConfig
from sitl_sim.geo import LocalFrame

HOME = (47.397742, 8.545594, 488.0, 0.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Link:
    """A pymavlink GCS connection (udpout) to one simulated vehicle."""

    def __init__(self, sim: Simulator, index: int = 0, source_system: int = 255) -> None:
        self.sim = sim
        self.vehicle = sim.vehicles[index]
        self.sysid = self.vehicle.sysid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{self.vehicle.port}",
                                               source_system=source_system, source_component=190)
        self.mav = self.conn.mav
        self.history: list = []
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    @property
    def lockstep(self) -> bool:
        return self.sim._thread is None

    def _poll(self):
        m = self.conn.recv_msg()
        if m is not None and m.get_type() != "BAD_DATA":
            self.history.append(m)
            return m
        return None

    def wait(self, types: str | Iterable[str], cond: Callable | None = None, sim_timeout: float = 10.0):
        """Next message of ``types`` (and ``cond``) within ``sim_timeout`` sim seconds, else AssertionError."""
        types = {types} if isinstance(types, str) else set(types)
        deadline = self.sim.sim_time + sim_timeout
        wall_deadline = time.monotonic() + 60.0
        polled = False
        while True:
            m = self._poll()
            if m is not None:
                if m.get_type() in types and (cond is None or cond(m)):
                    return m
                continue
            if self.sim.sim_time > deadline or time.monotonic() > wall_deadline:
                raise AssertionError(f"no {sorted(types)} within {sim_timeout} sim s (t={self.sim.sim_time:.2f})")
            if self.lockstep:
                if not polled:       # let the vehicle answer what we sent before time moves on
                    self.sim.poll()
                    polled = True
                    continue
                polled = False
                self.sim.step(self.sim.dt)
            else:
                self.conn.select(0.01)

    def drain(self) -> None:
        while self._poll() is not None:
            pass

    def run_for(self, sim_seconds: float) -> list:
        """Let sim time pass, collecting every message; returns those received meanwhile."""
        start = len(self.history)
        end = self.sim.sim_time + sim_seconds
        while self.sim.sim_time < end:
            if self.lockstep:
                self.sim.step(min(0.1, max(end - self.sim.sim_time, self.sim.dt)))
            else:
                self.conn.select(0.01)
            self.drain()
        self.drain()
        return self.history[start:]

    # -- commands ---------------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, sim_timeout: float = 5.0) -> int:
        """COMMAND_LONG; returns the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, sim_timeout).result

    def command_int(self, cmd: int, frame: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0,
                    sim_timeout: float = 5.0) -> int:
        self.mav.command_int_send(self.sysid, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, sim_timeout).result

    def set_mode(self, mode: str) -> int:
        """DO_SET_MODE with the flavour's numbers (docs/mavlink.md, "Mode numbers"); waits for the heartbeat."""
        v = self.vehicle
        if v.flavour.name == "px4":
            main, sub = {"AUTO": (4, 4), "GUIDED": (6, 0), "LOITER": (4, 3), "RTL": (4, 5), "TAKEOFF": (4, 2)}[mode]
            result = self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)
        else:
            num = {"AUTO": 10, "GUIDED": 15, "LOITER": 12, "RTL": 11, "TAKEOFF": 13}[mode]
            result = self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, num)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            want = v.flavour.custom_modes[mode]
            self.wait("HEARTBEAT", lambda m: m.custom_mode == want, 3.0)
        return result

    def arm(self) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    # -- what a PX4 user's ground station does before flying (a no-op for other flavours) --------
    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET of a float parameter; the value the PARAM_VALUE echo reports."""
        self.mav.param_set_send(self.sysid, 1, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32)
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name).param_value

    def px4_climb_limits(self, climb_mps: float | None = None, sink_mps: float | None = None) -> None:
        """px4: FW_T_CLMB_MAX/FW_T_CLMB_R_SP and FW_T_SINK_MAX/FW_T_SINK_R_SP set to the aircraft's
        climb and sink limits (default: the vehicle's own), as a PX4 user tunes the altitude
        controller to an airframe; PX4's defaults climb at 3 m/s and sink at 2. ardupilot: its
        TECS_CLMB_MAX/TECS_SINK_MAX likewise (ArduPlane's defaults hold both to 5 m/s)."""
        v = self.vehicle
        climb = v.ap.params.max_climb_mps if climb_mps is None else climb_mps
        sink = v.ap.params.max_sink_mps if sink_mps is None else sink_mps
        if v.flavour.name == "px4":
            names = (("FW_T_CLMB_MAX", climb), ("FW_T_CLMB_R_SP", climb), ("FW_T_SINK_MAX", sink),
                     ("FW_T_SINK_R_SP", sink))
        elif v.flavour.climb_limits is not None:
            names = (("TECS_CLMB_MAX", climb), ("TECS_SINK_MAX", sink))
        else:
            return
        for name, value in names:
            assert abs(self.set_param(name, value) - value) < 1e-3, name

    def px4_before_takeoff(self) -> None:
        """px4, disarmed on the ground: the altitude controller's reset a PX4 client does before a
        takeoff (``mission_planner.autopilots.px4.PX4.before_takeoff``, with raw messages): level
        attitude setpoints for 1 sim-s, OFFBOARD for 1.5 sim-s (no altitude control: TECS
        re-initialises at the field on its next run), then hold, streaming throughout. Without it
        PX4 1.16's reference climbs from 0 m AMSL at boot and the aircraft sinks after its climb-out."""
        v = self.vehicle
        if v.flavour.name != "px4":
            return

        def stream(sim_s: float) -> None:
            end = self.sim.sim_time + sim_s
            while self.sim.sim_time < end - 1e-9:
                self.mav.set_attitude_target_send(0, self.sysid, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)
                self.run_for(0.1)
        stream(1.0)
        assert self.set_mode("GUIDED") == mavlink.MAV_RESULT_ACCEPTED
        stream(1.5)
        assert self.set_mode("LOITER") == mavlink.MAV_RESULT_ACCEPTED

    def px4_setup(self, climb_mps: float | None = None, sink_mps: float | None = None) -> None:
        """``px4_climb_limits``, then (on the ground) ``px4_before_takeoff`` (px4 only)."""
        self.px4_climb_limits(climb_mps, sink_mps)
        if self.vehicle.ap.on_ground:
            self.px4_before_takeoff()

    # -- missions ---------------------------------------------------------------------------------
    def upload(self, items: list, legacy: bool = False, skip_first_request: bool = False,
               mission_type: int = 0):
        """Answer the vehicle's requests until its MISSION_ACK; returns the ACK."""
        self.mav.mission_count_send(self.sysid, 1, len(items), mission_type)
        skipped = not skip_first_request
        while True:
            m = self.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], sim_timeout=5.0)
            if m.get_type() == "MISSION_ACK":
                return m
            if not skipped:
                skipped = True
                continue
            it = items[m.seq]
            if legacy:
                self.mav.send(item_to_float(it, self.sysid))
            else:
                self.mav.send(item_with_target(it, self.sysid))

    def download(self, mission_type: int = 0, legacy: bool = False) -> list:
        """REQUEST_LIST -> COUNT -> REQUEST(_INT) each -> ITEM(_INT); sends the final ACK."""
        self.mav.mission_request_list_send(self.sysid, 1, mission_type)
        count = self.wait("MISSION_COUNT").count
        out = []
        for seq in range(count):
            if legacy:
                self.mav.mission_request_send(self.sysid, 1, seq, mission_type)
                out.append(self.wait("MISSION_ITEM", lambda m, s=seq: m.seq == s))
            else:
                self.mav.mission_request_int_send(self.sysid, 1, seq, mission_type)
                out.append(self.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s))
        self.mav.mission_ack_send(self.sysid, 1, 0, mission_type)
        return out

    def close(self) -> None:
        self.conn.close()


def item_with_target(it, sysid: int):
    return mavlink.MAVLink_mission_item_int_message(
        sysid, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3,
        it.param4, it.x, it.y, it.z, it.mission_type)


def item_to_float(it, sysid: int):
    return mavlink.MAVLink_mission_item_message(
        sysid, 1, it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3,
        it.param4, it.x * 1e-7, it.y * 1e-7, it.z, it.mission_type)


def mission_item(seq: int, command: int, lat: float = 0.0, lon: float = 0.0, alt: float = 0.0,
                 p1: float = 0.0, p2: float = 0.0, p3: float = 0.0, p4: float = 0.0,
                 frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, current: int = 0):
    """A MISSION_ITEM_INT (targets filled in at send time)."""
    return mavlink.MAVLink_mission_item_int_message(0, 0, seq, frame, command, current, 1, p1, p2, p3, p4,
                                                    int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0)


def zigzag_mission(flavour: str, home=HOME, n_waypoints: int = 47, leg_m: float = 1000.0,
                   width_m: float = 500.0, alt: float = 120.0, last: int = mavlink.MAV_CMD_NAV_LOITER_UNLIM):
    """[home (ardupilot)] + TAKEOFF + waypoints zig-zagging north + a final loiter/RTL item."""
    frame = LocalFrame(*home[:3])
    items = []
    if flavour == "ardupilot":
        items.append(mission_item(0, mavlink.MAV_CMD_NAV_WAYPOINT, home[0], home[1], home[2],
                                  frame=mavlink.MAV_FRAME_GLOBAL))
    items.append(mission_item(len(items), mavlink.MAV_CMD_NAV_TAKEOFF, home[0], home[1], 60.0, p1=10.0,
                              current=1 if flavour == "px4" else 0))
    wps = []
    for k in range(n_waypoints):
        n = 1500.0 + k * leg_m
        e = width_m if k % 2 else -width_m
        lat, lon, _ = frame.ned_to_geodetic(n, e, 0.0)
        wps.append((n, e))
        items.append(mission_item(len(items), mavlink.MAV_CMD_NAV_WAYPOINT, lat, lon, alt + 10 * (k % 3)))
    n, e = wps[-1]
    lat, lon, _ = frame.ned_to_geodetic(n + 1500, 0.0, 0.0)
    items.append(mission_item(len(items), last, lat, lon, alt))
    return items, wps


def same_item(a, b) -> bool:
    return (a.seq, a.frame, a.command, a.autocontinue, a.x, a.y) == (b.seq, b.frame, b.command, b.autocontinue, b.x, b.y) \
        and all(math.isclose(getattr(a, f), getattr(b, f), rel_tol=1e-6, abs_tol=1e-6)
                for f in ("param1", "param2", "param3", "param4", "z"))




def write_waypoints(path, items) -> None:
    """QGC WPL 110 file from MISSION_ITEM_INT-like items."""
    lines = ["QGC WPL 110"]
    for it in items:
        lines.append("\t".join([str(it.seq), str(it.current), str(it.frame), str(it.command),
                                *(f"{p:.8f}" for p in (it.param1, it.param2, it.param3, it.param4)),
                                f"{it.x * 1e-7:.8f}", f"{it.y * 1e-7:.8f}", f"{it.z:.6f}", str(it.autocontinue)]))
    path.write_text("\n".join(lines) + "\n")


def read_waypoints(path) -> list[list[float]]:
    rows = path.read_text().split("\n")
    assert rows[0].startswith("QGC WPL 110"), rows[0]
    return [[float(x) for x in r.split("\t")] for r in rows[1:] if r.strip()]


def run_mavproxy(port: int, cmd: str, until: str, cwd, timeout_s: float = 40.0) -> str:
    """Run MAVProxy non-interactively against a vehicle until a line containing ``until``; returns output."""
    import re
    import subprocess
    import sys
    from pathlib import Path
    exe = Path(sys.executable).with_name("mavproxy.py")
    args = [sys.executable, str(exe), f"--master=udpout:127.0.0.1:{port}", "--target-system=1",
            "--target-component=1", "--non-interactive", "--cmd", cmd]
    proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            text=True, bufsize=1)
    out: list[str] = []
    import threading
    found = threading.Event()

    def reader():
        for line in proc.stdout:
            out.append(line)
            if re.search(until, line):
                found.set()
        found.set()
    th = threading.Thread(target=reader, daemon=True)
    th.start()
    ok = found.wait(timeout_s)
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    text = "".join(out)
    assert ok and re.search(until, text), f"MAVProxy never printed {until!r}:\n{text[-3000:]}"
    return text
