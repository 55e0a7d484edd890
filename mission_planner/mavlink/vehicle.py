"""One vehicle seen through one pymavlink connection: telemetry cache, commands and modes.

This is the one place for the command exchange (COMMAND_LONG / COMMAND_INT -> COMMAND_ACK with
bounded retries), mode changes (confirmed from the HEARTBEAT's custom_mode, never from the ACK
alone: PX4 at high speed-up was measured to drop ACKs while changing mode) and setpoint output.

Timeouts are given in *sim seconds* and waited as ``sim / speedup`` wall seconds: the caller
states the speed-up it runs at (1 for a real aircraft), so nothing here assumes real time.

The client-side mode table below is our knowledge of the two autopilot families (the same
numbers MAVSDK and MAVProxy send); it is deliberately not shared with ``sitl_sim`` so that the
simulator's table and ours check each other.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink import mavutil

from ..errors import LinkError, VehicleError
from ..frames import LocalFrame, ned_to_enu, ned_yaw_to_enu_azimuth

__all__ = ["MODES", "Telemetry", "Vehicle", "flavour_of", "flavour_of_autopilot", "TYPE_MASK_POS_VEL", "TYPE_MASK_POS"]

mavlink = mavutil.mavlink

#: mode name -> PX4 (main, sub) / ArduPlane custom mode number
MODES: dict[str, dict[str, tuple[int, int] | int]] = {
    "px4": {"mission": (4, 4), "offboard": (6, 0), "loiter": (4, 3), "rtl": (4, 5), "takeoff": (4, 2)},
    "ardupilot": {"mission": 10, "offboard": 15, "loiter": 12, "rtl": 11, "takeoff": 13},
}

# SET_POSITION_TARGET_GLOBAL_INT type_mask: ignore acceleration (bits 6-8), yaw (10), yaw rate (11);
# position + velocity -> 0b110111000000 = 3520; position only additionally ignores velocity (3-5).
TYPE_MASK_POS_VEL = 0b0000_1101_1100_0000
TYPE_MASK_POS = TYPE_MASK_POS_VEL | 0b0000_0000_0011_1000


def flavour_of_autopilot(autopilot: int) -> str:
    """HEARTBEAT.autopilot -> 'ardupilot' for MAV_AUTOPILOT_ARDUPILOTMEGA, else 'px4' (PX4 and
    generic autopilots): the one place that decides mode numbers and mission layout."""
    return "ardupilot" if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"


def flavour_of(heartbeat) -> str:
    """The flavour of the autopilot that sent ``heartbeat``."""
    return flavour_of_autopilot(heartbeat.autopilot)


def _mode_matches(flavour: str, custom_mode: int, target: tuple[int, int] | int) -> bool:
    if flavour == "px4":
        main, sub = target  # type: ignore[misc]
        cm_main, cm_sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return cm_main == main and (sub == 0 or cm_sub == sub)
    return custom_mode == target


@dataclass
class Telemetry:
    """Latest state of one vehicle, as its own messages report it."""

    lla: np.ndarray | None = None          # lat deg, lon deg, alt m (AMSL)
    relative_alt: float = 0.0
    vel_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0                       # NED, clockwise from north
    time_boot_ms: int = 0                  # the vehicle's clock (sim time in a SITL)
    custom_mode: int = 0
    armed: bool = False
    mission_current: int = -1
    reached: list[int] = field(default_factory=list)
    statustext: list[str] = field(default_factory=list)
    last_position_wall: float = 0.0
    last_position_clock_s: float = 0.0     # the observer's clock when the last position arrived


class Vehicle:
    """Telemetry and commands for the vehicle ``sysid`` on a pymavlink connection.

    ``clock`` is the observer's notion of sim time in seconds (for stamping arrivals); by default
    the vehicle's own ``time_boot_ms``.
    """

    def __init__(self, conn, sysid: int, compid: int = 1, *, speedup: float = 1.0,
                 flavour: str | None = None, on_message: Callable | None = None) -> None:
        self.conn = conn
        self.sysid, self.compid = sysid, compid
        self.speedup = max(float(speedup), 1e-6)
        self.flavour = flavour
        self.tm = Telemetry()
        self.on_message = on_message
        self.clock: Callable[[], float] = lambda: self.tm.time_boot_ms / 1000.0

    # ------------------------------------------------------------------ receiving
    def handle(self, msg) -> None:
        """Update the cache from one message (ignores other systems' messages)."""
        if msg.get_srcSystem() != self.sysid:
            return
        t = msg.get_type()
        tm = self.tm
        if t == "GLOBAL_POSITION_INT":
            tm.lla = np.array([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3])
            tm.relative_alt = msg.relative_alt * 1e-3
            tm.vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01
            tm.time_boot_ms = max(tm.time_boot_ms, msg.time_boot_ms)
            tm.last_position_wall = time.monotonic()
            tm.last_position_clock_s = self.clock()
        elif t == "ATTITUDE":
            tm.roll, tm.pitch, tm.yaw = msg.roll, msg.pitch, msg.yaw
            tm.time_boot_ms = max(tm.time_boot_ms, msg.time_boot_ms)
        elif t == "HEARTBEAT":
            if msg.get_srcComponent() != self.compid and self.flavour is not None:
                return
            if self.flavour is None:
                self.flavour = flavour_of(msg)
            tm.custom_mode = msg.custom_mode
            tm.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "MISSION_CURRENT":
            tm.mission_current = msg.seq
        elif t == "MISSION_ITEM_REACHED":
            if not tm.reached or tm.reached[-1] != msg.seq:
                tm.reached.append(msg.seq)
        elif t == "STATUSTEXT":
            tm.statustext.append(msg.text)
            del tm.statustext[:-50]
        if self.on_message is not None:
            self.on_message(msg)

    def pump(self, timeout_s: float = 0.0) -> int:
        """Handle every message waiting (or arriving within ``timeout_s`` wall seconds)."""
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is not None:
                n += 1
                if msg.get_type() != "BAD_DATA":
                    self.handle(msg)
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return n
            self.conn.select(left)

    def wait(self, predicate: Callable[[], bool], timeout_sim_s: float, what: str,
             error: type[Exception] = LinkError, poke: Callable[[], None] | None = None,
             poke_every_sim_s: float = 1.0) -> None:
        """Pump until ``predicate()``; ``poke()`` is re-sent every ``poke_every_sim_s``."""
        start = time.monotonic()
        wall_timeout = timeout_sim_s / self.speedup
        next_poke = start
        while not predicate():
            now = time.monotonic()
            if now - start > wall_timeout:
                raise error(f"vehicle {self.sysid}: timed out after {timeout_sim_s:g} sim-s waiting for {what}")
            if poke is not None and now >= next_poke:
                poke()
                next_poke = now + poke_every_sim_s / self.speedup
            self.pump(min(0.02, wall_timeout))

    def wait_position(self, timeout_sim_s: float = 30.0) -> None:
        """Wait for the first GLOBAL_POSITION_INT (and the heartbeat that tells the flavour)."""
        self.wait(lambda: self.tm.lla is not None and self.flavour is not None, timeout_sim_s,
                  "HEARTBEAT and GLOBAL_POSITION_INT")

    # ------------------------------------------------------------------ state in ENU
    def position_enu(self, frame: LocalFrame) -> np.ndarray:
        return frame.to_enu(self.tm.lla)

    def velocity_enu(self) -> np.ndarray:
        return ned_to_enu(self.tm.vel_ned)

    def azimuth_enu(self) -> float:
        return float(ned_yaw_to_enu_azimuth(self.tm.yaw))

    # ------------------------------------------------------------------ commands
    def command(self, command: int, params: tuple[float, ...] = (), *, as_int: bool = False,
                frame: int = mavlink.MAV_FRAME_GLOBAL_INT, x: int = 0, y: int = 0, z: float = 0.0,
                timeout_sim_s: float = 5.0, retries: int = 3, check: bool = True) -> int:
        """Send COMMAND_LONG (or COMMAND_INT) and wait for its COMMAND_ACK; returns the result.

        Resent up to ``retries`` times on silence (COMMAND_LONG with a rising confirmation);
        ``check`` turns a non-ACCEPTED result into a ``VehicleError``.
        """
        p = list(params) + [0.0] * (7 - len(params))
        acks: list[int] = []

        def on_ack(msg) -> None:
            if msg.get_type() == "COMMAND_ACK" and msg.command == command and msg.get_srcSystem() == self.sysid:
                if msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    acks.append(msg.result)

        previous = self.on_message
        self.on_message = (lambda m: (on_ack(m), previous(m))) if previous else on_ack
        attempt = [0]

        def send() -> None:
            if attempt[0] > retries:
                return
            if as_int:
                self.conn.mav.command_int_send(self.sysid, self.compid, frame, command, 0, 0,
                                               p[0], p[1], p[2], p[3], x, y, z)
            else:
                self.conn.mav.command_long_send(self.sysid, self.compid, command, attempt[0],
                                                *p[:7])
            attempt[0] += 1

        try:
            self.wait(lambda: bool(acks), timeout_sim_s * (retries + 1),
                      f"COMMAND_ACK for {_cmd_name(command)}", poke=send,
                      poke_every_sim_s=timeout_sim_s)
        finally:
            self.on_message = previous
        result = acks[0]
        if check and result != mavlink.MAV_RESULT_ACCEPTED:
            raise VehicleError(f"vehicle {self.sysid} refused {_cmd_name(command)}: "
                               f"{mavlink.enums['MAV_RESULT'][result].name if result in mavlink.enums['MAV_RESULT'] else result}")
        return result

    def set_mode(self, name: str, timeout_sim_s: float = 10.0) -> None:
        """Switch to ``name`` ('mission', 'offboard', 'loiter', 'rtl') and confirm by HEARTBEAT."""
        if self.flavour is None:
            self.wait(lambda: self.flavour is not None, timeout_sim_s, "HEARTBEAT")
        target = MODES[self.flavour][name]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.flavour == "px4":
            main, sub = target  # type: ignore[misc]
            params = (base, main, sub)
        else:
            params = (base, target, 0)
        self.command(mavlink.MAV_CMD_DO_SET_MODE, params, check=False, timeout_sim_s=2.0)
        self.wait(lambda: _mode_matches(self.flavour, self.tm.custom_mode, target), timeout_sim_s,
                  f"mode {name} in HEARTBEAT", error=VehicleError)

    def in_mode(self, name: str) -> bool:
        return self.flavour is not None and _mode_matches(self.flavour, self.tm.custom_mode,
                                                          MODES[self.flavour][name])

    def arm(self, timeout_sim_s: float = 10.0) -> None:
        """Arm and confirm by HEARTBEAT."""
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
        self.wait(lambda: self.tm.armed, timeout_sim_s, "armed in HEARTBEAT", error=VehicleError)

    def home_alt(self) -> float:
        """Home altitude AMSL (m), from GLOBAL_POSITION_INT's alt - relative_alt."""
        return float(self.tm.lla[2] - self.tm.relative_alt) if self.tm.lla is not None else 0.0

    def takeoff(self, alt_rel_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``alt_rel_m`` above home (PX4 reads param7 as AMSL, ArduPilot as relative)."""
        alt = self.home_alt() + alt_rel_m if self.flavour == "px4" else alt_rel_m
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, alt))

    def start_mission(self) -> None:
        """AUTO / MISSION mode, then MISSION_START (ArduPilot needs it; PX4 accepts it)."""
        self.set_mode("mission")
        self.command(mavlink.MAV_CMD_MISSION_START, (0, 0))

    def send_position_target(self, lla: np.ndarray, vel_ned: np.ndarray | None) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, relative-alt frame; velocity feed-forward if given."""
        mask = TYPE_MASK_POS if vel_ned is None else TYPE_MASK_POS_VEL
        v = np.zeros(3) if vel_ned is None else vel_ned
        home_alt = self.home_alt()
        self.conn.mav.set_position_target_global_int_send(
            self.tm.time_boot_ms, self.sysid, self.compid,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            int(round(lla[0] * 1e7)), int(round(lla[1] * 1e7)), float(lla[2] - home_alt),
            float(v[0]), float(v[1]), float(v[2]), 0, 0, 0, 0, 0)

    def reposition(self, lla: np.ndarray, *, ack: bool = False, radius_m: float = 0.0,
                   clockwise: bool | None = None) -> None:
        """COMMAND_INT DO_REPOSITION to a point (ArduPlane's GUIDED target; PX4's goto/hold).

        ``radius_m`` (0: the vehicle's default) and ``clockwise`` (None: the vehicle's default)
        set the loiter circle as the MAVLink spec has it for planes: param3 radius, param4
        (yaw) 0 = clockwise, 1 = counter-clockwise.
        """
        home_alt = self.home_alt()
        x, y = int(round(lla[0] * 1e7)), int(round(lla[1] * 1e7))
        direction = math.nan if clockwise is None else (0.0 if clockwise else 1.0)
        params = (-1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, float(radius_m), direction)
        if ack:
            self.command(mavlink.MAV_CMD_DO_REPOSITION, params, as_int=True,
                         frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=x, y=y, z=float(lla[2] - home_alt))
        else:
            self.conn.mav.command_int_send(self.sysid, self.compid, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                           mavlink.MAV_CMD_DO_REPOSITION, 0, 0, *params, x, y,
                                           float(lla[2] - home_alt))

    def change_speed(self, airspeed: float) -> None:
        """COMMAND_INT GUIDED_CHANGE_SPEED (airspeed, no slew limit), fire and forget."""
        self.conn.mav.command_int_send(self.sysid, self.compid, mavlink.MAV_FRAME_GLOBAL_INT,
                                       mavlink.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 0,
                                       float(mavlink.SPEED_TYPE_AIRSPEED), float(airspeed), 0.0, 0.0, 0, 0, 0.0)


def _cmd_name(command: int) -> str:
    e = mavlink.enums["MAV_CMD"].get(command)
    return e.name if e is not None else str(command)
