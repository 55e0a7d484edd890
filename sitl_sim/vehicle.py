"""One simulated vehicle: autopilot + MAVLink endpoint + telemetry streams + message handlers."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .autopilot import ACCEPTED, DENIED, FAILED, Autopilot, Crash, Setpoint
from .endpoint import Endpoint
from .faults import record_handler_error
from .flavours import Flavour, get_flavour
from .geo import LocalFrame, offset_geodetic
from .mission import AMSL_FRAMES, MISSION, MissionServer, flyable, home_mission_item
from .model import AircraftParams, AircraftState, clamp
from .params import ParamServer

C = mavlink
UNSUPPORTED = C.MAV_RESULT_UNSUPPORTED
COMPID = 1
DEFAULT_HOME = (47.397742, 8.545594, 488.0, 0.0)   # lat, lon, alt AMSL, heading deg

# Streams sent unasked, as intervals in sim seconds (SET_MESSAGE_INTERVAL overrides per vehicle).
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0, "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 10.0, "ATTITUDE": 10.0, "VFR_HUD": 5.0, "HOME_POSITION": 0.5,
    "MISSION_CURRENT": 1.0, "EXTENDED_SYS_STATE": 1.0,
}
_SENSORS = (C.MAV_SYS_STATUS_SENSOR_3D_GYRO | C.MAV_SYS_STATUS_SENSOR_3D_ACCEL | C.MAV_SYS_STATUS_SENSOR_3D_MAG
            | C.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | C.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
            | C.MAV_SYS_STATUS_SENSOR_GPS | C.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | C.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | C.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | C.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | C.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | C.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | C.MAV_SYS_STATUS_GEOFENCE | C.MAV_SYS_STATUS_AHRS
            | C.MAV_SYS_STATUS_SENSOR_BATTERY | C.MAV_SYS_STATUS_PREARM_CHECK)
_FORCE_DISARM = 21196
_LOCAL_FRAMES_SP = (C.MAV_FRAME_LOCAL_NED, C.MAV_FRAME_LOCAL_OFFSET_NED, C.MAV_FRAME_BODY_OFFSET_NED,
                    C.MAV_FRAME_BODY_FRD)
_REL_FRAMES = (C.MAV_FRAME_GLOBAL_RELATIVE_ALT, C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
               C.MAV_FRAME_GLOBAL_TERRAIN_ALT, C.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)


@dataclass
class VehicleConfig:
    """How one vehicle starts. ``home`` is (lat, lon, alt AMSL m, heading deg)."""

    flavour: str = "px4"
    home: tuple[float, ...] = DEFAULT_HOME
    aircraft: AircraftParams = field(default_factory=AircraftParams)
    airborne: tuple[float, float] | None = None      # (alt above home m, heading deg): skip takeoff
    spawn_offset: tuple[float, float] = (0.0, 0.0)   # (north m, east m) from home
    outs: tuple[str, ...] = ()                        # extra push endpoints "udp:HOST:PORT"
    signing_key: bytes | None = None
    fs_timeout_s: float = 3.0                         # GUIDED/OFFBOARD setpoint-loss timeout (sim s)
    # Boot like the real autopilot (None: the flavour's measured default; 0: ready at once):
    # mission uploads before ``mission_ready_s`` are answered MAV_MISSION_NO_SPACE; until
    # ``gps_ready_s`` GPS_RAW_INT has no fix, positions read 0,0 and home is unknown.
    mission_ready_s: float | None = None
    gps_ready_s: float | None = None
    # The flavour's fixed-wing altitude-controller reference (PX4 TECS: from 0 m AMSL at boot, so a
    # takeoff soon after boot sinks unless the client resets it first; its rates are the FW_T_*
    # parameters). False: the altitude loop flies the setpoint directly (``sitl-sim --no-tecs-model``)
    tecs_model: bool = True

    def __post_init__(self) -> None:
        get_flavour(self.flavour)
        if len(self.home) not in (3, 4):
            raise ValueError("home must be (lat, lon, alt_amsl[, heading_deg])")
        lat, lon = self.home[0], self.home[1]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError(f"home lat/lon out of range: {lat}, {lon}")
        if isinstance(self.aircraft, dict):
            self.aircraft = AircraftParams.from_mapping(self.aircraft)


class Vehicle:
    """A simulated aircraft answering MAVLink on its own UDP port."""

    def __init__(self, index: int, config: VehicleConfig, host: str, port: int,
                 get_speedup: Callable[[], float], set_speedup: Callable[[float], bool], dt: float) -> None:
        from .endpoint import parse_udp_url
        self.index = index
        self.sysid = index + 1
        self.config = config
        self.flavour: Flavour = get_flavour(config.flavour)
        lat, lon, alt = config.home[:3]
        heading_deg = config.home[3] if len(config.home) > 3 else 0.0
        self.frame = LocalFrame(lat, lon, alt)
        params = config.aircraft
        n0, e0 = config.spawn_offset
        if config.airborne is not None:
            alt_rel, hdg = config.airborne
            state = AircraftState(n0, e0, -float(alt_rel), params.cruise_mps, math.radians(hdg), 0.0, 0.0, 0.0,
                                  params.wind_ned_mps)
            on_ground = False
        else:
            state = AircraftState(n0, e0, 0.0, 0.0, math.radians(heading_deg), 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
            on_ground = True
        self.ap = Autopilot(self.flavour, params, self.frame, state, on_ground, tecs=config.tecs_model)
        self.ap.fs_timeout = config.fs_timeout_s
        self.dt = dt
        self.endpoint = Endpoint(self.sysid, COMPID, host, port, [parse_udp_url(u) for u in config.outs],
                                 config.signing_key)
        self.port = self.endpoint.address[1]
        self._get_speedup, self._set_speedup = get_speedup, set_speedup
        self.mission = MissionServer(self.flavour, self.endpoint.send_to, self._on_mission_commit,
                                     self._home_item, lambda: self.ap.current, config.mission_ready_s)
        self.gps_ready_s = (config.gps_ready_s if config.gps_ready_s is not None
                            else self.flavour.gps_ready_s)
        self.params = ParamServer(self.flavour, self.get_param, self.set_param, self.endpoint.send_to,
                                  lambda text: self.statustext(text, C.MAV_SEVERITY_WARNING), lambda: self.t)
        self.mis_tko_land_req = 0
        self.t = 0.0
        self.statustexts: list[tuple[float, str]] = []
        self.reached: list[int] = []
        self._unix0 = time.time()
        self._builders: dict[int, Callable[[], object]] = {
            C.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat, C.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            C.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time, C.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position, C.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            C.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_q,
            C.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position, C.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            C.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            C.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            C.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._ext_sys_state,
            C.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            C.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
        }
        self._default_interval = {getattr(C, "MAVLINK_MSG_ID_" + k): 1.0 / hz for k, hz in DEFAULT_RATES_HZ.items()}
        # the streams of every client that never asked for its own (and of the --out endpoints)
        self._streams = _Streams(dict(self._default_interval))
        self._interval = self._streams.interval
        # per client address, once it sends SET_MESSAGE_INTERVAL: its own copy, changed by its
        # requests alone (a real autopilot's rates are per MAVLink channel / instance)
        self._client_streams: dict[tuple, _Streams] = {}
        # clients whose tables are equal share one (copy on write): the followers' peer links and
        # the observer's ask for the same, and a table is walked once per instant, not per client
        self._groups: list[tuple[_Streams, list[tuple]]] = []
        self._next_any = 0.0
        self._last_sp_warn = -1e9
        self._reported_rejects = 0
        self._last_reject_report = -1e9
        # lock-step gate (Simulator with a LockstepGate): called with (sysid, time_boot_ms) for
        # every tick-done marker, a SYSTEM_TIME with time_unix_usec 0 (a ground station's
        # SYSTEM_TIME carries its wall clock, so it is never taken for one)
        self.on_tick_done: Callable[[int, int], None] | None = None
        # the network stand-in (Simulator): called with (vehicle, message, sender address) for
        # every broadcast TUNNEL, which a MAVLink router forwards to every other link
        self.on_forward: Callable[["Vehicle", object, tuple], None] | None = None
        # lock-step: what handling a client's input broadcast while the clock stood (a mode
        # change's HEARTBEAT, MISSION_CURRENT, STATUSTEXT, PARAM_VALUE), for every other
        # client at the next step: (frames, the sender)
        self._after_instant: list[tuple[list[bytes], tuple]] = []
        self._handlers: dict[str, Callable] = {
            "COMMAND_LONG": self._on_command_long, "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_sp_global,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_sp_local,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp, "MISSION_SET_CURRENT": self._on_mission_set_current,
            "TIMESYNC": self._on_timesync, "SYSTEM_TIME": self._on_system_time,
            "TUNNEL": self._on_tunnel,
        }
        for t in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                  "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_ACK",
                  "MISSION_WRITE_PARTIAL_LIST"):
            self._handlers[t] = self._on_mission
        for t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._handlers[t] = self._on_param

    # -- read access for tests and tools -------------------------------------------------------------
    @property
    def mode(self) -> str:
        """Internal mode name (MANUAL, CRUISE, TAKEOFF, AUTO, GUIDED, LOITER, RTL)."""
        return self.ap.mode

    @property
    def armed(self) -> bool:
        return self.ap.armed

    @property
    def on_ground(self) -> bool:
        return self.ap.on_ground

    @property
    def crashed(self) -> bool:
        """True once the aircraft hit the ground outside the landing envelope (it stays down)."""
        return self.ap.crash is not None

    @property
    def crash(self) -> Crash | None:
        """Sim time, home-NED position, sink, speed, bank and reason of the crash (None: none)."""
        return self.ap.crash

    @property
    def crash_geodetic(self) -> tuple[float, float, float] | None:
        """(lat deg, lon deg, alt m AMSL) of the crash site, or None."""
        c = self.ap.crash
        return None if c is None else self.frame.ned_to_geodetic(*c.position_ned)

    @property
    def mission_current(self) -> int:
        return self.ap.current

    @property
    def state(self) -> AircraftState:
        """A copy of the true aircraft state (home NED frame)."""
        return replace(self.ap.state)

    @property
    def position_ned(self) -> tuple[float, float, float]:
        s = self.ap.state
        return (s.n, s.e, s.d)

    @property
    def position_geodetic(self) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL), exact."""
        s = self.ap.state
        return self.frame.ned_to_geodetic(s.n, s.e, s.d)

    @property
    def home(self) -> tuple[float, float, float]:
        return (self.frame.lat0, self.frame.lon0, self.frame.alt0)

    @property
    def custom_mode(self) -> int:
        return self.flavour.custom_modes[self.ap.mode]

    # -- params -------------------------------------------------------------------------------------
    def get_param(self, key: str) -> float:
        p = self.ap.params
        if key == "sysid":
            return self.sysid
        if key == "speedup":
            s = self._get_speedup()
            return s if math.isfinite(s) else 1e5
        if key == "fs_timeout":
            return self.ap.fs_timeout
        if key == "mis_tko_land_req":
            return self.mis_tko_land_req
        if key == "loiter_radius_m":
            return p.loiter_radius
        if key.startswith("tecs."):
            return getattr(self.ap.tecs_params, key[5:])
        if key.startswith("climb."):
            return getattr(self.ap.climb_limits, key[6:])
        return getattr(p, key)

    def set_param(self, key: str, value: float) -> bool:
        if key == "speedup":
            return self._set_speedup(value)
        if key == "fs_timeout":
            self.ap.fs_timeout = value
            return True
        if key == "mis_tko_land_req":
            self.mis_tko_land_req = int(value)
            return True
        if key.startswith("tecs."):
            self.ap.tecs_params = replace(self.ap.tecs_params, **{key[5:]: float(value)})
            return True
        if key.startswith("climb."):
            self.ap.climb_limits = replace(self.ap.climb_limits, **{key[6:]: float(value)})
            return True
        if getattr(self.ap.params, key, None) == value:
            return True     # a follower re-sends its trim unchanged: the same params, unvalidated again
        try:
            self.ap.set_params(self.ap.params.with_changes(**{key: value}))
        except (ValueError, TypeError):
            return False
        return True

    # -- mission glue -------------------------------------------------------------------------------
    @property
    def gps_ok(self) -> bool:
        """True once the simulated GPS/EKF has a fix (``gps_ready_s`` sim-s after boot)."""
        return self.t >= self.gps_ready_s

    def _home_item(self):
        return home_mission_item(*self.home) if self.gps_ok else home_mission_item(0.0, 0.0, 0.0)

    def _on_mission_commit(self, mission_type: int, items, partial: bool = False) -> None:
        if mission_type == MISSION:
            self.ap.set_mission(flyable(items), keep_current=partial)
            self._drain_events()

    # -- output helpers ----------------------------------------------------------------------------
    def statustext(self, text: str, severity: int = C.MAV_SEVERITY_INFO) -> None:
        """Broadcast a STATUSTEXT (and keep it in ``statustexts``)."""
        self.statustexts.append((self.t, text))
        del self.statustexts[:-200]
        self.endpoint.broadcast(C.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def _drain_events(self) -> None:
        ev = self.ap.events
        if not ev:
            return
        self.ap.events = []
        for e in ev:
            kind = e[0]
            if kind == "statustext":
                self.statustext(e[2], e[1])
            elif kind == "reached":
                self.reached.append(e[1])
                self.endpoint.broadcast(C.MAVLink_mission_item_reached_message(e[1]))
            elif kind == "current":
                self.endpoint.broadcast(self._mission_current())
            elif kind == "mode":
                self.endpoint.broadcast(self._heartbeat())   # confirm the mode at once

    # -- the clock -----------------------------------------------------------------------------------
    def tick(self, t: float, dt: float) -> None:
        """Physics and protocol timers for one step starting at sim time ``t``, then due telemetry."""
        if self._after_instant:
            self._send_after_instant()
        if self.params.stalled:
            return          # the clock stopped in a parameter save (``AutosaveModel``)
        self.t = t
        self.ap.tick(t, dt)
        self.mission.tick(t)
        if self.ap.events:
            self._drain_events()
        t1 = t + dt
        if t1 >= self._next_any:
            self._send_due(t1)

    def _send_after_instant(self) -> None:
        """The clock has left the instant: the broadcasts its inputs caused, to everyone else."""
        ep = self.endpoint
        for frames, addr in self._after_instant:
            ep.send_all_but(frames, addr)
        self._after_instant = []

    def force_due(self, msg_ids: tuple[int, ...], t: float) -> None:
        """Make these streams (if streamed at all, per client) due at ``t``: a lock-step boundary
        sends them, and their next messages follow one interval later."""
        for st in (self._streams, *(g[0] for g in self._groups)):
            due = st.due
            for mid in msg_ids:
                if mid in due and due[mid] > t:
                    due[mid] = t
                    if t < st.next_any:
                        st.next_any = t
                    if t < self._next_any:
                        self._next_any = t

    def _send_due(self, t: float) -> None:
        """Send every stream due at ``t``: each message is built and framed once per instant and
        its bytes go to every client whose table has it due (one datagram per client)."""
        self.t = t
        ep = self.endpoint
        frames: dict[int, bytes | None] = {}
        builders = self._builders
        gps_ok = self.gps_ok

        def due_frames(st: _Streams, build: bool = True) -> list[bytes]:
            out = []
            nxt = math.inf
            due, interval = st.due, st.interval
            for mid, when in due.items():
                if when <= t:
                    f = frames.get(mid, _UNBUILT) if build else None
                    if f is _UNBUILT:
                        # no home before a fix
                        f = frames[mid] = ep.encode(builders[mid]()) \
                            if mid != C.MAVLINK_MSG_ID_HOME_POSITION or gps_ok else None
                    if f is not None:
                        out.append(f)
                    iv = interval[mid]
                    when = when + iv if when + iv > t else t + iv
                    due[mid] = when
                if when < nxt:
                    nxt = when
            st.next_any = nxt
            return out

        st = self._streams
        nxt = st.next_any
        if nxt <= t:
            # the defaults keep their phases while no client takes them, but nothing is built
            ep.send_stream(due_frames(st, ep.has_default_targets), None)
            nxt = st.next_any
        clients = self._client_streams
        if clients:
            peers = ep.peers
            gone = [a for a in clients if a not in peers]    # evicted (MAX_PEERS)
            if gone:
                for addr in gone:
                    del clients[addr]
                    ep.set_own_streams(addr, False)
                self._regroup()
            for st, addrs in self._groups:
                if st.next_any <= t:
                    ep.send_stream_to(due_frames(st), addrs)
                if st.next_any < nxt:
                    nxt = st.next_any
        ep.tx_msgs += sum(f is not None for f in frames.values())
        self._next_any = nxt

    # -- input ---------------------------------------------------------------------------------------
    def on_readable(self, now: float) -> None:
        """Handle every datagram waiting on the socket (event-driven, between physics steps)."""
        stalled = self.params.stalled
        if not stalled:
            self.t = now
            self.ap.t = now
        # lock-step: the clock stands at a boundary B while inputs are handled, and the other
        # participants may be answering B at this moment. What this input makes the vehicle
        # broadcast goes to its sender at once (a mode change waits for its HEARTBEAT) and to
        # everyone else at the next step, so that each participant's answer for B is built on
        # what happened up to B on every run, never on whether another's input came first
        gated = self.on_tick_done is not None
        ep = self.endpoint
        for addr, msgs, new in ep.receive():
            if gated:
                ep.begin_batch()
            if stalled:     # the clock stopped in a parameter save: only PARAM_SET is answered
                msgs = [m for m in msgs if m.get_type() == "PARAM_SET"]
            elif new:
                self.endpoint.send_to(self._heartbeat(), addr)
                if self.on_tick_done is not None:
                    # lock-step: the clock may be waiting for this very client, so it learns
                    # where the vehicle is now rather than at the next boundary
                    self.endpoint.send_to(self._global_position(), addr)
                    self.endpoint.send_to(self._attitude(), addr)
            for m in msgs:
                h = self._handlers.get(m.get_type())
                if h is None:
                    continue
                try:
                    h(m, addr)
                except Exception as exc:   # a message we fail on must never take the vehicle down
                    record_handler_error(self.sysid, m.get_type(), now, exc)     # but tests see it
                    self.statustext(f"error handling {m.get_type()}: {type(exc).__name__}", C.MAV_SEVERITY_ERROR)
            if self.ap.events:
                self._drain_events()
            if gated:
                frames = ep.take_batch()
                if frames:
                    ep.send_stream(frames, addr)
                    self._after_instant.append((frames, addr))
        rej = self.endpoint.rejected_unsigned
        if rej > self._reported_rejects and now - self._last_reject_report >= 10.0:
            self._reported_rejects, self._last_reject_report = rej, now
            self.statustext(f"Signing: rejected {rej} unsigned/bad frames", C.MAV_SEVERITY_WARNING)

    # -- message handlers --------------------------------------------------------------------------------
    def _on_mission(self, m, addr) -> None:
        self.mission.handle(m, addr, self.t)

    def _on_param(self, m, addr) -> None:
        self.params.handle(m, addr)

    def _on_mission_set_current(self, m, addr) -> None:
        if not self.ap.set_current(m.seq):
            self.statustext(f"Invalid mission item {m.seq}", C.MAV_SEVERITY_WARNING)
            self.endpoint.send_to(self._mission_current(), addr)

    def _on_timesync(self, m, addr) -> None:
        if m.tc1 == 0:
            self.endpoint.send_to(C.MAVLink_timesync_message(int(self.t * 1e9), m.ts1), addr)

    def _on_tunnel(self, m, addr) -> None:
        if m.target_system == 0 and self.on_forward is not None:
            self.on_forward(self, m, addr)

    def _on_system_time(self, m, addr) -> None:
        if self.on_tick_done is not None and m.time_unix_usec == 0:
            # the boundary's telemetry reaches the participant last (Endpoint.release)
            self.endpoint.last_peer = None if m.time_boot_ms == 0xFFFFFFFF else addr
            self.on_tick_done(self.sysid, m.time_boot_ms)

    def _on_ftp(self, m, addr) -> None:
        # Answer every MAVFTP request with a NAK so clients (MAVProxy's param fetch) fall back at once.
        p = bytes(m.payload)
        seq = int.from_bytes(p[0:2], "little")
        session, opcode = p[2], p[3]
        err = 10 if opcode in (3, 4) else 7   # FileNotFound for list/open, UnknownCommand otherwise
        hdr = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes([session, 129, 1, opcode, 0, 0]) + bytes(4)
        payload = list(hdr + bytes([err]) + bytes(251 - len(hdr) - 1))
        self.endpoint.send_to(C.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(),
                                                                       payload), addr)

    def _on_set_mode(self, m, addr) -> None:
        mode = self.flavour.decode_custom_mode(m.custom_mode) if m.base_mode & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED \
            else None
        result = DENIED if mode is None else self.ap.set_mode(mode)
        self._ack(C.MAVLINK_MSG_ID_SET_MODE, result, m, addr)

    def _ack(self, command: int, result: int, m, addr) -> None:
        self.endpoint.send_to(C.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(),
                                                            m.get_srcComponent()), addr)

    def _on_command_long(self, m, addr) -> None:
        ps = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(m, addr, m.command, ps, None)

    def _on_command_int(self, m, addr) -> None:
        ps = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._command(m, addr, m.command, ps, m.frame)

    def _alt_from(self, z: float, frame: int | None, amsl_default: bool) -> float:
        """Height above home of an altitude given in ``frame`` (None: COMMAND_LONG)."""
        if frame is None:
            return z - self.frame.alt0 if amsl_default else z
        return z - self.frame.alt0 if frame in AMSL_FRAMES else z

    def _latlon_from(self, ps, frame) -> tuple[float | None, float | None]:
        """NED north/east of a command's lat/lon params (None when unused)."""
        if frame is None:
            lat, lon = ps[4], ps[5]
        else:
            if (ps[4] == 0 and ps[5] == 0) or ps[4] >= 0x7FFFFFFF:
                return None, None
            lat, lon = ps[4] * 1e-7, ps[5] * 1e-7
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
            return None, None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValueError("lat/lon out of range")
        n, e, _ = self.frame.geodetic_to_ned(lat, lon, self.frame.alt0)
        return n, e

    def _command(self, m, addr, cmd: int, ps: tuple, frame: int | None) -> None:
        """Execute a COMMAND_LONG/COMMAND_INT; exactly one COMMAND_ACK goes back to the sender."""
        f, ap = self.flavour, self.ap
        after: Callable[[], None] | None = None
        was_armed = ap.armed
        try:
            if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
                if ps[0] not in (0.0, 1.0):
                    result = DENIED
                else:
                    result = ap.arm(ps[0] == 1.0, force=(ps[1] == _FORCE_DISARM))
            elif cmd == C.MAV_CMD_NAV_TAKEOFF and not f.takeoff_command:
                result = FAILED      # ArduPlane: only a QuadPlane serves it; planes use TAKEOFF mode
            elif cmd == C.MAV_CMD_NAV_TAKEOFF:
                alt = None if f.unused(ps[6]) else self._alt_from(ps[6], frame, f.takeoff_alt_amsl)
                result = ap.command_takeoff(alt)
            elif cmd == C.MAV_CMD_DO_SET_MODE:
                mode = f.decode_do_set_mode(ps[1], ps[2]) if (math.isfinite(ps[0]) and int(ps[0])
                                                               & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) else None
                result = DENIED if mode is None else ap.set_mode(mode)
            elif cmd == C.MAV_CMD_MISSION_START:
                first = None if f.unused(ps[0]) or ps[0] < 0 else int(ps[0])
                result = ap.mission_start(first)
            elif cmd == C.MAV_CMD_DO_REPOSITION:
                n, e = self._latlon_from(ps, frame)
                # PX4 takes param7 as AMSL whatever the frame (measured); ArduPilot honours it
                alt = None if not math.isfinite(ps[6]) else \
                    self._alt_from(ps[6], None if f.reposition_alt_amsl else frame, True)
                speed = None if f.unused(ps[0]) or ps[0] <= 0 else ps[0]
                radius = None if f.unused(ps[2]) or ps[2] == 0 else ps[2]
                if math.isfinite(ps[3]) and ps[3] == 1.0:   # planes: yaw 1 = counter-clockwise
                    radius = -abs(radius if radius is not None else ap.params.loiter_radius)
                flags = int(ps[1]) if math.isfinite(ps[1]) else 0
                result = ap.reposition(n, e, alt, speed, radius, bool(flags & C.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE))
            elif cmd in (C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_GUIDED_CHANGE_SPEED):
                if ps[1] == -2:
                    result = ap.change_speed(ap.params.cruise_mps)
                elif ps[1] == -1 or (cmd == C.MAV_CMD_DO_CHANGE_SPEED and f.unused(ps[1])):
                    result = ACCEPTED
                else:
                    result = ap.change_speed(ps[1])
            elif cmd == C.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
                result = DENIED if not math.isfinite(ps[6]) else ap.change_altitude(self._alt_from(ps[6], frame, False))
            elif cmd == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                result = ap.return_to_launch()
            elif cmd == C.MAV_CMD_NAV_LOITER_UNLIM:
                result = ap.set_mode("LOITER") if not ap.on_ground else DENIED
            elif cmd == C.MAV_CMD_DO_SET_MISSION_CURRENT:
                result = ACCEPTED if math.isfinite(ps[0]) and ap.set_current(int(ps[0])) else DENIED
            elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(ps[0], ps[1], addr)
            elif cmd == C.MAV_CMD_GET_MESSAGE_INTERVAL:
                mid = int(ps[0]) if math.isfinite(ps[0]) else -1
                if mid in self._builders:
                    iv = self._client_streams.get(addr, self._streams).interval.get(mid)
                    us = -1 if iv is None else int(round(iv * 1e6))
                    result = ACCEPTED
                    after = lambda: self.endpoint.send_to(C.MAVLink_message_interval_message(mid, us), addr)  # noqa: E731
                else:
                    result = UNSUPPORTED
            elif cmd in (C.MAV_CMD_REQUEST_MESSAGE, C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, C.MAV_CMD_GET_HOME_POSITION):
                mid = {C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: C.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                       C.MAV_CMD_GET_HOME_POSITION: C.MAVLINK_MSG_ID_HOME_POSITION}.get(
                    cmd, int(ps[0]) if math.isfinite(ps[0]) else -1)
                builder = self._builders.get(mid)
                if builder is None:
                    result = UNSUPPORTED
                else:
                    result = ACCEPTED
                    after = lambda: self.endpoint.send_to(builder(), addr)  # noqa: E731
            else:
                result = UNSUPPORTED
        except (ValueError, OverflowError):
            result = DENIED   # out-of-range params
        self._ack(cmd, result, m, addr)
        if after is not None:
            after()
        if ap.armed != was_armed:
            self.endpoint.broadcast(self._heartbeat())   # confirm arming at once, as a mode change is
        if ap.events:
            self._drain_events()

    def _set_interval(self, msgid: float, interval_us: float, addr=None) -> int:
        """SET_MESSAGE_INTERVAL from ``addr``: changes that client's streams only (its first
        request gives it its own copy of the defaults, same phases); None: the defaults."""
        if not (math.isfinite(msgid) and math.isfinite(interval_us)):
            return DENIED
        mid = int(msgid)
        if mid not in self._builders or mid == C.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return UNSUPPORTED
        if mid == C.MAVLINK_MSG_ID_HEARTBEAT and (interval_us == -1 or interval_us > 1e6):
            return DENIED    # the link's liveness signal for every peer: never below 1 Hz
        if interval_us < 0 and interval_us != -1:
            return DENIED
        st = self._streams
        own = addr is not None and addr in self.endpoint.peers
        if own:
            shared = self._client_streams.get(addr)
            if shared is None:
                self.endpoint.set_own_streams(addr, True)
            # the client's own table from here on (a shared one is copied first)
            st = self._client_streams[addr] = (self._streams if shared is None else shared).copy()
        self._change_interval(st, mid, interval_us)
        if own:
            for other in {id(o): o for o in self._client_streams.values()}.values():
                if other is not st and other.same_as(st):
                    self._client_streams[addr] = other
                    break
            self._regroup()
        return ACCEPTED

    def _change_interval(self, st: "_Streams", mid: int, interval_us: float) -> None:
        if interval_us == -1:
            st.stop(mid)
            return
        if interval_us == 0:
            iv = self._default_interval.get(mid)
            if iv is None:
                st.stop(mid)
                return
        else:
            iv = max(interval_us * 1e-6, self.dt)
        st.interval[mid] = iv
        st.due[mid] = self.t
        st.next_any = min(st.next_any, self.t)
        self._next_any = min(self._next_any, self.t)

    def _regroup(self) -> None:
        """The client tables and who shares each, in the clients' order."""
        groups: dict[int, tuple[_Streams, list[tuple]]] = {}
        for addr, st in self._client_streams.items():
            groups.setdefault(id(st), (st, []))[1].append(addr)
        self._groups = list(groups.values())

    # -- setpoints -------------------------------------------------------------------------------------
    def _warn_setpoint(self, text: str) -> None:
        if self.t - self._last_sp_warn > 5.0:
            self._last_sp_warn = self.t
            self.statustext(text, C.MAV_SEVERITY_WARNING)

    def _setpoint_parts(self, mask: int) -> tuple[bool, bool, bool, bool]:
        return (not mask & 0b11, not mask & 0b100, not mask & 0b11000, not mask & 0b100000)

    def _on_sp_global(self, m, addr) -> None:
        if m.coordinate_frame not in self.flavour.setpoint_frames:
            self._warn_setpoint(f"Setpoint rejected: invalid coordinate frame {m.coordinate_frame}")
            return
        use_pos, use_alt, use_vel, use_vd = self._setpoint_parts(m.type_mask)
        sp = Setpoint()
        if use_pos:
            lat, lon = m.lat_int * 1e-7, m.lon_int * 1e-7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                self._warn_setpoint("Setpoint rejected: lat/lon out of range")
                return
            n, e, _ = self.frame.geodetic_to_ned(lat, lon, self.frame.alt0)
            sp.pos_ne = (n, e)
        if use_alt and math.isfinite(m.alt):
            rel = m.coordinate_frame in _REL_FRAMES
            sp.down = -(m.alt if rel else m.alt - self.frame.alt0)
        if self.flavour.guided_target_alt_only:
            if sp.down is not None:
                self.ap.set_altitude_target(-sp.down)
            return
        self._finish_setpoint(sp, use_vel, use_vd, m.vx, m.vy, m.vz)

    def _on_sp_local(self, m, addr) -> None:
        fr = m.coordinate_frame
        if fr not in _LOCAL_FRAMES_SP:
            self._warn_setpoint(f"Setpoint rejected: unsupported local frame {fr}")
            return
        use_pos, use_alt, use_vel, use_vd = self._setpoint_parts(m.type_mask)
        s = self.ap.state
        x, y, z, vx, vy = m.x, m.y, m.z, m.vx, m.vy
        if fr in (C.MAV_FRAME_BODY_OFFSET_NED, C.MAV_FRAME_BODY_FRD):
            c, sn = math.cos(s.heading), math.sin(s.heading)
            x, y = c * x - sn * y, sn * x + c * y
            vx, vy = c * vx - sn * vy, sn * vx + c * vy
        off = fr != C.MAV_FRAME_LOCAL_NED
        sp = Setpoint()
        if use_pos and math.isfinite(x) and math.isfinite(y):
            sp.pos_ne = (x + s.n, y + s.e) if off else (x, y)
        if use_alt and math.isfinite(z):
            sp.down = z + s.d if off else z
        self._finish_setpoint(sp, use_vel, use_vd, vx, vy, m.vz)

    def _on_attitude_target(self, m, addr) -> None:
        if not self.flavour.attitude_offboard:
            return              # ArduPlane outside GUIDED attitude control: not modelled, ignored
        q = tuple(float(x) for x in m.q)
        if not all(math.isfinite(x) for x in q) or sum(x * x for x in q) < 1e-6:
            self._warn_setpoint("Attitude setpoint rejected: invalid quaternion")
            return
        w, x, y, z = q
        roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        thrust = float(m.thrust) if math.isfinite(m.thrust) else None
        self.ap.set_setpoint(Setpoint(attitude=(roll, pitch), thrust=thrust))

    def _finish_setpoint(self, sp: Setpoint, use_vel, use_vd, vx, vy, vz) -> None:
        if use_vel and math.isfinite(vx) and math.isfinite(vy):
            sp.vel_ne = (float(vx), float(vy))
        if use_vd and math.isfinite(vz):
            sp.vel_d = float(vz)
        self.ap.set_setpoint(sp)

    # -- telemetry builders --------------------------------------------------------------------------------
    def _heartbeat(self):
        ap = self.ap
        base = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if ap.armed:
            base |= C.MAV_MODE_FLAG_SAFETY_ARMED
        mode = ap.mode
        if mode in ("AUTO", "RTL", "LOITER", "TAKEOFF"):
            base |= C.MAV_MODE_FLAG_AUTO_ENABLED | C.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif mode == "GUIDED":
            base |= C.MAV_MODE_FLAG_GUIDED_ENABLED | C.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = (C.MAV_STATE_EMERGENCY if ap.crash is not None
                  else C.MAV_STATE_ACTIVE if ap.armed else C.MAV_STATE_STANDBY)
        return (C.MAVLink_heartbeat_message, C.MAV_TYPE_FIXED_WING, self.flavour.autopilot, base,
                self.flavour.custom_modes[mode], status, 3)

    def _sys_status(self):
        return (C.MAVLink_sys_status_message, _SENSORS, _SENSORS, _SENSORS, 250, 12600, 1500, 95, 0, 0, 0, 0, 0, 0,
                0, 0, 0)

    def _system_time(self):
        return (C.MAVLink_system_time_message, int((self._unix0 + self.t) * 1e6), int(self.t * 1000) & 0xFFFFFFFF)

    def _geo(self):
        s = self.ap.state
        return self.frame.ned_to_geodetic_fast(s.n, s.e, s.d)

    def _global_position(self):
        s = self.ap.state
        lat, lon, alt = self.frame.ned_to_geodetic_fast(s.n, s.e, s.d)
        if not self.gps_ok:          # no fix yet: the real ones report ~0,0
            lat, lon = 0.0, 0.0
        vn, ve, vd = self.ap.velocity_ned()
        # every vehicle at every boundary: ``round`` of a float is already an int, ``_i16`` written out
        vn, ve, vd = round(vn * 100), round(ve * 100), round(vd * 100)
        return (C.MAVLink_global_position_int_message,
            int(self.t * 1000) & 0xFFFFFFFF, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            round(-s.d * 1000), 32767 if vn > 32767 else -32768 if vn < -32768 else vn,
            32767 if ve > 32767 else -32768 if ve < -32768 else ve,
            32767 if vd > 32767 else -32768 if vd < -32768 else vd,
            round(math.degrees(s.heading) * 100) % 36000)

    def _local_position(self):
        s = self.ap.state
        vn, ve, vd = self.ap.velocity_ned()
        return C.MAVLink_local_position_ned_message(int(self.t * 1000) & 0xFFFFFFFF, s.n, s.e, s.d, vn, ve, vd)

    def _attitude(self):
        s = self.ap.state
        p, q, r = s.body_rates
        return (C.MAVLink_attitude_message, int(self.t * 1000) & 0xFFFFFFFF, s.bank, s.pitch, s.heading, p, q, r)

    def _attitude_q(self):
        s = self.ap.state
        cr, sr = math.cos(s.bank / 2), math.sin(s.bank / 2)
        cp, sp = math.cos(s.pitch / 2), math.sin(s.pitch / 2)
        cy, sy = math.cos(s.heading / 2), math.sin(s.heading / 2)
        q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
             cr * cp * sy - sr * sp * cy)
        return C.MAVLink_attitude_quaternion_message(int(self.t * 1000) & 0xFFFFFFFF, *q, *s.body_rates,
                                                     [0.0, 0.0, 0.0, 0.0])

    def _vfr_hud(self):
        s = self.ap.state
        vn, ve, _ = self.ap.velocity_ned()
        alt = self.frame.alt0 - s.d
        hdg = int(round(math.degrees(s.heading))) % 360
        if self.ap.on_ground:
            thr = 100 if self.ap.armed and self.ap.landed_state == C.MAV_LANDED_STATE_TAKEOFF else 0
        else:
            thr = int(round(clamp(s.throttle, 0.0, 1.0) * 100))
        return (C.MAVLink_vfr_hud_message, s.airspeed, math.hypot(vn, ve), hdg, thr, alt, s.climb)

    def _gps_raw(self):
        lat, lon, alt = self._geo()
        vn, ve, _ = self.ap.velocity_ned()
        gs = math.hypot(vn, ve)
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if gs > 0.5 else 0
        if not self.gps_ok:
            return (C.MAVLink_gps_raw_int_message, int(self.t * 1e6), C.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                    65535, 65535, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        return (C.MAVLink_gps_raw_int_message, int(self.t * 1e6), C.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120, int(round(gs * 100)) & 0xFFFF, cog, 14,
                int(round(alt * 1000)), 500, 800, 100, 1000, 0)

    def _home_position(self):
        lat, lon, alt = self.home
        return C.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                               0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.t * 1e6))

    def _mission_current(self):
        ap = self.ap
        total = len(self.mission.download_items(MISSION))
        if not ap.has_mission:
            state = C.MISSION_STATE_NO_MISSION
        elif ap.mission_done:
            state = C.MISSION_STATE_COMPLETE
        elif ap.mode == "AUTO":
            state = C.MISSION_STATE_ACTIVE
        else:
            state = C.MISSION_STATE_NOT_STARTED if ap.current == ap.first_seq else C.MISSION_STATE_PAUSED
        return (C.MAVLink_mission_current_message, ap.current, total, state, 1 if ap.mode == "AUTO" else 2)

    def _ext_sys_state(self):
        return (C.MAVLink_extended_sys_state_message, C.MAV_VTOL_STATE_UNDEFINED, self.ap.landed_state)

    def _battery_status(self):
        return C.MAVLink_battery_status_message(0, C.MAV_BATTERY_FUNCTION_ALL, C.MAV_BATTERY_TYPE_LIPO, 2500,
                                                [4200, 4200, 4200] + [65535] * 7, 1500, -1, -1, 95)

    def _autopilot_version(self):
        f = self.flavour
        return C.MAVLink_autopilot_version_message(f.capabilities, f.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8,
                                                   [0] * 8, 0x26AC, 0x11, self.sysid, [0] * 18)

    def close(self) -> None:
        self.endpoint.close()


class _Streams:
    """One stream table: interval and next due sim time per message id."""

    __slots__ = ("interval", "due", "next_any")

    def __init__(self, interval: dict[int, float], due: dict[int, float] | None = None,
                 next_any: float = 0.0) -> None:
        self.interval = interval
        self.due = {mid: 0.0 for mid in interval} if due is None else due
        self.next_any = next_any

    def copy(self) -> "_Streams":
        return _Streams(dict(self.interval), dict(self.due), self.next_any)

    def same_as(self, other: "_Streams") -> bool:
        """Equal rates and phases: both send the same messages at the same instants from now on."""
        # the due table's order is the order of the frames in a datagram: it must match too
        return (self.interval == other.interval and list(self.due.items()) == list(other.due.items())
                and self.next_any == other.next_any)

    def stop(self, mid: int) -> None:
        self.interval.pop(mid, None)
        self.due.pop(mid, None)


_UNBUILT = object()


def _i16(v: float) -> int:
    return max(-32768, min(32767, int(round(v))))


def spaced_home(base: tuple[float, ...], index: int, spacing_m: float) -> tuple[float, ...]:
    """Home of vehicle ``index``: ``index * spacing_m`` to the right of the base home's heading."""
    heading = math.radians(base[3] if len(base) > 3 else 0.0)
    d = index * spacing_m
    lat, lon, alt = offset_geodetic(base[0], base[1], base[2], -d * math.sin(heading), d * math.cos(heading))
    return (lat, lon, alt) + tuple(base[3:])
