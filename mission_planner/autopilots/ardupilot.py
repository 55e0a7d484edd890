"""ArduPilot (ArduPlane) as a client sees it."""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .base import Autopilot, Guidance, ModeTarget

if TYPE_CHECKING:
    from ..frames import LocalFrame
    from ..mavlink.vehicle import Vehicle

#: GUIDED target this far ahead along the commanded velocity (sim s of flight) ...
LEAD_S = 10.0
#: ... but at least this many loiter radii: ArduPlane circles a GUIDED target once it is near
#: (measured: DO_REPOSITION onto a moving slot overflies it and circles; docs/real-autopilots/guidance.md)
LEAD_MIN_LOITER_RADII = 5.0
LEAD_MIN_M = 400.0
ALT_LEAD_S = 5.0           # the target's altitude is where the commanded climb reaches in this time
SPEED_DEADBAND_MPS = 0.5
REPOSITION_PERIOD_S = 0.2  # a new target at most this often (sim s)
#: ArduPlane's altitude-controller limits (m/s): the fastest climb and sink it demands
CLIMB_PARAM, SINK_PARAM = "TECS_CLMB_MAX", "TECS_SINK_MAX"


class ArduPilot(Autopilot):
    """ArduPlane: plane custom mode numbers, home at mission seq 0."""

    name: ClassVar[str] = "ardupilot"
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: ClassVar[dict[str, ModeTarget]] = {
        "mission": 10, "offboard": 15, "loiter": 12, "rtl": 11, "takeoff": 13}
    home_at_seq0: ClassVar[bool] = True
    unused_param: ClassVar[float] = 0.0
    airspeed_params: ClassVar[tuple[str, str, str]] = ("AIRSPEED_MIN", "AIRSPEED_CRUISE", "AIRSPEED_MAX")
    #: ArduPlane: start and end at most its item count (one item appended per write), each item
    #: stored as it arrives, the item being flown flies on (measured, docs/threat-announce.md)
    partial_mission_write: ClassVar[bool] = True

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        return (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.mode_target(mode)), 0.0)

    def in_mode(self, custom_mode: int, mode: str) -> bool:
        return mode in self.modes and custom_mode == self.modes[mode]

    # ------------------------------------------------------------------ storage model
    @property
    def storage(self):
        """What this family stores of a mission (measured; autopilots/storage.py)."""
        from .storage import ARDUPILOT_STORAGE
        return ARDUPILOT_STORAGE

    # ------------------------------------------------------------------ takeoff
    def takeoff(self, vehicle: "Vehicle", alt_rel_m: float, timeout_sim_s: float = 30.0) -> None:
        """TAKEOFF mode with TKOFF_ALT, then arm: a fixed-wing ArduPlane refuses a NAV_TAKEOFF
        *command* (MAV_RESULT_FAILED; only QuadPlanes serve it) and takes off in TAKEOFF mode
        (or in AUTO from a NAV_TAKEOFF item) once armed."""
        vehicle.set_param("TKOFF_ALT", float(alt_rel_m))
        vehicle.set_mode("takeoff")
        vehicle.arm(retry_sim_s=timeout_sim_s)

    def set_climb_limits(self, vehicle: "Vehicle", climb_mps: float, sink_mps: float) -> dict[str, float]:
        """TECS_CLMB_MAX = ``climb_mps``, TECS_SINK_MAX = ``sink_mps``, each confirmed by its
        PARAM_VALUE. ArduPlane's altitude controller demands no faster climb or sink than these
        (defaults 5 and 5 m/s), whatever the aircraft could do: a mission planned for another
        climb is flown at the planned one (measured; docs/real-autopilots/guidance.md)."""
        got = {}
        for name, value in ((CLIMB_PARAM, climb_mps), (SINK_PARAM, sink_mps)):
            vehicle.set_param(name, float(value), confirm=True)
            got[name] = float(value)
        return got

    # ------------------------------------------------------------------ guidance
    def guidance(self, vehicle: "Vehicle", frame: "LocalFrame", rate_hz: float,
                 take_control: Callable[[], bool]) -> Guidance:
        return ArduPilotGuidance(self, vehicle, frame, rate_hz, take_control)


class ArduPilotGuidance(Guidance):
    """GUIDED: COMMAND_INT DO_REPOSITION to a lead point ahead along the commanded velocity, and
    GUIDED_CHANGE_SPEED for its magnitude (ArduPlane takes only the altitude of
    SET_POSITION_TARGET_GLOBAL_INT in GUIDED; it flies the commanded airspeed)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._last_speed = -1.0
        self._next_target = -1e9
        self._next_mode_try = -1e9

    def start(self, fallback: tuple[float, float, float]) -> None:
        super().start(fallback)
        r = self.vehicle.get_param("WP_LOITER_RAD")
        self.loiter_radius = abs(r) if r else 0.0

    def send(self, now: float, p: np.ndarray, vel: np.ndarray) -> None:
        own = self.vehicle
        if not own.in_mode("offboard") and now >= self._next_mode_try:
            self._next_mode_try = now + 1.0
            self.take_control()
        if now < self._next_target:
            return
        self._next_target = now + REPOSITION_PERIOD_S
        vh = float(np.hypot(vel[0], vel[1]))
        lead_min = max(LEAD_MIN_M, LEAD_MIN_LOITER_RADII * getattr(self, "loiter_radius", 0.0))
        ahead = max(vh * LEAD_S, lead_min) / max(vh, 1e-6)
        target = np.array([p[0] + vel[0] * ahead, p[1] + vel[1] * ahead, p[2] + vel[2] * ALT_LEAD_S])
        own.reposition(self.frame.to_geodetic(target))
        speed = self.clamp_speed(float(np.linalg.norm(vel)))
        if abs(speed - self._last_speed) > SPEED_DEADBAND_MPS:
            own.change_speed(speed)
            self._last_speed = speed
