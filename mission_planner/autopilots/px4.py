"""PX4 as a client sees it."""
from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING, Callable, ClassVar, Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ..floats import dot2, hypot, norm3
from .base import Autopilot, Guidance, ModeTarget

if TYPE_CHECKING:
    from ..frames import LocalFrame
    from ..mavlink.vehicle import Vehicle

PRESTREAM_S = 1.0          # stream setpoints this long (sim s) before asking for OFFBOARD
OFFBOARD_RETRY_S = 2.0     # ask again this often while the HEARTBEAT does not show it
TRIM_PARAM = "FW_AIRSPD_TRIM"
TRIM_DEADBAND_MPS = 0.1
TRIM_PERIOD_S = 0.2        # a new trim airspeed at most this often (sim s; ``ParamChanges`` paces it further)
#: the trim is sent again this often even when unchanged: a PARAM_SET lost on a loaded link
#: would otherwise leave the vehicle on a stale speed for as long as the command stays put
TRIM_REFRESH_S = 2.0
#: along-track speed loop near the slot: PID on the along-track slot error (m behind the slot,
#: positive) around the slot's own ground speed. KP matches the APF's slot-capture gain (12.5 s);
#: the integral takes out what proportional control alone leaves as a steady offset: the
#: difference between the commanded trim (an equivalent airspeed) and the ground speed flown
#: (the SIH airplane flies 0.2-1 m/s under its trim; true airspeed is a few % above equivalent
#: airspeed; docs/real-autopilots/guidance.md)
SPEED_KP = 0.08            # (m/s) per m
SPEED_KI = 0.002           # (m/s) per m s: damping ratio ~0.9 with KP
#: and a damping term on the error's rate (the slot's speed minus the speed flown along it): the
#: SIH airplane reaches a new trim over 4-23 s, and without it the PI overshot a slot it closed
#: at ~2 m/s by 22 m
SPEED_KD = 0.5             # (m/s) per (m/s)
#: the loop runs within this slot error; further out the APF's speed is flown, integral held
SPEED_LOOP_RANGE_M = 150.0
#: no integration upward while the vehicle flies this much slower than the command: it is at
#: its top speed (the SIH airplane tops out at ~13.5 m/s airspeed with FW_AIRSPD_MAX 20), and an
#: integral wound up meanwhile overshot the slot by 56 m once the vehicle got there
SPEED_TRACK_TOL_MPS = 1.0
#: the integral's bound, a fraction of the slot speed (TAS over EAS is 1.07 at 1400 m AMSL)
SPEED_I_MAX_FRAC = 0.2
#: before a takeoff: OFFBOARD with attitude setpoints for this long (sim s). In fixed-wing PX4
#: 1.16 the altitude controller (TECS) starts its altitude reference at 0 m AMSL at boot, before
#: the position is global, and ramps it at the climb-rate setpoint (3 m/s) towards the vehicle's
#: altitude; nothing resets it on the ground. A takeoff sooner than altitude AMSL / 3 m/s after
#: boot ends with the reference hundreds of metres below the aircraft, and TECS then sinks at its
#: maximum rate (FW_T_SINK_MAX) until the reference catches up -- into the ground if it is far
#: enough below. TECS re-initialises at the current altitude when it has not run for more than
#: 1 s, and the controller skips it in a mode without altitude control (OFFBOARD attitude)
#: (measured on the SIH airplane and read in the source; docs/real-autopilots/guidance.md)
TECS_RESET_GAP_S = 1.5
#: OFFBOARD refusals tolerated before the reset is given up (an autopilot that does not serve
#: attitude setpoints; the takeoff goes on without it)
TECS_RESET_DENIALS = 2
#: the altitude controller's climb and sink parameters (m/s): its reference moves at no more
#: than min(FW_T_CLMB_R_SP, FW_T_CLMB_MAX) up (PX4 defaults 3 and 5), min(FW_T_SINK_R_SP,
#: FW_T_SINK_MAX) down (2 and 5), and the aircraft is held to FW_T_CLMB_MAX / FW_T_SINK_MAX; a PARAM_SET
#: of each is echoed and flown at once (measured on the SIH airplane: the reference ramped at 2.9,
#: 4.4 and 7.5 m/s for (R_SP, MAX) = (3, 5), (6, 5), (20, 8); docs/real-autopilots/guidance.md)
CLIMB_PARAMS = ("FW_T_CLMB_MAX", "FW_T_CLMB_R_SP")
SINK_PARAMS = ("FW_T_SINK_MAX", "FW_T_SINK_R_SP")
#: path stretching: a follower ahead of its slot by more than this while its speed command is at
#: the minimum airspeed weaves (S-turns) about its course. The SIH airplane flies its minimum
#: trim (FW_AIRSPD_MIN 10) at about the leader's ground speed, so after overshooting a slot at the
#: join it dropped back at 0.5-1 m/s only (90 m ahead for over a minute)
STRETCH_START_M = 15.0
#: the largest weave angle (deg): cos 35 deg loses 18 % of the along-track speed
STRETCH_MAX_DEG = 35.0
#: each leg of the weave lasts this long (sim s; the first one half of it, so that the weave
#: straddles the course: at 11 m/s and 35 deg the course is left by ~+-25 m)
STRETCH_LEG_S = 8.0
#: the along-track lead is to be lost in about this time (sets the weave angle below its maximum)
STRETCH_CLOSE_S = 20.0
#: only once the condition has held this long (s): a slot inside a turn moves slower than the
#: minimum speed for a while, and weaving at once there only added to the error (our SITL's
#: bundled follow test: RMS 124 m instead of under 60)
STRETCH_HOLD_S = 5.0
#: PX4 writes its parameters to a file after every change (its autosave: 0.3 s after the first
#: change, at most once per 2 s, by its own clock) and reads the file back to verify it. A change
#: that lands between the write and the read-back fails the verify, and the retry sleeps 10 ms on
#: the work queue that a lock-step SITL's clock waits for: the clock stops for good, and with it
#: every stream, controller and command of the vehicle; only PARAM_SET is still answered
#: (measured on PX4 1.16 SITL, SIH airplane: the follower's speed loop, a changed trim every
#: 0.2-0.4 sim-s, stopped it in 1 of 3 runs, and a storm of changes within seconds; read in its source;
#: docs/real-autopilots/guidance.md).
#: PX4's autosave schedule (its own clock): the first change since the last save schedules the
#: next save ``AUTOSAVE_DELAY_S`` later, or ``AUTOSAVE_INTERVAL_S`` after the last save if that is
#: later; changes before it ride along in it. So a change is safe except near a save: the pacing
#: predicts each save's instant from when PX4 took the first change (between our send and the
#: first telemetry after its echo) and keeps every change ``AUTOSAVE_GUARD_S`` clear of it,
#: allowing for the lag from our send to PX4's taking it (the largest seen, at least
#: ``TAKE_LAG_MIN_S``)
AUTOSAVE_DELAY_S = 0.3
AUTOSAVE_INTERVAL_S = 2.0
AUTOSAVE_GUARD_S = 0.25
TAKE_LAG_MIN_S = 0.2


#: the setpoint's altitude is where the commanded climb gets in this time: fixed-wing PX4 flies
#: a path-mode setpoint's altitude through its altitude controller (TECS, time constant
#: FW_T_ALT_TC, 5 s by default), not the velocity's vertical part
ALT_LEAD_S = 4.0


class ParamChanges:
    """When a *changed* parameter value may be sent to PX4 (pure: the vehicle's clock and its
    PARAM_VALUE cache in, a yes or no out); see ``AUTOSAVE_DELAY_S``.

    ``sent`` records changes that went out (the first one after a save schedules the next save);
    ``observe`` (every tick) sees their echo and then the first clock reading after it, an upper
    bound of the instant PX4 took the change, and retires a save once it is past; ``may_change``
    is True when no echo is outstanding and a change sent now is taken ``guard_s`` clear of the
    pending save (``save_s``: how long a save takes, on this clock). Sending a value again that
    is already sent (a refresh) is always safe: PX4 saves nothing for an unchanged value."""

    def __init__(self, guard_s: float = AUTOSAVE_GUARD_S, save_s: float = 0.05,
                 delay_s: float = AUTOSAVE_DELAY_S, interval_s: float = AUTOSAVE_INTERVAL_S) -> None:
        self.guard_s, self.save_s, self.delay_s, self.interval_s = guard_s, save_s, delay_s, interval_s
        self._waiting: dict[str, float] = {}      # sent, echo not seen yet (float32 values)
        self._echo_at: float | None = None        # the clock when the echoes were seen
        self._first_sent: float | None = None     # the pending save's first change: sent at
        self._pending: list[float] | None = None  # [earliest, latest] instant of the pending save
        self._last = (-math.inf, -math.inf)       # the last save's [earliest, latest]
        self._lag = TAKE_LAG_MIN_S                # send -> taken by PX4, the largest seen
        self.refused: dict[str, float] = {}       # the last answer's values PX4 did not take
        self._sent_at = -math.inf                 # the last send

    @staticmethod
    def _f32(v: float) -> float:
        return float(np.float32(v))

    def sent(self, now: float, values: Mapping[str, float]) -> None:
        """``values`` went out at ``now`` (changes or not: they are waited for alike)."""
        self._waiting.update({k: self._f32(v) for k, v in values.items()})
        self._echo_at = None
        if self._pending is None:
            self._first_sent = now
            lo = max(now + self.delay_s, self._last[0] + self.interval_s)
            self._pending = [lo, math.inf]        # the latest known once the echo is
        self._sent_at = now

    def observe(self, now: float, params: Mapping[str, float]) -> None:
        """The vehicle's PARAM_VALUE cache (name -> value) at clock ``now``."""
        if self._waiting:
            # an answer for each (the cache entry is dropped when sent): PX4 echoes the value it
            # holds, the one sent or, where it refused it, the one before
            if all(k in params for k in self._waiting):
                self.refused = {k: v for k, v in self._waiting.items()
                                if abs(self._f32(params[k]) - v) > 1e-6 * max(1.0, abs(v))}
                self._waiting.clear()
                self._echo_at = now
        elif self._echo_at is not None and now > self._echo_at:
            # PX4 took the last change by ``now``
            self._lag = max(self._lag, now - self._sent_at)
            if self._pending is not None and self._first_sent is not None:
                self._pending[1] = max(self._pending[0], now + self.delay_s, self._last[1] + self.interval_s)
                self._first_sent = None
            self._echo_at = None
        if self._pending is not None and now > self._pending[1] + self.save_s + self.guard_s:
            self._last = (self._pending[0], self._pending[1])
            self._pending = None

    def may_change(self, now: float) -> bool:
        """A change sent at ``now`` cannot land in one of PX4's saves."""
        if self._waiting or self._echo_at is not None:
            return False
        if self._pending is None:
            return True
        if self._first_sent is not None:         # the save's instant not bounded yet
            return False
        # taken between now and now + lag: clear of [earliest - guard, latest + save + guard]
        return now + self._lag < self._pending[0] - self.guard_s

    def waiting(self) -> dict[str, float]:
        """What was sent and not echoed yet."""
        return dict(self._waiting)


#: one pacing per vehicle (the Autopilot objects are shared by every vehicle of a family)
_CHANGES: "weakref.WeakKeyDictionary[Vehicle, ParamChanges]" = weakref.WeakKeyDictionary()


def param_changes(vehicle: "Vehicle") -> ParamChanges:
    """The ``ParamChanges`` of ``vehicle`` (made on first use)."""
    pc = _CHANGES.get(vehicle)
    if pc is None:
        pc = _CHANGES[vehicle] = ParamChanges()
    return pc


def set_params_paced(vehicle: "Vehicle", values: Mapping[str, float], timeout_sim_s: float = 10.0) -> None:
    """Set PX4 float parameters ``values`` once no autosave can be under way (``ParamChanges``),
    all in one datagram (PX4 takes them in one read, long before the save they start), re-sent
    every sim second until every echo holds its value. VehicleError when that takes longer than
    ``timeout_sim_s`` (the wait for the quiet time included)."""
    from ..errors import VehicleError
    pc = param_changes(vehicle)
    mav = vehicle.conn.mav
    t0 = vehicle.clock()

    def quiet() -> bool:
        pc.observe(vehicle.clock(), vehicle.tm.params)
        return pc.may_change(vehicle.clock())

    def send() -> None:
        data = b""
        for name, value in values.items():
            msg = mav.param_set_encode(vehicle.sysid, vehicle.compid, name.encode(), float(value),
                                       mavlink.MAV_PARAM_TYPE_REAL32)
            data += msg.pack(mav)
            mav.seq = (mav.seq + 1) % 256
        vehicle.conn.write(data)

    if not quiet():
        vehicle.wait(quiet, timeout_sim_s, "a quiet time for a parameter change (PX4's autosave)",
                     error=VehicleError)
    for name in values:
        vehicle.tm.params.pop(name, None)
    pc.sent(vehicle.clock(), values)
    left = max(1.0, timeout_sim_s - (vehicle.clock() - t0))
    vehicle.wait(lambda: (pc.observe(vehicle.clock(), vehicle.tm.params), not pc.waiting())[1], left,
                 "PARAM_VALUE " + ", ".join(values), error=VehicleError, poke=send, poke_every_sim_s=1.0)


class PX4(Autopilot):
    """PX4: (main, sub) modes packed in custom_mode bytes 2 and 3, no home item in missions."""

    name: ClassVar[str] = "px4"
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[str, ModeTarget]] = {
        "mission": (4, 4), "offboard": (6, 0), "loiter": (4, 3), "rtl": (4, 5), "takeoff": (4, 2)}
    home_at_seq0: ClassVar[bool] = False
    unused_param: ClassVar[float] = math.nan
    airspeed_params: ClassVar[tuple[str, str, str]] = ("FW_AIRSPD_MIN", TRIM_PARAM, "FW_AIRSPD_MAX")
    #: PX4 1.16 put a relative-frame DO_REPOSITION's altitude into its hold setpoint as AMSL: a hold
    #: asked for at 114 m above home aimed at 114 m AMSL and sank at 2 m/s towards it
    reposition_alt_amsl: ClassVar[bool] = True
    offboard_stream: ClassVar[bool] = True

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        main, sub = self.mode_target(mode)  # type: ignore[misc]
        return (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))

    def in_mode(self, custom_mode: int, mode: str) -> bool:
        if mode not in self.modes:
            return False
        main, sub = self.modes[mode]  # type: ignore[misc]
        cm_main, cm_sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        # sub 0: any sub mode of that main mode (OFFBOARD has none)
        return cm_main == main and (sub == 0 or cm_sub == sub)

    # ------------------------------------------------------------------ storage model
    @property
    def storage(self):
        """What this family stores of a mission (measured; autopilots/storage.py)."""
        from .storage import PX4_STORAGE
        return PX4_STORAGE

    # ------------------------------------------------------------------ takeoff
    def before_takeoff(self, vehicle: "Vehicle", timeout_sim_s: float = 10.0) -> bool:
        """Re-initialise the fixed-wing altitude controller (TECS) at the vehicle's altitude: OFFBOARD
        with level attitude setpoints at zero thrust for ``TECS_RESET_GAP_S`` (no altitude control,
        so TECS does not run and re-initialises on its next run), then hold; disarmed only.

        Without it a PX4 1.16 that takes off within (altitude AMSL / 3 m/s) of its boot sinks at
        its maximum rate after the climb-out (``TECS_RESET_GAP_S``). Requests are fire-and-forget
        and confirmed from the HEARTBEAT. False (and nothing left changed) when the vehicle is
        armed, refuses OFFBOARD ``TECS_RESET_DENIALS`` times or the reset does not finish within
        ``timeout_sim_s``; the takeoff then goes on without it."""
        from ..errors import LinkError, VehicleError
        C = mavlink
        if vehicle.tm.armed:
            return False
        st = {"t_in": None, "next_req": vehicle.clock() + PRESTREAM_S, "denied": 0, "leaving": False}

        def on_ack(msg) -> None:
            if msg.get_type() == "COMMAND_ACK" and msg.command == C.MAV_CMD_DO_SET_MODE \
                    and msg.get_srcSystem() == vehicle.sysid and not st["leaving"] \
                    and msg.result in (C.MAV_RESULT_DENIED, C.MAV_RESULT_FAILED, C.MAV_RESULT_UNSUPPORTED,
                                       C.MAV_RESULT_TEMPORARILY_REJECTED):
                st["denied"] += 1

        def poke() -> None:
            now = vehicle.clock()
            # level, zero thrust, body rates ignored (type_mask bits 0-2)
            vehicle.conn.mav.set_attitude_target_send(vehicle.tm.time_boot_ms, vehicle.sysid, vehicle.compid,
                                                      0b111, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)
            if vehicle.in_mode("offboard") and st["t_in"] is None:
                st["t_in"] = now
            if st["t_in"] is not None and not st["leaving"] and now - st["t_in"] >= TECS_RESET_GAP_S:
                st["leaving"], st["next_req"] = True, now
            if now >= st["next_req"]:
                if st["leaving"]:
                    vehicle.request_mode("loiter")      # still streaming: no offboard-loss failsafe
                elif st["t_in"] is None:
                    vehicle.request_mode("offboard")
                st["next_req"] = now + 1.0

        def done() -> bool:
            if vehicle.tm.armed:
                return True
            if st["denied"] >= TECS_RESET_DENIALS and st["t_in"] is None:
                return True
            return st["leaving"] and not vehicle.in_mode("offboard")

        previous = vehicle.on_message
        vehicle.on_message = (lambda m: (on_ack(m), previous(m))) if previous else on_ack
        try:
            vehicle.wait(done, timeout_sim_s, "the altitude controller reset (OFFBOARD attitude, then hold)",
                         error=VehicleError, poke=poke, poke_every_sim_s=0.1)
        except (VehicleError, LinkError):
            return False
        finally:
            vehicle.on_message = previous
        return st["leaving"] and not vehicle.tm.armed

    def set_climb_limits(self, vehicle: "Vehicle", climb_mps: float, sink_mps: float) -> dict[str, float]:
        """FW_T_CLMB_MAX = FW_T_CLMB_R_SP = ``climb_mps``, FW_T_SINK_MAX = FW_T_SINK_R_SP = ``sink_mps``,
        each confirmed by its PARAM_VALUE, paced against PX4's autosave (``set_params_paced``).
        PX4's defaults (3 m/s up, 2 down for altitude changes) are a generic airframe's: a
        mission planned for a faster climb would be flown below its planned altitudes, and a
        follower would lag its slot's climbs."""
        got = {name: float(value) for names, value in ((CLIMB_PARAMS, climb_mps), (SINK_PARAMS, sink_mps))
               for name in names}
        set_params_paced(vehicle, got)
        return got

    def takeoff(self, vehicle: "Vehicle", alt_rel_m: float, timeout_sim_s: float = 30.0) -> None:
        """``before_takeoff``, then MAV_CMD_NAV_TAKEOFF (param7 AMSL: home + ``alt_rel_m``), then
        arm; confirmed from the HEARTBEAT (takeoff mode, armed), not from COMMAND_ACKs.

        PX4 accepts NAV_TAKEOFF while disarmed and waits in its takeoff mode for the arming, then
        climbs out and holds (measured; docs/real-autopilots/guidance.md). Both requests are re-sent
        every sim second until the HEARTBEAT shows them (an ACK is what a loaded link loses, and
        the preflight checks refuse the arming for a while after the fix). VehicleError with the
        vehicle's last STATUSTEXT after ``timeout_sim_s``."""
        from ..errors import VehicleError
        C = mavlink
        self.before_takeoff(vehicle)
        alt = vehicle.home_alt() + alt_rel_m

        def poke() -> None:
            if not vehicle.in_mode("takeoff") and not vehicle.tm.armed:
                vehicle.conn.mav.command_long_send(vehicle.sysid, vehicle.compid, C.MAV_CMD_NAV_TAKEOFF, 0,
                                                   -1, 0, 0, math.nan, math.nan, math.nan, alt)
            elif not vehicle.tm.armed:
                vehicle.conn.mav.command_long_send(vehicle.sysid, vehicle.compid,
                                                   C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)

        try:
            vehicle.wait(lambda: vehicle.tm.armed and vehicle.in_mode("takeoff"), timeout_sim_s,
                         "armed in takeoff mode", error=VehicleError, poke=poke, poke_every_sim_s=1.0)
        except VehicleError as err:
            raise VehicleError(f"{err}" + (f" ({vehicle.tm.statustext[-1]})" if vehicle.tm.statustext else "")) from None

    # ------------------------------------------------------------------ guidance
    def guidance(self, vehicle: "Vehicle", frame: "LocalFrame", rate_hz: float,
                 take_control: Callable[[], bool]) -> Guidance:
        return PX4Guidance(self, vehicle, frame, rate_hz, take_control)


class AlongTrackSpeed:
    """The along-track speed loop (pure): PID on the along-track slot error (its rate: the slot's
    speed minus the own speed along the slot's track) around the slot's ground speed within ``SPEED_LOOP_RANGE_M`` of the slot, the ``fallback`` speed further out."""

    def __init__(self, kp: float = SPEED_KP, ki: float = SPEED_KI, kd: float = SPEED_KD) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.integral = 0.0
        self._last_t: float | None = None
        self._last_cmd: float | None = None

    def update(self, now: float, p: np.ndarray, v: np.ndarray, slot: "tuple[np.ndarray, np.ndarray] | None",
               fallback: float, lo: float, hi: float) -> float:
        """The speed (m/s, within ``lo``..``hi``) for own position ``p`` (ENU m) and velocity ``v``
        (ENU m/s), ``slot`` (position ENU m, velocity ENU m/s), at time ``now`` (s)."""
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now
        cmd = self._command(dt, p, v, slot, lo, hi)
        self._last_cmd = cmd
        return fallback if cmd is None else cmd

    def _command(self, dt, p, v, slot, lo, hi) -> float | None:
        if slot is None:
            return None
        # plain floats, operation for operation numpy's (floats.py: the same bits); a tick's
        # dozen numpy calls on 2-vectors cost more than the loop's arithmetic
        spx, spy = _xy(slot[0])
        svx, svy = _xy(slot[1])
        v_slot = float(hypot(svx, svy))
        ex, ey = spx - float(p[0]), spy - float(p[1])
        if v_slot < 1.0 or float(hypot(ex, ey)) > SPEED_LOOP_RANGE_M:
            return None
        ux, uy = svx / v_slot, svy / v_slot
        along = dot2(ex, ey, ux, uy)
        vx, vy = _xy(v)
        flown = dot2(vx, vy, ux, uy)
        damping = self.kd * (v_slot - flown)
        raw = v_slot + self.kp * along + damping + self.integral
        # anti-windup: not while clamped in the error's direction, nor upward while the vehicle
        # does not keep up with the last command (it is at its top speed)
        topped = along > 0 and self._last_cmd is not None and flown < self._last_cmd - SPEED_TRACK_TOL_MPS
        if not ((raw >= hi and along > 0) or (raw <= lo and along < 0) or topped):
            bound = max(1.0, SPEED_I_MAX_FRAC * v_slot)
            self.integral = float(min(max(self.integral + self.ki * along * dt, -bound), bound))
        return float(min(max(v_slot + self.kp * along + damping + self.integral, lo), hi))


def _floats3(a) -> tuple[float, float, float]:
    """A 3-vector (array, or a tuple of floats as the follower passes) as three floats."""
    if type(a) is tuple:
        return a  # type: ignore[return-value]
    if type(a) is np.ndarray:
        return tuple(a.tolist())  # type: ignore[return-value]
    return float(a[0]), float(a[1]), float(a[2])


def _xy(a) -> tuple[float, float]:
    """The first two items of a vector (array or sequence) as floats."""
    if type(a) is np.ndarray:
        return tuple(a[:2].tolist())  # type: ignore[return-value]
    return float(a[0]), float(a[1])


class PathStretch:
    """S-turns that lose along-track distance when the speed cannot (pure): the weave angle (rad,
    signed: the legs alternate) for a vehicle at its minimum speed ahead of its slot, else 0."""

    def __init__(self, max_deg: float = STRETCH_MAX_DEG, leg_s: float = STRETCH_LEG_S,
                 hold_s: float = STRETCH_HOLD_S) -> None:
        self.max_rad, self.leg_s, self.hold_s = math.radians(max_deg), leg_s, hold_s
        self._sign = 1.0
        self._flip_at: float | None = None
        self._since: float | None = None

    def angle(self, now: float, along_m: float, at_min_speed: bool, v_slot: float, v_own: float) -> float:
        """``along_m``: the along-track slot error (m, + = behind the slot); ``v_slot``/``v_own``:
        the slot's and the vehicle's horizontal speeds (m/s); ``now`` in s."""
        if along_m >= -STRETCH_START_M or not at_min_speed or v_slot < 1.0 or v_own < 1.0:
            self._flip_at = self._since = None
            return 0.0
        if self._since is None:
            self._since = now
        if now - self._since < self.hold_s:
            return 0.0
        if self._flip_at is None:
            self._flip_at = now + 0.5 * self.leg_s
        elif now >= self._flip_at:
            self._sign = -self._sign
            self._flip_at = now + self.leg_s
        # the along-track speed that loses the lead in STRETCH_CLOSE_S, at most a third of it
        want = v_slot - min(-along_m / STRETCH_CLOSE_S, v_slot / 3.0)
        c = min(max(want / v_own, math.cos(self.max_rad)), 1.0)
        return self._sign * math.acos(c)


class PX4Guidance(Guidance):
    """OFFBOARD: SET_POSITION_TARGET_GLOBAL_INT in path mode (position one tick ahead along the
    commanded velocity, its altitude ``ALT_LEAD_S`` ahead; velocity = the commanded one, of
    which PX4 uses the direction), streamed every tick (the keep-alive), and the speed through
    the trim-airspeed parameter.

    PX4 fixed-wing in OFFBOARD flies its trim airspeed whatever the setpoint says: every setpoint
    clears the cruise speed (so DO_CHANGE_SPEED is void) and path mode takes only the velocity's
    direction; a changed FW_AIRSPD_TRIM is flown at once, slewed at 1 m/s^2 (measured and read
    in PX4's source; docs/real-autopilots/guidance.md). The trim is therefore the output of a
    speed loop of our own (``AlongTrackSpeed``): within ``SPEED_LOOP_RANGE_M`` of the slot a PI on
    the along-track slot error around the slot's ground speed (``set_slot``), clamped to
    FW_AIRSPD_MIN..MAX; further out (or without a slot) the commanded speed. A changed trim goes
    out only where it cannot land in one of PX4's autosaves (``ParamChanges``),
    the last one again every ``TRIM_REFRESH_S``. Ahead of the slot with the trim at
    the minimum, the path's direction weaves (``PathStretch``): the only way left to drop back.
    ``release`` puts the trim back.
    """

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._offboard_at: float | None = None
        self._trim_sent: float | None = None
        self._next_trim = -1e9
        self._trim_refresh = -1e9
        self._trim_before: float | None = None
        self._mode_tries = 0
        self._speed = AlongTrackSpeed()
        self._stretch = PathStretch()
        self._pace: ParamChanges | None = None       # param_changes(vehicle), looked up once

    def start(self, fallback: tuple[float, float, float]) -> None:
        super().start(fallback)
        self._trim_before = self.vehicle.get_param(TRIM_PARAM)

    def set_slot(self, position, velocity) -> None:
        """The slot as plain floats (the speed loop and the weave read its numbers every tick)."""
        self.slot = (position.tolist() if type(position) is np.ndarray else position,
                     velocity.tolist() if type(velocity) is np.ndarray else velocity)

    def speed_command(self, now: float, p: np.ndarray, vel: np.ndarray) -> float:
        """The trim airspeed to fly this tick (m/s, within the speed limits)."""
        vx, vy, vz = _floats3(vel)
        fallback = self.clamp_speed(norm3(vx, vy, vz))
        lo, hi = self.speed_limits if self.speed_limits is not None else (0.0, math.inf)
        return self._speed.update(now, p, self._own_velocity(), self.slot, fallback, lo, hi)

    def _own_velocity(self) -> tuple[float, float, float]:
        """The vehicle's ENU velocity (``Vehicle.velocity_enu``'s numbers) as floats."""
        n, e, d = self.vehicle.tm.vel_f
        return e, n, -d

    def stretched(self, now: float, p: np.ndarray, vel: np.ndarray, speed: float) -> np.ndarray:
        """``vel`` turned by the ``PathStretch`` weave angle (unchanged unless the vehicle is ahead of
        its slot with ``speed`` at the minimum)."""
        if self.slot is None or self.speed_limits is None:
            return vel
        spx, spy = _xy(self.slot[0])
        svx, svy = _xy(self.slot[1])
        v_slot = float(hypot(svx, svy))
        if v_slot < 1.0:
            return vel
        along = dot2(spx - float(p[0]), spy - float(p[1]), svx / v_slot, svy / v_slot)
        ovx, ovy, _ = self._own_velocity()
        a = self._stretch.angle(now, along, speed <= self.speed_limits[0] + 1e-6, v_slot,
                                float(hypot(ovx, ovy)))
        if a == 0.0:
            return vel
        c, s_ = math.cos(a), math.sin(a)
        out = np.array(vel, float)
        out[0], out[1] = c * vel[0] - s_ * vel[1], s_ * vel[0] + c * vel[1]
        return out

    def send(self, now: float, p: np.ndarray, vel: np.ndarray) -> None:
        own = self.vehicle
        speed = self.speed_command(now, p, vel)
        vel = self.stretched(now, p, vel, speed)
        px, py, pz = _floats3(p)
        vx, vy, vz = _floats3(vel)
        # one tick ahead along the velocity, the altitude ALT_LEAD_S ahead (as p + vel / rate)
        target = self.frame.point_to_geodetic(px + vx / self.rate_hz, py + vy / self.rate_hz,
                                              pz + vz * ALT_LEAD_S)
        own.send_position_target(target, (vy, vx, -vz))        # enu_to_ned
        changed = self._trim_sent is None or abs(speed - self._trim_sent) > TRIM_DEADBAND_MPS
        pace = self._pace
        if pace is None:
            pace = self._pace = param_changes(own)
        pace.observe(now, own.tm.params)
        if now >= self._next_trim and changed and pace.may_change(now):
            self._next_trim = now + TRIM_PERIOD_S
            self._trim_refresh = now + TRIM_REFRESH_S
            own.tm.params.pop(TRIM_PARAM, None)
            own.set_param(TRIM_PARAM, speed, confirm=False)
            pace.sent(now, {TRIM_PARAM: speed})
            self._trim_sent = speed
        elif now >= self._trim_refresh and self._trim_sent is not None:
            # the value already sent, again (an unchanged value is never a hazard)
            self._trim_refresh = now + TRIM_REFRESH_S
            own.set_param(TRIM_PARAM, self._trim_sent, confirm=False)
        if own.in_mode("offboard"):
            self._offboard_at = None
            self._mode_tries = 0
        elif self._offboard_at is None:
            self._offboard_at = now + PRESTREAM_S
        elif now >= self._offboard_at:
            # fire and forget, confirmed from the HEARTBEAT on later ticks: a blocking wait
            # would starve the setpoint stream that OFFBOARD needs ("Switching to Offboard is
            # currently not available" on the real PX4)
            own.request_mode("offboard")
            self._mode_tries += 1
            if self._mode_tries % 5 == 0 and self.report is not None:
                self.report(f"OFFBOARD not entered after {self._mode_tries} requests; still streaming")
            self._offboard_at = now + OFFBOARD_RETRY_S

    def release(self) -> None:
        if self._trim_before is not None and self._trim_sent is not None:
            set_params_paced(self.vehicle, {TRIM_PARAM: self._trim_before})
            self._trim_sent = None
