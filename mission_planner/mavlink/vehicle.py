"""One vehicle seen through one pymavlink connection: telemetry cache, commands and modes.

This is the one place for the command exchange (COMMAND_LONG / COMMAND_INT -> COMMAND_ACK with
bounded retries), mode changes (confirmed from the HEARTBEAT's custom_mode, never from the ACK
alone: PX4 at high speed-up was measured to drop ACKs while changing mode) and setpoint output.

Timeouts are given in *sim seconds* and waited as ``sim / speedup`` wall seconds: the caller
states the speed-up it runs at (1 for a real aircraft), so nothing here assumes real time.

What differs between autopilot families (mode numbers, takeoff, guidance) is asked of the
vehicle's ``autopilots.Autopilot``, chosen from its HEARTBEAT (or given).
"""
from __future__ import annotations

import math
import operator
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink import mavutil

from ..autopilots import Autopilot, by_name, for_autopilot_id, for_heartbeat
from ..errors import LinkError, VehicleError
from ..frames import LocalFrame, body_rates_to_enu_turn_rate, ned_to_enu, ned_yaw_to_enu_azimuth_float

__all__ = ["Telemetry", "Vehicle", "FAST_IDS", "send_fast", "flavour_of", "flavour_of_autopilot", "TYPE_MASK_POS_VEL", "TYPE_MASK_POS"]

mavlink = mavutil.mavlink

# SET_POSITION_TARGET_GLOBAL_INT type_mask: ignore acceleration (bits 6-8), yaw (10), yaw rate (11);
# position + velocity -> 0b110111000000 = 3520; position only additionally ignores velocity (3-5).
TYPE_MASK_POS_VEL = 0b0000_1101_1100_0000
TYPE_MASK_POS = TYPE_MASK_POS_VEL | 0b0000_0000_0011_1000

#: ``pump`` drains what is waiting, but under a flood returns this long (wall s) past its deadline
FLOOD_SLICE_S = 0.2


def flavour_of_autopilot(autopilot: int) -> str:
    """HEARTBEAT.autopilot -> the name of its family ('ardupilot' | 'px4')."""
    return for_autopilot_id(autopilot).name


def flavour_of(heartbeat) -> str:
    """The family name of the autopilot that sent ``heartbeat``."""
    return for_heartbeat(heartbeat).name


@dataclass
class Telemetry:
    """Latest state of one vehicle, as its own messages report it."""

    #: lat deg, lon deg, alt m (AMSL) as floats (``lla``: the same as an array)
    lla_f: tuple[float, float, float] | None = None
    relative_alt: float = 0.0
    #: north, east, down m/s as floats (``vel_ned``: the same as an array)
    vel_f: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0                       # NED, clockwise from north
    body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0)   # ATTITUDE rollspeed, pitchspeed, yawspeed
    time_boot_ms: int = 0                  # the vehicle's clock (sim time in a SITL)
    custom_mode: int = 0
    armed: bool = False
    fix_type: int = 0                      # GPS_RAW_INT.fix_type (3 = 3D fix)
    home: np.ndarray | None = None         # HOME_POSITION lat deg, lon deg, alt m (AMSL)
    airspeed: float = 0.0                  # VFR_HUD
    params: dict[str, float] = field(default_factory=dict)   # PARAM_VALUE by name (float value)
    mission_current: int = -1
    mission_total: int = -1               # MISSION_CURRENT.total: a change tells a new mission
    reached: list[int] = field(default_factory=list)
    statustext: list[str] = field(default_factory=list)
    last_position_wall: float = 0.0
    last_position_clock_s: float = 0.0     # the observer's clock when the last position arrived
    # the arrays, made when first asked for (most readers take the floats: two arrays per
    # GLOBAL_POSITION_INT cost more than the rest of its cache update); read-only, so that
    # nobody changes them behind the floats' back
    _lla: np.ndarray | None = field(default=None, repr=False, compare=False)
    _vel: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def lla(self) -> np.ndarray | None:
        """lat deg, lon deg, alt m (AMSL); None before the first position."""
        a = self._lla
        if a is None and self.lla_f is not None:
            a = self._lla = np.array(self.lla_f)
            a.flags.writeable = False
        return a

    @lla.setter
    def lla(self, value) -> None:
        self._lla = None
        self.lla_f = None if value is None else tuple(float(x) for x in value)

    @property
    def vel_ned(self) -> np.ndarray:
        """Ground velocity, NED m/s."""
        a = self._vel
        if a is None:
            a = self._vel = np.array(self.vel_f)
            a.flags.writeable = False
        return a

    @vel_ned.setter
    def vel_ned(self, value) -> None:
        self._vel = None
        self.vel_f = tuple(float(x) for x in value)


class Vehicle:
    """Telemetry and commands for the vehicle ``sysid`` on a pymavlink connection.

    ``clock`` is the observer's notion of sim time in seconds (for stamping arrivals); by default
    the vehicle's own ``time_boot_ms``.
    """

    def __init__(self, conn, sysid: int, compid: int = 1, *, speedup: float = 1.0,
                 autopilot: "Autopilot | str | None" = None, on_message: Callable | None = None) -> None:
        self.conn = conn
        self.sysid, self.compid = sysid, compid
        self.speedup = max(float(speedup), 1e-6)
        self.autopilot: Autopilot | None = by_name(autopilot) if autopilot is not None else None
        self.tm = Telemetry()
        self.on_message = on_message
        self.clock: Callable[[], float] = lambda: self.tm.time_boot_ms / 1000.0
        #: message ids this reader has no use for: ``pump`` drops them undecoded (UDP links)
        self.skip_ids: frozenset[int] = frozenset()
        #: ids of ``FAST_IDS`` that ``pump`` unpacks straight into the cache (UDP links, unsigned
        #: frames, while no ``on_message`` listens): no message object, so an override of
        #: ``handle`` does not see them either
        self.fast_ids: frozenset[int] = frozenset()
        #: called after every read inside ``wait`` (None: nothing). In lock-step the simulator's
        #: clock stands until this vehicle's participant answers; a wait for something that takes
        #: sim time (a mode held for a while) needs the hook to answer it, or it never comes
        self.idle: Callable[[], None] | None = None
        #: called with (time_boot_ms, lla, vel_ned) after every GLOBAL_POSITION_INT of this vehicle
        #: has updated the cache, whichever path read it (a recorder that needs every sample, but
        #: no message object, leaves ``fast_ids`` on)
        self.on_position: Callable[[int, np.ndarray, np.ndarray], None] | None = None
        self._udp = type(conn).__name__ == "mavudp" and hasattr(conn, "recv") and hasattr(conn, "mav")

    @property
    def flavour(self) -> str | None:
        """The autopilot family's name (None before the first HEARTBEAT)."""
        return self.autopilot.name if self.autopilot is not None else None

    # ------------------------------------------------------------------ receiving
    def handle(self, msg) -> None:
        """Update the cache from one message (ignores other systems' messages)."""
        if msg.get_srcSystem() != self.sysid:
            return
        t = msg.get_type()
        tm = self.tm
        if t == "GLOBAL_POSITION_INT":
            self._position(msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz)
        elif t == "ATTITUDE":
            self._attitude(msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed,
                           msg.yawspeed)
        elif t == "HEARTBEAT":
            if msg.get_srcComponent() != self.compid and self.autopilot is not None:
                return
            if self.autopilot is None:
                self.autopilot = for_heartbeat(msg)
            tm.custom_mode = msg.custom_mode
            tm.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "GPS_RAW_INT":
            self._gps_raw(msg.fix_type)
        elif t == "HOME_POSITION":
            self._home(msg.latitude, msg.longitude, msg.altitude)
        elif t == "VFR_HUD":
            self._vfr_hud(msg.airspeed)
        elif t == "PARAM_VALUE":
            tm.params[msg.param_id] = float(msg.param_value)
        elif t == "MISSION_CURRENT":
            self._mission_current(msg.seq, msg.total)
        elif t == "MISSION_ITEM_REACHED":
            if not tm.reached or tm.reached[-1] != msg.seq:
                tm.reached.append(msg.seq)
        elif t == "STATUSTEXT":
            tm.statustext.append(msg.text)
            del tm.statustext[:-50]
        if self.on_message is not None:
            self.on_message(msg)

    def _position(self, time_boot_ms: int, lat: int, lon: int, alt: int, relative_alt: int,
                  vx: int, vy: int, vz: int) -> None:
        """The cache's update from GLOBAL_POSITION_INT's fields (as sent: 1e-7 deg, mm, cm/s)."""
        tm = self.tm
        tm.lla_f = (lat * 1e-7, lon * 1e-7, alt * 1e-3)
        tm.relative_alt = relative_alt * 1e-3
        tm.vel_f = (vx * 0.01, vy * 0.01, vz * 0.01)     # == np.array([vx, vy, vz], float) * 0.01
        tm._lla = tm._vel = None
        tm.time_boot_ms = max(tm.time_boot_ms, time_boot_ms)
        tm.last_position_wall = time.monotonic()
        tm.last_position_clock_s = self.clock()
        if self.on_position is not None:
            self.on_position(time_boot_ms, tm.lla, tm.vel_ned)

    def _attitude(self, time_boot_ms: int, roll: float, pitch: float, yaw: float, rollspeed: float,
                  pitchspeed: float, yawspeed: float) -> None:
        """The cache's update from ATTITUDE's fields."""
        tm = self.tm
        tm.roll, tm.pitch, tm.yaw = roll, pitch, yaw
        tm.body_rates = (rollspeed, pitchspeed, yawspeed)
        tm.time_boot_ms = max(tm.time_boot_ms, time_boot_ms)

    def _gps_raw(self, fix_type: int) -> None:
        self.tm.fix_type = fix_type

    def _vfr_hud(self, airspeed: float) -> None:
        self.tm.airspeed = float(airspeed)

    def _home(self, latitude: int, longitude: int, altitude: int) -> None:
        """HOME_POSITION's fields as sent (1e-7 deg, mm)."""
        self.tm.home = np.array([latitude * 1e-7, longitude * 1e-7, altitude * 1e-3])

    def _mission_current(self, seq: int, total: int) -> None:
        tm = self.tm
        tm.mission_current = seq
        tm.mission_total = total

    def pump(self, timeout_s: float = 0.0) -> int:
        """Handle the messages waiting (or arriving within ``timeout_s`` wall seconds); under a
        flood it returns after ``timeout_s`` with messages still waiting.

        On a UDP link whole datagrams are read and split into frames here (``_pump_udp``):
        pymavlink's own path costs a system call and its bookkeeping per message, and frames
        whose id is in ``skip_ids`` are not decoded at all."""
        if self._udp:
            return self._pump_udp(timeout_s)
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is not None:
                n += 1
                if msg.get_type() != "BAD_DATA":
                    self.handle(msg)
                # a real autopilot at a speed-up streams thousands of messages a wall second:
                # return now and then so that a caller's predicate is checked under a flood
                if n % 200 == 0 and time.monotonic() >= deadline + FLOOD_SLICE_S:
                    return n
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return n
            self.conn.select(left)

    def _pump_udp(self, timeout_s: float) -> int:
        """``pump`` for a UDP link: a datagram at a time (``_datagram``)."""
        conn = self.conn
        datagram = self._datagram
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            data = conn.recv()
            if not data:
                left = deadline - time.monotonic()
                if left <= 0:
                    return n
                conn.select(left)
                continue
            n += datagram(data)
            if n >= 200 and time.monotonic() >= deadline + FLOOD_SLICE_S:
                return n

    def pump_datagram(self) -> int:
        """Read and handle at most one datagram (a UDP link; any other link: ``pump()``): the
        number of messages handled, -1 when nothing was waiting. For a reader that knows from
        ``select`` which sockets are readable: it needs no read that finds a socket empty."""
        if not self._udp:
            return self.pump()
        data = self.conn.recv()
        if not data:
            return -1
        return self._datagram(data)

    def _datagram(self, data: bytes) -> int:
        """One datagram, cut into its frames by their headers (MAVLink 2: length byte 1, signed
        flag in byte 2, message id in bytes 7-9; MAVLink 1: length byte 1, id byte 5); only
        frames not in ``skip_ids`` go through pymavlink's ``decode`` (CRC, signature, unpack),
        ``fast_ids`` past it, unpacked straight into the cache. Whatever does not cut cleanly -- a frame split
        over datagrams, garbage -- goes through pymavlink's stream parser, which keeps the
        partial frame for the next datagram. Returns the number of messages handled."""
        conn = self.conn
        mav = conn.mav
        skip = self.skip_ids
        fast = self.fast_ids if _mcrf4xx is not None and mav.signing.secret_key is None else ()
        n = 0
        if conn.first_byte:
            conn.auto_mavlink_version(data)
        i, size = 0, len(data)
        if mav.buf_len() == 0:
            while i < size:
                stx = data[i]
                if stx == 0xFD and i + 10 <= size and not data[i + 2] & 0xFE:
                    end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
                    mid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
                elif stx == 0xFE and i + 6 <= size:
                    end = i + 8 + data[i + 1]
                    mid = data[i + 5]
                else:
                    break
                if end > size:
                    break
                if mid in skip:
                    pass
                elif mid in fast and self.on_message is None and not (stx == 0xFD and data[i + 2]):
                    # straight into the cache, checked as pymavlink's decode checks a frame (CRC
                    # with the message's extra byte; MAVLink 2's trailing zero bytes restored),
                    # else dropped as that would be; inline: every position and attitude passes here
                    n += 1
                    v2 = stx == 0xFD
                    if data[i + 5 if v2 else i + 3] == self.sysid:       # handle() keeps its own system's
                        unpacker, fsize, extra, fields, apply = _FAST[mid]
                        if _mcrf4xx(extra, _mcrf4xx(data[i + 1:end - 2], 0xFFFF)) == data[end - 2] | data[end - 1] << 8:
                            start = i + 10 if v2 else i + 6
                            if end - 2 - start >= fsize:
                                t = unpacker.unpack_from(data, start)
                            else:
                                t = unpacker.unpack(data[start:end - 2] + bytes(fsize - (end - 2 - start)))
                            apply(self, *(t[:fields] if type(fields) is int else [t[k] for k in fields]))
                else:
                    try:
                        msg = mav.decode(bytearray(data[i:end]))
                    except Exception:       # bad CRC or signature: as pymavlink's BAD_DATA
                        msg = None
                    n += 1
                    if msg is not None:
                        self.handle(msg)
                i = end
        if i < size:
            for msg in mav.parse_buffer(data[i:]) or ():
                n += 1
                if msg.get_type() != "BAD_DATA" and msg.get_msgId() not in skip:
                    self.handle(msg)
        return n

    def wait(self, predicate: Callable[[], bool], timeout_sim_s: float, what: str,
             error: type[Exception] = LinkError, poke: Callable[[], None] | None = None,
             poke_every_sim_s: float = 1.0) -> None:
        """Pump until ``predicate()``; ``poke()`` is re-sent every ``poke_every_sim_s``.

        The timeout is in sim time by ``clock`` (the vehicle's own clock unless set) and at least
        the nominal ``timeout_sim_s / speedup`` wall seconds: a real autopilot's speed-up is less
        than nominal on a loaded machine, and buffered telemetry runs the clock ahead. A silent
        link stops that clock, so a wall-clock guard ends the wait as well: twice the nominal
        time (+2 s) *without the clock moving*. A vehicle slowed by a loaded machine still moves
        its clock and is judged by it; only silence trips the guard. ``idle`` (if set) runs after
        every read.
        """
        # telemetry buffered while nobody read this link first: it is older than the wait
        drain_until = time.monotonic() + 0.5
        while self.pump() >= 200 and time.monotonic() < drain_until:
            pass
        start = time.monotonic()
        sim0 = self.clock()
        nominal = timeout_sim_s / self.speedup
        wall_timeout = 2.0 * nominal + 2.0
        next_poke, next_poke_sim = start, sim0
        moved_at, last_sim = start, sim0
        while not predicate():
            now, sim = time.monotonic(), self.clock()
            if sim != last_sim:
                moved_at, last_sim = now, sim
            # both clocks: a backlog of buffered telemetry advances the vehicle's clock faster
            # than time passes, a vehicle slower than its nominal speed-up the other way
            if (sim - sim0 > timeout_sim_s and now - start > nominal) or now - moved_at > wall_timeout:
                raise error(f"vehicle {self.sysid}: timed out after {timeout_sim_s:g} sim-s waiting for {what}")
            # with an ``idle`` hook (lock-step) the clock moves only when we answer: pokes by sim
            # time alone, so that they land at the same instants on every run
            if poke is not None and (sim >= next_poke_sim or (self.idle is None and now >= next_poke)):
                poke()
                next_poke = now + 2.0 * poke_every_sim_s / self.speedup
                next_poke_sim = sim + poke_every_sim_s
            # read what is there (a batched write goes out first), then wait for the next
            # datagram -- not ``pump(0.02)``, which reads on for the whole 0.02 s: an answer that
            # came at once (an ACK, a PARAM_VALUE; in lock-step every one does) cost 20 ms
            self.pump()
            if not predicate() and self.conn.select(min(0.02, wall_timeout)):
                self.pump()
            if self.idle is not None:
                self.idle()

    def wait_position(self, timeout_sim_s: float = 30.0) -> None:
        """Wait for the first GLOBAL_POSITION_INT (and the heartbeat that tells the family)."""
        self.wait(lambda: self.tm.lla is not None and self.autopilot is not None, timeout_sim_s,
                  "HEARTBEAT and GLOBAL_POSITION_INT")

    def position_valid(self) -> bool:
        """A 3D GPS fix, a home position and a position report: before that a real autopilot's
        GLOBAL_POSITION_INT is not to be built on (real ArduPlane reads 0,0 until then)."""
        tm = self.tm
        return tm.lla_f is not None and tm.fix_type >= 3 and tm.home is not None \
            and self.autopilot is not None and (tm.lla_f[0], tm.lla_f[1]) != (0.0, 0.0)

    def wait_valid_position(self, timeout_sim_s: float = 120.0) -> None:
        """Wait for ``position_valid`` (asks for GPS_RAW_INT and HOME_POSITION meanwhile)."""
        def poke() -> None:
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
                self.conn.mav.command_long_send(self.sysid, self.compid, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                0, msg_id, 0, 0, 0, 0, 0, 0)
        self.wait(self.position_valid, timeout_sim_s, "a 3D GPS fix and a home position",
                  poke=poke, poke_every_sim_s=2.0)

    # ------------------------------------------------------------------ state in ENU
    def position_enu(self, frame: LocalFrame) -> np.ndarray:
        return frame.to_enu(self.tm.lla)

    def velocity_enu(self) -> np.ndarray:
        return ned_to_enu(self.tm.vel_ned)

    def enu_state(self, frame: LocalFrame) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(``position_enu``, ``velocity_enu``) as plain floats: the same numbers, no arrays (the
        follower reads four vehicles' every tick)."""
        tm = self.tm
        n, e, d = tm.vel_f
        return frame.point_to_enu(*tm.lla_f), (e, n, -d)

    def azimuth_enu(self) -> float:
        return ned_yaw_to_enu_azimuth_float(float(self.tm.yaw))

    def turn_rate_enu(self) -> float:
        """Azimuth rate (rad/s, counter-clockwise positive) from ATTITUDE."""
        tm = self.tm
        return body_rates_to_enu_turn_rate(tm.roll, tm.pitch, tm.body_rates[1], tm.body_rates[2])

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
            raise VehicleError(f"vehicle {self.sysid} refused {_cmd_name(command)}: {_result_name(result)}")
        return result

    def streams_off(self, msg_ids) -> None:
        """Ask the vehicle to stop streaming these messages to this link (SET_MESSAGE_INTERVAL
        -1: per MAVLink instance on PX4, per channel on ArduPilot, per client address in
        sitl_sim). No ACK awaited: a refused request only costs the parsing of what still comes."""
        streams_off(self.conn, self.sysid, self.compid, msg_ids)

    def _need_autopilot(self, timeout_sim_s: float) -> Autopilot:
        if self.autopilot is None:
            self.wait(lambda: self.autopilot is not None, timeout_sim_s, "HEARTBEAT")
        return self.autopilot  # type: ignore[return-value]

    def set_mode(self, name: str, timeout_sim_s: float = 10.0) -> None:
        """Switch to ``name`` ('mission', 'offboard', 'loiter', 'rtl', 'takeoff') and confirm by
        HEARTBEAT (the family's own numbers)."""
        ap = self._need_autopilot(timeout_sim_s)
        self.command(mavlink.MAV_CMD_DO_SET_MODE, ap.set_mode_params(name), check=False, timeout_sim_s=2.0)
        self.wait(lambda: ap.in_mode(self.tm.custom_mode, name), timeout_sim_s,
                  f"mode {name} in HEARTBEAT", error=VehicleError)

    def request_mode(self, name: str) -> None:
        """DO_SET_MODE for ``name`` without waiting for anything: the caller watches ``in_mode``
        (PX4 leaves OFFBOARD again if a wait interrupts the setpoint stream)."""
        ap = self.autopilot
        if ap is None:
            return
        self.conn.mav.command_long_send(self.sysid, self.compid, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                        *ap.set_mode_params(name), 0, 0, 0, 0)

    def in_mode(self, name: str) -> bool:
        return self.autopilot is not None and self.autopilot.in_mode(self.tm.custom_mode, name)

    def arm(self, timeout_sim_s: float = 10.0, retry_sim_s: float = 0.0) -> None:
        """Arm and confirm by HEARTBEAT; a refusal is retried every sim second for ``retry_sim_s``
        (a real autopilot refuses while its preflight checks settle)."""
        start = self.clock()
        while True:
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), check=False)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                break
            if self.clock() - start >= retry_sim_s:
                raise VehicleError(f"vehicle {self.sysid} refused arming: {_result_name(result)}"
                                   + (f" ({self.tm.statustext[-1]})" if self.tm.statustext else ""))
            t = self.clock()
            self.wait(lambda: self.clock() - t >= 1.0, 5.0, "a sim second")
        self.wait(lambda: self.tm.armed, timeout_sim_s, "armed in HEARTBEAT", error=VehicleError)

    # ------------------------------------------------------------------ parameters
    def get_param(self, name: str, timeout_sim_s: float = 3.0) -> float | None:
        """A parameter's value as the vehicle reports it (float), None if it does not answer."""
        self.tm.params.pop(name, None)
        try:
            self.wait(lambda: name in self.tm.params, timeout_sim_s, f"PARAM_VALUE {name}",
                      poke=lambda: self.conn.mav.param_request_read_send(self.sysid, self.compid,
                                                                          name.encode(), -1),
                      poke_every_sim_s=1.0)
        except LinkError:
            return None
        return self.tm.params[name]

    def set_param(self, name: str, value: float, *, confirm: bool = True, timeout_sim_s: float = 3.0) -> None:
        """PARAM_SET of a float parameter; with ``confirm`` wait for the PARAM_VALUE echo
        (VehicleError when it does not come or holds another value)."""
        def send() -> None:
            self.conn.mav.param_set_send(self.sysid, self.compid, name.encode(), float(value),
                                         mavlink.MAV_PARAM_TYPE_REAL32)
        if not confirm:
            send()
            return
        self.tm.params.pop(name, None)
        self.wait(lambda: name in self.tm.params, timeout_sim_s, f"PARAM_VALUE {name}", error=VehicleError,
                  poke=send, poke_every_sim_s=1.0)
        got = self.tm.params[name]
        if abs(got - value) > 1e-3 * max(1.0, abs(value)) and abs(round(value) - got) > 1e-6:
            raise VehicleError(f"vehicle {self.sysid} holds {name} = {got:g} after setting {value:g}")

    def home_alt(self) -> float:
        """Home altitude AMSL (m), from GLOBAL_POSITION_INT's alt - relative_alt."""
        lla = self.tm.lla_f
        return float(lla[2] - self.tm.relative_alt) if lla is not None else 0.0

    def takeoff(self, alt_rel_m: float) -> None:
        """Arm and climb out to ``alt_rel_m`` above home, the way the vehicle's family does it."""
        self._need_autopilot(10.0).takeoff(self, alt_rel_m)

    def start_mission(self) -> None:
        """AUTO / MISSION mode, then MISSION_START (ArduPilot needs it; PX4 accepts it)."""
        self.set_mode("mission")
        self.command(mavlink.MAV_CMD_MISSION_START, (0, 0))

    def set_mission_current(self, seq: int) -> None:
        """MISSION_SET_CURRENT, fire and forget: the caller watches MISSION_CURRENT (ArduPlane
        and PX4 both jump to item ``seq`` in AUTO; docs/real-autopilots/missions.md)."""
        self.conn.mav.mission_set_current_send(self.sysid, self.compid, int(seq))

    def send_position_target(self, lla: np.ndarray, vel_ned: np.ndarray | None) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, relative-alt frame; velocity feed-forward if given."""
        mask = TYPE_MASK_POS if vel_ned is None else TYPE_MASK_POS_VEL
        v = np.zeros(3) if vel_ned is None else vel_ned
        home_alt = self.home_alt()
        send_fast(self.conn.mav, mavlink.MAVLink_set_position_target_global_int_message,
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
        x, y = int(round(lla[0] * 1e7)), int(round(lla[1] * 1e7))
        direction = math.nan if clockwise is None else (0.0 if clockwise else 1.0)
        params = (-1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, float(radius_m), direction)
        if self.autopilot is not None and self.autopilot.reposition_alt_amsl:
            frame, z = mavlink.MAV_FRAME_GLOBAL_INT, float(lla[2])       # the family reads it as AMSL
        else:
            frame, z = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, float(lla[2] - self.home_alt())
        if ack:
            self.command(mavlink.MAV_CMD_DO_REPOSITION, params, as_int=True, frame=frame, x=x, y=y, z=z)
        else:
            self.conn.mav.command_int_send(self.sysid, self.compid, frame, mavlink.MAV_CMD_DO_REPOSITION, 0, 0,
                                           *params, x, y, z)

    def change_speed(self, airspeed: float) -> None:
        """COMMAND_INT GUIDED_CHANGE_SPEED (airspeed, no slew limit), fire and forget."""
        self.conn.mav.command_int_send(self.sysid, self.compid, mavlink.MAV_FRAME_GLOBAL_INT,
                                       mavlink.MAV_CMD_GUIDED_CHANGE_SPEED, 0, 0,
                                       float(mavlink.SPEED_TYPE_AIRSPEED), float(airspeed), 0.0, 0.0, 0, 0, 0.0)


def streams_off(conn, sysid: int, compid: int, msg_ids) -> None:
    """SET_MESSAGE_INTERVAL(-1) for each of ``msg_ids`` on a pymavlink connection, no ACK awaited
    (see ``Vehicle.streams_off``)."""
    for msg_id in msg_ids:
        conn.mav.command_long_send(sysid, compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   msg_id, -1, 0, 0, 0, 0, 0)


def _result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name if e is not None else str(result)


def _cmd_name(command: int) -> str:
    e = mavlink.enums["MAV_CMD"].get(command)
    return e.name if e is not None else str(command)


def _fast_entry(msg_class, names: tuple[str, ...], apply) -> tuple:
    """(payload unpacker, its size, CRC extra byte, where ``names`` are in the payload -- a
    count when they are its first items in order --, the cache update taking them)."""
    # pymavlink's decode: the field fieldnames[k] is the payload's item orders[k]
    at = tuple(msg_class.orders[msg_class.fieldnames.index(f)] for f in names)
    where = len(at) if at == tuple(range(len(at))) else at
    return (msg_class.unpacker, msg_class.unpacker.size, bytes((msg_class.crc_extra,)), where, apply)


_mcrf4xx = getattr(mavlink, "mcrf4xx", None)        # pymavlink's C CRC (fastcrc), if installed
# the fast unpack reads MAVLink 2 payloads, whose extension fields (MISSION_CURRENT's total) the
# MAVLink 1 classes lack: ``mavlink`` above is MAVLink 1's when this module came before a link;
# every link loads this dialect module anyway (``link.connect_pymavlink``)
from pymavlink.dialects.v20 import ardupilotmega as _v2  # noqa: E402
#: the telemetry ``Vehicle.fast_ids`` can take past pymavlink: the fields each cache update reads
_FAST = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _fast_entry(
        _v2.MAVLink_global_position_int_message,
        ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz"), Vehicle._position),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: _fast_entry(
        _v2.MAVLink_attitude_message,
        ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"), Vehicle._attitude),
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _fast_entry(_v2.MAVLink_gps_raw_int_message, ("fix_type",),
                                                    Vehicle._gps_raw),
    mavlink.MAVLINK_MSG_ID_VFR_HUD: _fast_entry(_v2.MAVLink_vfr_hud_message, ("airspeed",), Vehicle._vfr_hud),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: _fast_entry(_v2.MAVLink_home_position_message,
                                                      ("latitude", "longitude", "altitude"), Vehicle._home),
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: _fast_entry(_v2.MAVLink_mission_current_message, ("seq", "total"),
                                                        Vehicle._mission_current),
}
FAST_IDS = frozenset(_FAST)


_ENCODERS: dict[tuple[type, type], tuple] = {}
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def send_fast(mav, msg_class, *fields) -> None:
    """``mav.send(msg_class(*fields))`` -- the same bytes, sequence number and counters -- without
    the message object: pymavlink's own path costs ~14 us a message, most of a small tick's
    output. Signed links, MAVLink 1 and a send callback take pymavlink's path."""
    enc = _ENCODERS.get((type(mav), msg_class))
    if enc is None:
        enc = _ENCODERS[(type(mav), msg_class)] = _encoder(mav, msg_class)
    cls, packer, order, extra, id_lo, id_hi = enc
    if packer is None or mav.signing.sign_outgoing or mav.send_callback is not None:
        mav.send(cls(*fields))
        return
    payload = packer.pack(*order(fields))
    payload = payload.rstrip(b"\0") or payload[:1]      # MAVLink 2 drops trailing zero bytes (not the first)
    frame = _HEADER.pack(253, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, id_lo, id_hi) + payload
    frame += _CRC.pack(_mcrf4xx(extra, _mcrf4xx(frame[1:], 0xFFFF)))
    mav.file.write(frame)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(frame)


def _encoder(mav, msg_class) -> tuple:
    """``send_fast``'s fixed part for a link class and a message class: (the class of the
    link's own dialect, payload packer or None for pymavlink's path, the fields in wire
    order, CRC extra byte, id low 16 bits, id high 8 bits)."""
    # the class of mav's own dialect module: ``mavutil.mavlink`` as imported here may be another
    # one (MAVLink 1's, before the link set MAVLINK20), whose pack writes MAVLink 1 frames
    module = sys.modules.get(type(mav).__module__)
    cls = getattr(module, msg_class.__name__, msg_class)
    if _mcrf4xx is None or getattr(module, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0":
        return cls, None, None, None, 0, 0
    # the payload packs the fields in wire order: fieldnames[k] is item orders[k]
    perm = [0] * len(cls.orders)
    for k, j in enumerate(cls.orders):
        perm[j] = k
    order = operator.itemgetter(*perm) if len(perm) > 1 else (lambda f, k=perm[0]: (f[k],))
    return cls, cls.unpacker, order, bytes((cls.crc_extra,)), cls.id & 0xFFFF, cls.id >> 16
