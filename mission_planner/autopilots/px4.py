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
TRIM_DEADBAND_MPS = 0.25
TRIM_PERIOD_S = 0.2        # a new trim airspeed at most this often (sim s)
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


class PX4Guidance(Guidance):
    """OFFBOARD: SET_POSITION_TARGET_GLOBAL_INT in path mode (position one tick ahead along the
    commanded velocity, its altitude ``ALT_LEAD_S`` ahead; velocity = the commanded one, of
    which PX4 uses the direction), streamed every tick (the keep-alive), and the speed through
    the trim-airspeed parameter.

    PX4 fixed-wing in OFFBOARD flies its trim airspeed whatever the setpoint says: the velocity's
    magnitude is ignored (only its direction is used) and DO_CHANGE_SPEED is cleared by the next
    setpoint; a changed FW_AIRSPD_TRIM is flown at once (measured; docs/real-autopilots/guidance.md).
    ``release`` puts the trim back.
    """

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._offboard_at: float | None = None
        self._trim_sent: float | None = None
        self._next_trim = -1e9
        self._trim_before: float | None = None
        self._mode_tries = 0

    def start(self, fallback: tuple[float, float, float]) -> None:
        super().start(fallback)
        self._trim_before = self.vehicle.get_param(TRIM_PARAM)

    def send(self, now: float, p: np.ndarray, vel: np.ndarray) -> None:
        own = self.vehicle
        ahead = p + vel / self.rate_hz
        ahead[2] = p[2] + vel[2] * ALT_LEAD_S
        target = self.frame.to_geodetic(ahead)
        own.send_position_target(target, enu_to_ned(vel))
        speed = self.clamp_speed(float(np.linalg.norm(vel)))
        if now >= self._next_trim and (self._trim_sent is None or abs(speed - self._trim_sent) > TRIM_DEADBAND_MPS):
            self._next_trim = now + TRIM_PERIOD_S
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
