"""PX4 as a client sees it."""
from __future__ import annotations

import math
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from .base import Autopilot, ModeTarget


class PX4(Autopilot):
    """PX4: (main, sub) modes packed in custom_mode bytes 2 and 3, no home item in missions."""

    name: ClassVar[str] = "px4"
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[str, ModeTarget]] = {
        "mission": (4, 4), "offboard": (6, 0), "loiter": (4, 3), "rtl": (4, 5), "takeoff": (4, 2)}
    home_at_seq0: ClassVar[bool] = False
    unused_param: ClassVar[float] = math.nan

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
