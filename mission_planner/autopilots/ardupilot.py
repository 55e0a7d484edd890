"""ArduPilot (ArduPlane) as a client sees it."""
from __future__ import annotations

from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from .base import Autopilot, ModeTarget


class ArduPilot(Autopilot):
    """ArduPlane: plane custom mode numbers, home at mission seq 0."""

    name: ClassVar[str] = "ardupilot"
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: ClassVar[dict[str, ModeTarget]] = {
        "mission": 10, "offboard": 15, "loiter": 12, "rtl": 11, "takeoff": 13}
    home_at_seq0: ClassVar[bool] = True
    unused_param: ClassVar[float] = 0.0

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
