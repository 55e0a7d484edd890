"""The autopilot on the point-mass model: arming, modes, mission executor, guided targets, failsafe.

No sockets here: the MAVLink layer calls these methods and drains ``events``. Positions are in
the vehicle's home NED frame; altitudes are heights above home. All times are sim time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink

from . import guidance
from .flavours import ClimbLimits, Flavour
from .geo import LocalFrame
from .mission import AMSL_FRAMES, DO_COMMANDS, MissionItem
from .model import AircraftParams, AircraftState, Command, clamp, step, wrap_pi

C = mavlink
ACCEPTED, DENIED, FAILED = C.MAV_RESULT_ACCEPTED, C.MAV_RESULT_DENIED, C.MAV_RESULT_FAILED

TAKEOFF_ACCEL_MPS2 = 4.0      # ground roll
FLARE_ALT_M = 8.0
FLARE_SINK_MPS = 1.2
LAND_SLOPE = math.tan(math.radians(4.0))
# Ground contact counts as a landing only in a landing phase, sinking slower than this and wings
# nearly level; any other contact with the ground is a crash.
LAND_MAX_SINK_MPS = 3.0
LAND_MAX_BANK_RAD = math.radians(10.0)
TAKEOFF_MIN_CLIMB = 0.3       # x max_climb_mps: the takeoff pitch floor while below the target
TAKEOFF_ITEM_MIN_M = 10.0     # Flavour.takeoff_toward_item: an item nearer the launch than this gives no line
TAKEOFF_LOOKAHEAD_M = 100.0   # ... and the climb-out steers for a point this far ahead on the line
# Navigation (guidance) runs at 10 Hz like ArduPlane's navigate(); the model integrates every step
# with the last command held in between.
NAV_PERIOD_S = 0.1
#: PX4 fixed-wing slews its airspeed setpoint at this rate (m/s^2; its lateral-longitudinal
#: controller's constant), so a new trim airspeed is reached over seconds, not at once
PX4_AIRSPEED_SLEW_MPS2 = 1.0


def isa_density_ratio(alt_amsl_m: float) -> float:
    """Air density over sea-level density in the standard atmosphere (troposphere)."""
    return max(1.0 - 2.25577e-5 * alt_amsl_m, 0.05) ** 4.25588


@dataclass
class Setpoint:
    """A guided target in home NED. Any part may be None (not commanded)."""

    pos_ne: tuple[float, float] | None = None
    down: float | None = None
    vel_ne: tuple[float, float] | None = None
    vel_d: float | None = None
    t_rx: float = 0.0
    stream: bool = True            # from SET_POSITION_TARGET_* (keep-alive), not a one-shot reposition
    radius: float | None = None
    clockwise: bool = True
    attitude: tuple[float, float] | None = None   # (roll, pitch) rad: SET_ATTITUDE_TARGET (PX4)
    thrust: float | None = None                    # with ``attitude``: 0..1 (None: keep the speed)


@dataclass(frozen=True)
class Crash:
    """Where and how an aircraft hit the ground (home NED frame, sim time)."""

    t: float
    position_ned: tuple[float, float, float]
    sink_mps: float
    airspeed_mps: float
    bank_deg: float
    reason: str


@dataclass
class _Loiter:
    n: float
    e: float
    alt: float
    radius: float | None = None
    clockwise: bool = True


class Autopilot:
    """Fixed-wing autopilot for one vehicle."""

    def __init__(self, flavour: Flavour, params: AircraftParams, frame: LocalFrame, state: AircraftState,
                 on_ground: bool, tecs: bool = True) -> None:
        self.flavour = flavour
        self.params = params
        self.frame = frame
        self.state = state
        self.on_ground = on_ground
        self.armed = not on_ground
        self.mode = flavour.initial_ground_mode if on_ground else "LOITER"
        self.t = 0.0
        self.events: list[tuple] = []
        self.fs_timeout = 3.0
        self.target_airspeed = params.cruise_mps
        self.mission: list[MissionItem] = []
        self._nav: list[tuple[float, float, float] | None] = []
        self.current = self.first_seq
        self.mission_done = False
        self._jumps: dict[int, int] = {}
        self._item: dict = {}
        self.setpoint: Setpoint | None = None
        self._loiter = _Loiter(state.n, state.e, state.alt)
        self._hold_heading = state.heading
        self._hold_alt = state.alt
        self._takeoff_alt = params.takeoff_alt_m
        self._takeoff_heading = state.heading
        self._takeoff_line: tuple[tuple[float, float], tuple[float, float]] | None = None
        self.landed_state = C.MAV_LANDED_STATE_ON_GROUND if on_ground else C.MAV_LANDED_STATE_IN_AIR
        self._cmd: Command | None = None
        self._offboard_eas: float | None = None   # px4 OFFBOARD: the slewed airspeed setpoint (EAS)
        self._offboard_eas_t = 0.0
        self._next_nav = 0.0
        self.crash: Crash | None = None
        self._stall_reported = False
        # PX4 TECS altitude reference (height above home); its boot value is an AMSL altitude.
        # ``tecs_params`` are served as parameters whether or not the model is flown
        self.tecs_params = flavour.tecs
        self._tecs = flavour.tecs is not None and tecs
        tm = flavour.tecs
        self._tecs_ref = (tm.boot_ref_amsl_m - frame.alt0 if on_ground else state.alt) if self._tecs else 0.0
        self._tecs_ran = 0.0             # sim time of its last run
        # (tecs_params, params, the rate limits derived from them): rebuilt when either is replaced
        self._tecs_limits: tuple = (None, None)
        # ArduPlane's TECS climb and sink limits (parameters), on top of the aircraft's own
        self.climb_limits = flavour.climb_limits

    # -- small helpers ---------------------------------------------------------------------------
    @property
    def first_seq(self) -> int:
        return 1 if self.flavour.mission_home_at_seq0 else 0

    def _say(self, text: str, severity: int = C.MAV_SEVERITY_INFO) -> None:
        self.events.append(("statustext", severity, text))

    def set_params(self, params: AircraftParams) -> None:
        """Replace the aircraft parameters (wind included) in flight."""
        self.params = params
        self.state = replace(self.state, wind=params.wind_ned_mps)
        self.target_airspeed = clamp(self.target_airspeed, params.min_speed_mps, params.max_speed_mps)

    def velocity_ned(self) -> tuple[float, float, float]:
        """Ground velocity for telemetry (zero wind drift while on the ground)."""
        if self.on_ground:
            v = self.state.airspeed
            return (v * math.cos(self.state.heading), v * math.sin(self.state.heading), 0.0)
        return self.state.velocity_ned

    @property
    def has_mission(self) -> bool:
        return any(self._nav[i] is not None or self.mission[i].command not in DO_COMMANDS
                   for i in range(self.first_seq, len(self.mission)))

    @property
    def crashed(self) -> bool:
        return self.crash is not None

    def _refuse_crashed(self, what: str) -> bool:
        if self.crash is None:
            return False
        self._say(f"{what} denied: crashed", C.MAV_SEVERITY_CRITICAL)
        return True

    # -- arming, modes ---------------------------------------------------------------------------
    def arm(self, arm: bool, force: bool = False) -> int:
        """COMPONENT_ARM_DISARM. Disarming in the air needs ``force``; a crashed aircraft never arms."""
        if arm:
            if self._refuse_crashed("Arming"):
                return DENIED
            if not self.armed:
                self.armed = True
                self._say("Armed")
            return ACCEPTED
        if not self.on_ground and not force:
            self._say("Disarm denied: airborne", C.MAV_SEVERITY_WARNING)
            return DENIED
        if self.armed:
            self.armed = False
            self._say("Disarmed")
        return ACCEPTED

    def set_mode(self, mode: str, announce: bool = True) -> int:
        """Switch to an internal mode; DENIED when its preconditions are not met."""
        if mode != self.mode and self._refuse_crashed("Mode change"):
            return DENIED
        if mode == "GUIDED" and self.flavour.guided_needs_setpoint and not self._fresh_setpoint():
            self._say("Offboard denied: no setpoint stream", C.MAV_SEVERITY_WARNING)
            return DENIED
        if mode == "AUTO" and not self.has_mission:
            self._say("Auto denied: no mission", C.MAV_SEVERITY_WARNING)
            return DENIED
        s = self.state
        prev = self.mode
        self.mode = mode
        self._cmd = None
        if mode == "LOITER" and (prev != "LOITER"):
            self._loiter = _Loiter(s.n, s.e, s.alt)
        elif mode in ("MANUAL", "CRUISE"):
            self._hold_heading, self._hold_alt = s.course, s.alt
        elif mode == "TAKEOFF":
            # TAKEOFF mode climbs to the takeoff-altitude parameter (TKOFF_ALT / MIS_TAKEOFF_ALT) as
            # it is now, not to what an earlier takeoff command asked for
            self._begin_takeoff(self.params.takeoff_alt_m)
        elif mode == "GUIDED" and prev != "GUIDED":
            self._loiter = _Loiter(s.n, s.e, s.alt)
        elif mode == "AUTO" and prev != "AUTO":
            if self.mission_done or not self.first_seq <= self.current < len(self.mission):
                self.current = self.first_seq
                self.mission_done = False
                self._jumps.clear()
            self._start_item(self.current)
        if announce and prev != mode:
            self.events.append(("mode", mode))
        return ACCEPTED

    def _fresh_setpoint(self) -> bool:
        sp = self.setpoint
        return sp is not None and (not sp.stream or self.t - sp.t_rx <= self.fs_timeout)

    # -- commands --------------------------------------------------------------------------------
    def command_takeoff(self, alt_rel: float | None) -> int:
        """MAV_CMD_NAV_TAKEOFF: climb out to ``alt_rel`` (None: the default) then loiter."""
        if self._refuse_crashed("Takeoff"):
            return DENIED
        if not self.armed and not self.flavour.takeoff_disarmed:
            self._say("Takeoff denied: disarmed", C.MAV_SEVERITY_WARNING)
            return DENIED
        alt = self.params.takeoff_alt_m if alt_rel is None else alt_rel
        if not 0 < alt < 10000:
            return DENIED
        self._takeoff_alt = alt
        self.mode = "TAKEOFF"
        self._begin_takeoff(alt)
        self.events.append(("mode", "TAKEOFF"))
        return ACCEPTED

    def _begin_takeoff(self, alt: float) -> None:
        self._takeoff_alt = alt
        self._takeoff_heading = self.state.heading
        self._takeoff_line = None
        if self.on_ground:
            self.landed_state = C.MAV_LANDED_STATE_TAKEOFF

    def reposition(self, n: float | None, e: float | None, alt: float | None, speed: float | None,
                   radius: float | None, change_mode: bool) -> int:
        """MAV_CMD_DO_REPOSITION: fly to the point and circle it."""
        s = self.state
        if self.flavour.reposition_needs_flag_or_guided and not change_mode and self.mode != "GUIDED":
            return FAILED
        if self.on_ground:
            return DENIED
        tn = s.n if n is None else n
        te = s.e if e is None else e
        ta = s.alt if alt is None else alt
        if speed is not None:
            self.change_speed(speed)
        cw = radius is None or radius >= 0
        rad = abs(radius) if radius else None
        if self.flavour.reposition_mode == "LOITER":
            self.set_mode("LOITER")
            self._loiter = _Loiter(tn, te, ta, rad, cw)
        else:
            self.setpoint = Setpoint(pos_ne=(tn, te), down=-ta, t_rx=self.t, stream=False, radius=rad, clockwise=cw)
            self.set_mode("GUIDED")
        return ACCEPTED

    def change_speed(self, speed: float) -> int:
        """DO_CHANGE_SPEED / GUIDED_CHANGE_SPEED: new target airspeed (clamped to the limits)."""
        if not math.isfinite(speed) or speed <= 0:
            return DENIED
        p = self.params
        self.target_airspeed = clamp(speed, p.min_speed_mps, p.max_speed_mps)
        return ACCEPTED

    def change_altitude(self, alt: float) -> int:
        """GUIDED_CHANGE_ALTITUDE: new altitude for the guided/loiter target."""
        if not math.isfinite(alt):
            return DENIED
        if self.mode == "GUIDED" and self.setpoint is not None:
            self.setpoint.down = -alt
        self._loiter.alt = alt
        return ACCEPTED

    def set_altitude_target(self, alt: float) -> None:
        """The altitude of a SET_POSITION_TARGET_GLOBAL_INT in a flavour whose GUIDED takes only
        that (ArduPlane): the DO_REPOSITION target (or the GUIDED circle) keeps its position; the
        message is no keep-alive there."""
        if self.setpoint is not None:
            self.setpoint.down = -alt
        self._loiter.alt = alt
        if self.mode == "GUIDED":
            self._cmd = None

    def set_setpoint(self, sp: Setpoint) -> None:
        """A streamed SET_POSITION_TARGET_*: kept as the guided target and as keep-alive."""
        sp.t_rx = self.t
        self.setpoint = sp
        if self.mode == "GUIDED":
            self._cmd = None

    def return_to_launch(self) -> int:
        return self.set_mode("RTL")

    # -- mission ---------------------------------------------------------------------------------
    def set_mission(self, items: list[MissionItem], keep_current: bool = False) -> None:
        """Commit a new mission (the MISSION-type list as uploaded). ``keep_current``: a partial
        write changed some items; the item being flown flies on and stays current."""
        self.mission = list(items)
        home_alt = self.frame.alt0
        nav: list[tuple[float, float, float] | None] = []
        for i, it in enumerate(self.mission):
            if (self.flavour.mission_home_at_seq0 and i == 0) or it.command in DO_COMMANDS \
                    or it.command == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                nav.append(None)
                continue
            alt = it.z - home_alt if it.frame in AMSL_FRAMES else it.z
            if it.x == 0 and it.y == 0:
                nav.append((math.nan, math.nan, alt))       # "here" when the item starts
            else:
                n, e, _ = self.frame.geodetic_to_ned(it.lat, it.lon, home_alt)
                nav.append((n, e, alt))
        self._nav = nav
        if keep_current and not self.mission_done and self.first_seq <= self.current < len(self.mission):
            return
        self._jumps.clear()
        self.mission_done = False
        self.current = self.first_seq
        self.events.append(("current", self.current))
        if self.mode == "AUTO":
            if self.has_mission:
                self._start_item(self.current)
            else:
                self._finish_mission()

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT."""
        if self.flavour.mission_home_at_seq0 and seq == 0 and len(self.mission) > 1:
            seq = 1
        if not self.first_seq <= seq < len(self.mission):
            return False
        self.current = seq
        self.mission_done = False
        self._jumps.clear()
        if self.mode == "AUTO":
            self._start_item(seq)
        else:
            self.events.append(("current", seq))
        return True

    def mission_start(self, first: int | None) -> int:
        """MAV_CMD_MISSION_START."""
        if self._refuse_crashed("Mission start"):
            return DENIED
        if not self.has_mission:
            return DENIED
        if first is not None:
            if not self.set_current(first):
                return DENIED
        elif self.mission_done:
            self.current = self.first_seq
        self.mission_done = False
        if self.mode == "AUTO":
            self._start_item(self.current)
            return ACCEPTED
        return self.set_mode("AUTO")

    def _start_item(self, seq: int) -> None:
        for _ in range(2 * len(self.mission) + 2):
            if seq >= len(self.mission):
                self._finish_mission()
                return
            it = self.mission[seq]
            self.current = seq
            if it.command == C.MAV_CMD_DO_CHANGE_SPEED:
                if it.param2 > 0:
                    self.change_speed(it.param2)
                elif it.param2 == -2:
                    self.target_airspeed = self.params.cruise_mps
                seq += 1
                continue
            if it.command == C.MAV_CMD_DO_JUMP:
                target, repeat = int(it.param1), int(it.param2) if math.isfinite(it.param2) else 0
                done = self._jumps.get(seq, 0)
                if (repeat < 0 or done < repeat) and self.first_seq <= target < len(self.mission):
                    self._jumps[seq] = done + 1
                    seq = target
                else:
                    seq += 1
                continue
            if it.command == C.MAV_CMD_DO_LAND_START or self.flavour.mission_home_at_seq0 and seq == 0:
                seq += 1
                continue
            break
        else:
            self._finish_mission()
            return
        s = self.state
        target = self._nav[seq]
        if target is not None and math.isnan(target[0]):
            target = (s.n, s.e, target[2])
        # the leg starts at the previous waypoint; re-entering the same item (MISSION_START after
        # SET_CURRENT, a mode change) must not make it a zero-length leg that can never be passed
        prev = (self._item.get("target") if self._item.get("kind") == C.MAV_CMD_NAV_WAYPOINT
                and self._item.get("seq") != seq else None)
        self._item = {"kind": it.command, "item": it, "seq": seq, "target": target,
                      "start": (s.n, s.e) if prev is None else (prev[0], prev[1]),
                      "arrived": None, "reached": False}
        if it.command == C.MAV_CMD_NAV_TAKEOFF:
            self._begin_takeoff(max(it.z - self.frame.alt0 if it.frame in AMSL_FRAMES else it.z, 1.0))
            if self.flavour.takeoff_toward_item and target is not None and self.on_ground \
                    and math.hypot(target[0] - s.n, target[1] - s.e) > TAKEOFF_ITEM_MIN_M:
                self._takeoff_line = ((s.n, s.e), (target[0], target[1]))
        self.events.append(("current", seq))

    def _finish_mission(self) -> None:
        if not self.mission_done:
            self.mission_done = True
            self._say("Mission complete")
        s = self.state
        last = self._item.get("target")
        if last is not None and self._item.get("kind") == C.MAV_CMD_NAV_WAYPOINT:
            self._loiter = _Loiter(last[0], last[1], last[2])
        elif self._item.get("kind") != C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._loiter = _Loiter(s.n, s.e, s.alt)
        self._item = {"kind": None}
        if self.flavour.mission_end_mode and self.mode == "AUTO" and not self.on_ground:
            self.set_mode(self.flavour.mission_end_mode)

    def _reached(self, seq: int) -> None:
        self.events.append(("reached", seq))

    def _heading_to_next_ok(self, center: tuple[float, float, float], radius: float,
                            tolerance_rad: float = math.radians(10.0)) -> bool:
        """True when the ground course points at the next positioned mission item (or there is
        none, or it lies inside the circle, where no tangent points at it)."""
        s = self.state
        for seq in range(self.current + 1, len(self.mission)):
            nxt = self._nav[seq]
            if nxt is not None and not math.isnan(nxt[0]):
                if math.hypot(nxt[0] - center[0], nxt[1] - center[1]) <= 1.2 * radius:
                    return True
                bearing = math.atan2(nxt[1] - s.e, nxt[0] - s.n)
                return abs(wrap_pi(bearing - s.course)) <= tolerance_rad
        return True

    def _next_item(self) -> None:
        self._reached(self.current)
        self._start_item(self.current + 1)

    # -- the control loop ------------------------------------------------------------------------
    def tick(self, t: float, dt: float) -> None:
        """Advance the vehicle by ``dt`` (sim time ``t`` at the start of the step)."""
        self.t = t
        if self.on_ground:
            if self._tecs:
                self._tecs_update(t, dt, self._takeoff_alt if self._wants_takeoff() else self.state.alt)
            if self.armed and self._wants_takeoff():
                self._ground_roll(dt)
            return
        if not self.armed:
            p = self.params
            # unpowered: wings level, no thrust, the pitch loop holds the slowest safe speed
            cmd = Command(p.min_speed_mps, -p.max_sink_mps, bank_rad=0.0, throttle=0.0, speed_weight=2.0)
        elif self._cmd is None or t >= self._next_nav - 1e-9:
            cmd = self._cmd = self._command()
            self._next_nav = t + NAV_PERIOD_S
        else:
            cmd = self._cmd
        if self.on_ground:
            return
        if self._tecs and self.armed:
            cmd = self._tecs_command(t, dt, cmd)
        if self.climb_limits is not None and self.armed:
            cmd = _held_to(cmd, self.climb_limits)
        s = self.state = step(self.state, self.params, cmd, dt)
        if s.stalled != self._stall_reported:
            self._stall_reported = s.stalled
            if s.stalled:
                self._say(f"Stall: {s.airspeed:.0f} m/s at {math.degrees(s.bank):.0f} deg bank",
                          C.MAV_SEVERITY_CRITICAL)
            else:
                self._say("Stall recovered", C.MAV_SEVERITY_WARNING)
        if s.d > 0.0:
            if self._landing() and -s.climb <= LAND_MAX_SINK_MPS and abs(s.bank) <= LAND_MAX_BANK_RAD:
                self._touchdown()
            else:
                self._crash()
                return
        sp = self.setpoint
        if sp is not None and self.mode == "GUIDED" and sp.stream and t - sp.t_rx > self.fs_timeout:
            self.setpoint = None
            self.set_mode("LOITER")
            self._say(f"Failsafe: no setpoint for {self.fs_timeout:g} s, loitering", C.MAV_SEVERITY_WARNING)

    # -- PX4 TECS altitude reference ---------------------------------------------------------------
    def _tecs_runs(self) -> bool:
        """The altitude controller runs: any mode with altitude control (not manual/stabilised,
        not an attitude OFFBOARD)."""
        sp = self.setpoint
        if self.mode == "MANUAL":
            return False
        return not (self.mode == "GUIDED" and sp is not None and sp.attitude is not None)

    def _tecs_update(self, t: float, dt: float, alt_sp: float) -> bool:
        """Move the reference towards ``alt_sp`` by one step; False when the controller does not
        run now. Re-initialised at the aircraft's altitude after more than ``dt_max_s`` idle."""
        tm = self.tecs_params
        if not self._tecs_runs():
            return False
        if t - self._tecs_ran > tm.dt_max_s + 1e-9:
            self._tecs_ref = self.state.alt
        self._tecs_ran = t
        up = tm.ref_up_mps(self._wants_takeoff())
        self._tecs_ref += clamp(alt_sp - self._tecs_ref, -tm.ref_down_mps() * dt, up * dt)
        return True

    def _tecs_command(self, t: float, dt: float, cmd: Command) -> Command:
        """The mode's command with its climb taken from the TECS reference instead of the
        setpoint. The setpoint is what the mode's height loop aims at: its climb / gain above the
        aircraft (a saturated climb only says the setpoint is farther: the reference moves at its
        rate limit either way). Landing keeps its own glide-slope and flare law."""
        # every airborne step of every PX4 vehicle: ``_landing``, ``_tecs_update``, the flavour's
        # rate helpers and ``clamp`` written out (the same arithmetic, the same states)
        s, p, tm = self.state, self.params, self.tecs_params
        mode = self.mode
        kind = self._item.get("kind") if mode == "AUTO" else None
        alt = -s.d
        if kind == C.MAV_CMD_NAV_LAND:
            self._tecs_ran = t
            self._tecs_ref = alt
            return cmd
        hg = p.height_gain
        alt_sp = alt + cmd.climb_mps / (1e-6 if 1e-6 > hg else hg)     # max(hg, 1e-6)
        if mode == "MANUAL":
            return cmd
        if mode == "GUIDED":
            sp = self.setpoint
            if sp is not None and sp.attitude is not None:
                return cmd
        lims = self._tecs_limits
        if lims[0] is not tm or lims[1] is not p:
            lims = self._tecs_limits = (
                tm, p, min(tm.climb_sp_mps, tm.climb_max_mps), min(tm.sink_sp_mps, tm.sink_max_mps),
                -min(tm.sink_max_mps, p.max_sink_mps), min(tm.climb_max_mps, p.max_climb_mps))
        ref = self._tecs_ref
        if t - self._tecs_ran > tm.dt_max_s + 1e-9:
            ref = alt
        self._tecs_ran = t
        up = tm.climb_max_mps if mode == "TAKEOFF" or kind == C.MAV_CMD_NAV_TAKEOFF else lims[2]
        x, lo, hi = alt_sp - ref, -lims[3] * dt, up * dt
        ref += lo if x < lo else hi if x > hi else x
        self._tecs_ref = ref
        x, lo, hi = hg * (ref - alt), lims[4], lims[5]
        climb = lo if x < lo else hi if x > hi else x
        if cmd.climb_min_mps is not None:
            climb = max(climb, cmd.climb_min_mps)
        return cmd.with_climb(climb)

    @property
    def tecs_reference_m(self) -> float | None:
        """PX4 flavour: the TECS altitude reference (height above home); None in other flavours."""
        return self._tecs_ref if self._tecs else None

    def _wants_takeoff(self) -> bool:
        return self.mode == "TAKEOFF" or (self.mode == "AUTO" and self._item.get("kind") == C.MAV_CMD_NAV_TAKEOFF)

    def _landing(self) -> bool:
        return self.mode == "AUTO" and self._item.get("kind") == C.MAV_CMD_NAV_LAND

    def _ground_roll(self, dt: float) -> None:
        s = self.state
        v = s.airspeed + TAKEOFF_ACCEL_MPS2 * dt
        s.n += v * dt * math.cos(s.heading)
        s.e += v * dt * math.sin(s.heading)
        s.airspeed = v
        self.landed_state = C.MAV_LANDED_STATE_TAKEOFF
        if v >= self.params.min_speed_mps:
            self.on_ground = False
            s.wind = self.params.wind_ned_mps
            self._takeoff_heading = s.heading
            self._say("Airborne")

    def _crash(self) -> None:
        """Ground contact outside the landing envelope: the aircraft is wrecked where it hit."""
        s = self.state
        sink, bank = -s.climb, math.degrees(s.bank)
        if not self._landing():
            reason = "ground contact outside a landing"
        elif sink > LAND_MAX_SINK_MPS:
            reason = f"sink {sink:.1f} m/s > {LAND_MAX_SINK_MPS:g} m/s"
        else:
            reason = f"bank {bank:.0f} deg at touchdown"
        self.crash = Crash(self.t, (s.n, s.e, 0.0), sink, s.airspeed, bank, reason)
        self.state = replace(s, d=0.0, airspeed=0.0, climb=0.0, bank=0.0, turn_rate=0.0, roll_rate=0.0,
                             pitch_rate=0.0, throttle=0.0, load_factor=1.0, stalled=False)
        self.on_ground = True
        self.armed = False
        self.landed_state = C.MAV_LANDED_STATE_ON_GROUND
        self._say(f"Crash: hit the ground at {sink:.1f} m/s sink, {s.airspeed:.0f} m/s", C.MAV_SEVERITY_EMERGENCY)

    def _touchdown(self) -> None:
        s = self.state
        self.state = replace(s, d=0.0, airspeed=0.0, climb=0.0, bank=0.0, turn_rate=0.0, roll_rate=0.0,
                             pitch_rate=0.0, throttle=0.0, load_factor=1.0, stalled=False)
        self.on_ground = True
        self.landed_state = C.MAV_LANDED_STATE_ON_GROUND
        if self._landing():
            self._reached(self.current)
            self.mission_done = True
            self._item = {"kind": None}
        self.armed = False
        self._say("Landed, disarmed")

    def _takeoff_command(self) -> tuple[Command, bool]:
        s, p = self.state, self.params
        alt = self._takeoff_alt
        climb = p.max_climb_mps if s.alt < alt - 10.0 else guidance.climb_for_altitude(s, p, alt)
        course = self._takeoff_heading
        line = self._takeoff_line
        if line is not None:
            # along the line from the launch point through the item, past it if need be: steer
            # for a point TAKEOFF_LOOKAHEAD_M ahead of the position's projection onto it
            (an, ae), (bn, be) = line
            dn, de = bn - an, be - ae
            ln = math.hypot(dn, de)
            un, ue = dn / ln, de / ln
            along = (s.n - an) * un + (s.e - ae) * ue + TAKEOFF_LOOKAHEAD_M
            course = math.atan2(ae + along * ue - s.e, an + along * un - s.n)
        cmd = guidance.course_command(s, p, course, max(self.target_airspeed, p.cruise_mps), climb)
        if climb > 0.0:           # like a takeoff pitch minimum: never trade the climb-out for speed
            cmd.climb_min_mps = min(TAKEOFF_MIN_CLIMB * p.max_climb_mps, climb)
        done = s.alt >= alt - 1.0
        self.landed_state = C.MAV_LANDED_STATE_TAKEOFF if not done else C.MAV_LANDED_STATE_IN_AIR
        return cmd, done

    def _loiter_cmd(self, lo: _Loiter) -> Command:
        return guidance.loiter_command(self.state, self.params, (lo.n, lo.e), lo.radius, self.target_airspeed,
                                       lo.alt, lo.clockwise)

    def _command(self) -> Command:
        mode, s, p = self.mode, self.state, self.params
        if mode == "AUTO":
            return self._auto_command()
        if mode == "TAKEOFF":
            cmd, done = self._takeoff_command()
            if done:
                self._say("Takeoff complete")
                self.set_mode("LOITER")
            return cmd
        if mode == "GUIDED":
            return self._guided_command()
        if mode == "RTL":
            return guidance.loiter_command(s, p, (0.0, 0.0), None, self.target_airspeed, p.rtl_alt_m)
        if mode in ("MANUAL", "CRUISE"):
            return guidance.course_command(s, p, self._hold_heading, self.target_airspeed,
                                           guidance.climb_for_altitude(s, p, self._hold_alt))
        return self._loiter_cmd(self._loiter)

    def _guided_command(self) -> Command:
        s, p, sp = self.state, self.params, self.setpoint
        if sp is None:
            return self._loiter_cmd(self._loiter)
        if sp.attitude is not None:
            # attitude OFFBOARD: the commanded bank; the pitch as a flight-path angle at this
            # airspeed; the thrust held when given
            roll, pitch = sp.attitude
            v = max(s.airspeed, p.min_speed_mps)
            return Command(p.cruise_mps, clamp(v * math.sin(pitch), -p.max_sink_mps, p.max_climb_mps),
                           bank_rad=clamp(roll, -p.max_bank_rad, p.max_bank_rad),
                           throttle=None if sp.thrust is None else clamp(sp.thrust, 0.0, 1.0))
        alt = -sp.down if sp.down is not None else self._loiter.alt
        if self.flavour.offboard_flies_trim and sp.stream:
            return self._offboard_trim_command(sp, alt)
        if sp.pos_ne is not None and sp.vel_ne is not None:
            age = self.t - sp.t_rx
            vd = sp.vel_d or 0.0
            tgt = (sp.pos_ne[0] + sp.vel_ne[0] * age, sp.pos_ne[1] + sp.vel_ne[1] * age, -alt + vd * age)
            return guidance.track_command(s, p, tgt, (sp.vel_ne[0], sp.vel_ne[1], vd))
        if sp.pos_ne is not None:
            return guidance.goto_command(s, p, (sp.pos_ne[0], sp.pos_ne[1], -alt), self.target_airspeed,
                                         sp.radius, sp.clockwise)
        if sp.vel_ne is not None:
            vd = sp.vel_d if sp.vel_d is not None else -guidance.climb_for_altitude(s, p, alt)
            return guidance.velocity_command(s, p, (sp.vel_ne[0], sp.vel_ne[1], vd))
        lo = self._loiter
        return guidance.loiter_command(s, p, (lo.n, lo.e), lo.radius, self.target_airspeed, alt, lo.clockwise)

    def _offboard_trim_command(self, sp: Setpoint, alt: float) -> Command:
        """PX4 fixed-wing OFFBOARD: at the trim airspeed (the cruise parameter) whatever the
        setpoint's speed; position + velocity is path mode (the line through the position along
        the velocity's direction), a position alone is flown to and circled, a velocity alone
        gives a course. The speed is ``_offboard_true_airspeed``."""
        s, p = self.state, self.params
        trim = self._offboard_true_airspeed()
        vel = sp.vel_ne if sp.vel_ne is not None and math.hypot(*sp.vel_ne) > 1e-3 else None
        if sp.pos_ne is not None and vel is not None:
            vh = math.hypot(*vel)
            un, ue = vel[0] / vh, vel[1] / vh
            a = (sp.pos_ne[0] - 1000.0 * un, sp.pos_ne[1] - 1000.0 * ue)
            b = (sp.pos_ne[0] + 1e5 * un, sp.pos_ne[1] + 1e5 * ue)
            return guidance.l1_leg_command(s, p, a, b, trim, alt)
        if sp.pos_ne is not None:
            return guidance.goto_command(s, p, (sp.pos_ne[0], sp.pos_ne[1], -alt), trim, sp.radius, sp.clockwise)
        if vel is not None:
            return guidance.course_command(s, p, math.atan2(vel[1], vel[0]), trim,
                                           guidance.climb_for_altitude(s, p, alt))
        lo = self._loiter
        return guidance.loiter_command(s, p, (lo.n, lo.e), lo.radius, trim, alt, lo.clockwise)

    def _offboard_true_airspeed(self) -> float:
        """The true airspeed PX4 fixed-wing flies in OFFBOARD: its trim parameter is an equivalent
        airspeed, clamped to the min..max airspeed parameters and slewed at
        ``PX4_AIRSPEED_SLEW_MPS2``; the model flies true airspeed, faster by the air density at
        the vehicle's altitude (standard atmosphere): ~3.5 % at 700 m, ~7 % at 1400 m AMSL."""
        p, s = self.params, self.state
        target = min(max(p.cruise_mps, p.min_speed_mps), p.max_speed_mps)
        root_sigma = math.sqrt(isa_density_ratio(self.frame.alt0 + s.alt))
        dt = self.t - self._offboard_eas_t
        if self._offboard_eas is None or dt > 1.0:
            self._offboard_eas = s.airspeed * root_sigma     # (re)entered: from the speed flown
        else:
            lim = PX4_AIRSPEED_SLEW_MPS2 * dt
            self._offboard_eas += clamp(target - self._offboard_eas, -lim, lim)
        self._offboard_eas_t = self.t
        return self._offboard_eas / root_sigma

    def _auto_command(self) -> Command:
        s, p, ctx = self.state, self.params, self._item
        kind = ctx.get("kind")
        if kind is None:
            return self._loiter_cmd(self._loiter)
        it: MissionItem = ctx["item"]
        tgt = ctx["target"]
        if kind == C.MAV_CMD_NAV_TAKEOFF:
            cmd, done = self._takeoff_command()
            if done:
                self._next_item()
            return cmd
        if kind == C.MAV_CMD_NAV_WAYPOINT:
            a = ctx["start"]
            cmd = guidance.l1_leg_command(s, p, a, (tgt[0], tgt[1]), self.target_airspeed, tgt[2])
            acc = it.param2 if it.param2 > 0 and math.isfinite(it.param2) else p.acceptance_radius_m
            dn, de = tgt[0] - s.n, tgt[1] - s.e
            ab_n, ab_e = tgt[0] - a[0], tgt[1] - a[1]
            passed = (ab_n * ab_n + ab_e * ab_e) > 1.0 and (-dn * ab_n - de * ab_e) > 0.0
            if dn * dn + de * de <= acc * acc or passed:
                self._next_item()
            return cmd
        if kind == C.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            cmd = guidance.loiter_command(s, p, (0.0, 0.0), None, self.target_airspeed, p.rtl_alt_m)
            if not ctx["reached"] and math.hypot(s.n, s.e) <= 1.25 * p.loiter_radius:
                ctx["reached"] = True
                self._reached(self.current)
                self.mission_done = True
                self._say("Mission complete: loitering at home")
            return cmd
        if kind == C.MAV_CMD_NAV_LAND:
            return self._land_command(ctx, tgt)
        # loiter family
        # LOITER_TO_ALT carries its signed radius in param2, the other loiters in param3
        rp = it.param2 if kind == C.MAV_CMD_NAV_LOITER_TO_ALT else it.param3
        radius = abs(rp) if math.isfinite(rp) and rp != 0 else p.loiter_radius
        cw = not (math.isfinite(rp) and rp < 0)
        cmd = guidance.loiter_command(s, p, (tgt[0], tgt[1]), radius, self.target_airspeed, tgt[2], cw)
        r = math.hypot(s.n - tgt[0], s.e - tgt[1])
        if ctx["arrived"] is None and r <= 1.25 * radius:
            ctx["arrived"] = self.t
            if kind == C.MAV_CMD_NAV_LOITER_UNLIM:
                self._reached(self.current)
        if ctx["arrived"] is not None:
            if kind == C.MAV_CMD_NAV_LOITER_TIME:
                if self.t - ctx["arrived"] >= max(it.param1, 0.0):
                    self._next_item()
            elif kind == C.MAV_CMD_NAV_LOITER_TURNS:
                if self.t - ctx["arrived"] >= max(it.param1, 0.0) * 2 * math.pi * radius / max(s.groundspeed, 1.0):
                    self._next_item()
            elif kind == C.MAV_CMD_NAV_LOITER_TO_ALT:
                # param1 = 1 (heading required): leave on the tangent toward the next waypoint,
                # as ArduPlane and PX4 do, instead of wherever the altitude is reached
                if abs(s.alt - tgt[2]) < 5.0 and (it.param1 != 1.0 or self._heading_to_next_ok(tgt, radius)):
                    self._next_item()
        return cmd

    def _land_command(self, ctx: dict, tgt: tuple[float, float, float]) -> Command:
        s, p = self.state, self.params
        a = ctx["start"]
        ab_n, ab_e = tgt[0] - a[0], tgt[1] - a[1]
        ab = math.hypot(ab_n, ab_e)
        if ab < 1.0:
            ab_n, ab_e, ab = math.cos(s.heading), math.sin(s.heading), 1.0
            a = (tgt[0] - ab_n, tgt[1] - ab_e)
        far = (tgt[0] + ab_n / ab * 1e5, tgt[1] + ab_e / ab * 1e5)   # keep the runway heading past the point
        to_go = (tgt[0] - s.n) * ab_n / ab + (tgt[1] - s.e) * ab_e / ab
        alt_t = max(to_go, 0.0) * LAND_SLOPE
        speed = self.target_airspeed
        cmd = guidance.l1_leg_command(s, p, a, far, speed, alt_t)
        # flare high enough to arrest the present sink with the vertical-acceleration limit
        sink = max(-s.climb, FLARE_SINK_MPS)
        flare_alt = max(FLARE_ALT_M, 1.5 * (sink * sink - FLARE_SINK_MPS ** 2) / (2.0 * p.max_vert_accel_mps2))
        if s.alt < flare_alt:
            cmd.climb_mps = -FLARE_SINK_MPS
            cmd.airspeed_mps = p.min_speed_mps
            cmd.speed_weight = 0.0     # the flare holds the sink rate; speed bleeds off
        else:
            cmd.climb_mps = min(cmd.climb_mps, 0.0)
        self.landed_state = C.MAV_LANDED_STATE_LANDING
        return cmd


def _held_to(cmd: Command, lim: ClimbLimits) -> Command:
    """``cmd`` with its climb (and its takeoff climb floor) within ArduPlane's TECS limits."""
    climb = clamp(cmd.climb_mps, -lim.sink_max_mps, lim.climb_max_mps)
    floor = cmd.climb_min_mps if cmd.climb_min_mps is None else min(cmd.climb_min_mps, lim.climb_max_mps)
    if climb == cmd.climb_mps and floor == cmd.climb_min_mps:
        return cmd
    return replace(cmd, climb_mps=climb, climb_min_mps=floor)
