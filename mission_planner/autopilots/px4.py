"""PX4 as a client sees it."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ..frames import enu_to_ned
from .base import Autopilot, Guidance, ModeTarget

if TYPE_CHECKING:
    from ..frames import LocalFrame
    from ..mavlink.vehicle import Vehicle

PRESTREAM_S = 1.0          # stream setpoints this long (sim s) before asking for OFFBOARD
OFFBOARD_RETRY_S = 2.0     # ask again this often while the HEARTBEAT does not show it
TRIM_PARAM = "FW_AIRSPD_TRIM"
TRIM_DEADBAND_MPS = 0.1
TRIM_PERIOD_S = 0.2        # a new trim airspeed at most this often (sim s)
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
#: the setpoint's altitude is where the commanded climb gets in this time: fixed-wing PX4 flies
#: a path-mode setpoint's altitude through its altitude controller (TECS, time constant
#: FW_T_ALT_TC, 5 s by default), not the velocity's vertical part
ALT_LEAD_S = 4.0


class PX4(Autopilot):
    """PX4: (main, sub) modes packed in custom_mode bytes 2 and 3, no home item in missions."""

    name: ClassVar[str] = "px4"
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[str, ModeTarget]] = {
        "mission": (4, 4), "offboard": (6, 0), "loiter": (4, 3), "rtl": (4, 5), "takeoff": (4, 2)}
    home_at_seq0: ClassVar[bool] = False
    unused_param: ClassVar[float] = math.nan
    airspeed_params: ClassVar[tuple[str, str, str]] = ("FW_AIRSPD_MIN", TRIM_PARAM, "FW_AIRSPD_MAX")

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
    def takeoff(self, vehicle: "Vehicle", alt_rel_m: float, timeout_sim_s: float = 30.0) -> None:
        """MAV_CMD_NAV_TAKEOFF (param7 AMSL: home + ``alt_rel_m``), then arm; confirmed from the
        HEARTBEAT (takeoff mode, armed), not from COMMAND_ACKs.

        PX4 accepts NAV_TAKEOFF while disarmed and waits in its takeoff mode for the arming, then
        climbs out and holds (measured; docs/real-autopilots/guidance.md). Both requests are re-sent
        every sim second until the HEARTBEAT shows them (an ACK is what a loaded link loses, and
        the preflight checks refuse the arming for a while after the fix). VehicleError with the
        vehicle's last STATUSTEXT after ``timeout_sim_s``."""
        from ..errors import VehicleError
        C = mavlink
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
        slot_p, slot_v = np.asarray(slot[0], float), np.asarray(slot[1], float)
        v_slot = float(np.hypot(slot_v[0], slot_v[1]))
        err = (slot_p - np.asarray(p, float))[:2]
        if v_slot < 1.0 or float(np.hypot(*err)) > SPEED_LOOP_RANGE_M:
            return None
        u = slot_v[:2] / v_slot
        along = float(err @ u)
        flown = float(np.asarray(v, float)[:2] @ u)
        damping = self.kd * (v_slot - flown)
        raw = v_slot + self.kp * along + damping + self.integral
        # anti-windup: not while clamped in the error's direction, nor upward while the vehicle
        # does not keep up with the last command (it is at its top speed)
        topped = along > 0 and self._last_cmd is not None and flown < self._last_cmd - SPEED_TRACK_TOL_MPS
        if not ((raw >= hi and along > 0) or (raw <= lo and along < 0) or topped):
            bound = max(1.0, SPEED_I_MAX_FRAC * v_slot)
            self.integral = float(np.clip(self.integral + self.ki * along * dt, -bound, bound))
        return float(min(max(v_slot + self.kp * along + damping + self.integral, lo), hi))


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
    FW_AIRSPD_MIN..MAX; further out (or without a slot) the commanded speed. The trim goes out
    when it changes and every ``TRIM_REFRESH_S`` regardless. ``release`` puts the trim back.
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

    def start(self, fallback: tuple[float, float, float]) -> None:
        super().start(fallback)
        self._trim_before = self.vehicle.get_param(TRIM_PARAM)

    def speed_command(self, now: float, p: np.ndarray, vel: np.ndarray) -> float:
        """The trim airspeed to fly this tick (m/s, within the speed limits)."""
        fallback = self.clamp_speed(float(np.linalg.norm(vel)))
        lo, hi = self.speed_limits if self.speed_limits is not None else (0.0, math.inf)
        return self._speed.update(now, p, self.vehicle.velocity_enu(), self.slot, fallback, lo, hi)

    def send(self, now: float, p: np.ndarray, vel: np.ndarray) -> None:
        own = self.vehicle
        ahead = p + vel / self.rate_hz
        ahead[2] = p[2] + vel[2] * ALT_LEAD_S
        target = self.frame.to_geodetic(ahead)
        own.send_position_target(target, enu_to_ned(vel))
        speed = self.speed_command(now, p, vel)
        changed = self._trim_sent is None or abs(speed - self._trim_sent) > TRIM_DEADBAND_MPS
        if (now >= self._next_trim and changed) or now >= self._trim_refresh:
            self._next_trim = now + TRIM_PERIOD_S
            self._trim_refresh = now + TRIM_REFRESH_S
            own.set_param(TRIM_PARAM, speed, confirm=False)
            self._trim_sent = speed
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
            self.vehicle.set_param(TRIM_PARAM, self._trim_before, confirm=True)
            self._trim_sent = None
