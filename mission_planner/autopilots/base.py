"""The ``Autopilot`` base class: what a client needs to know of one autopilot family."""
from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, ClassVar, Iterable, Sequence, Union

from ..mission import MissionItem

if TYPE_CHECKING:
    from ..frames import GeoPoint
    from ..mission import FenceCircle, Mission
    from .storage import Refusal, StorageModel

#: A mode as the family numbers it: ArduPilot a custom mode number, PX4 (main, sub).
ModeTarget = Union[int, tuple[int, int]]

#: Mode names every family provides (the client's vocabulary).
MODE_NAMES = ("mission", "offboard", "loiter", "rtl", "takeoff")


class Autopilot:
    """Per-family behaviour, seen from a client. Subclasses fill the class attributes."""

    name: ClassVar[str]
    mav_autopilot: ClassVar[int]            # HEARTBEAT.autopilot value
    modes: ClassVar[dict[str, ModeTarget]]  # client mode name -> the family's number(s)
    home_at_seq0: ClassVar[bool]            # mission item 0 is home (ArduPilot)
    unused_param: ClassVar[float]           # what this family's clients put in unused params

    def __repr__(self) -> str:
        return f"<autopilot {self.name}>"

    def __str__(self) -> str:
        return self.name

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Autopilot) and other.name == self.name

    def __hash__(self) -> int:
        return hash(self.name)

    # ------------------------------------------------------------------ modes
    def mode_target(self, mode: str) -> ModeTarget:
        """The family's number(s) for ``mode``; ValueError for a mode it does not have."""
        try:
            return self.modes[mode]
        except KeyError:
            raise ValueError(f"{self.name} has no mode {mode!r} "
                             f"(known: {', '.join(self.modes)})") from None

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1-3 (base mode flags, custom mode, custom sub mode)."""
        raise NotImplementedError

    def in_mode(self, custom_mode: int, mode: str) -> bool:
        """True when a HEARTBEAT ``custom_mode`` is ``mode``."""
        raise NotImplementedError

    def mode_name(self, custom_mode: int) -> str | None:
        """The client mode name of a HEARTBEAT ``custom_mode`` (None if none of ours)."""
        for name in self.modes:
            if self.in_mode(custom_mode, name):
                return name
        return None

    # ------------------------------------------------------------------ mission layout
    def layout(self, mission: "Mission") -> list[MissionItem]:
        """The items to upload or write: seq 0..n-1 and exactly one current=1 (the first).

        Families with home at seq 0 get ``mission.home_item()`` in front.
        """
        if self.home_at_seq0:
            items = [mission.home_item()] + [replace(it, seq=i + 1) for i, it in enumerate(mission.items)]
        else:
            items = list(mission.items)
        return [replace(it, current=1 if i == 0 else 0) for i, it in enumerate(items)]

    def unlayout(self, items: Sequence[MissionItem], *, cruise_mps: float | None = None,
                 fence: "Iterable[FenceCircle]" = (), home: "GeoPoint | None" = None) -> "Mission":
        """Inverse of ``layout``: a family's item 0 home becomes ``home`` (all-zero = unknown)."""
        from ..frames import GeoPoint
        from ..mission import Mission
        items = list(items)
        if self.home_at_seq0 and items:
            h = items[0]
            if (h.x, h.y, h.z) != (0, 0, 0.0):
                home = GeoPoint(h.lat, h.lon, h.z)
            items = items[1:]
        return Mission(tuple(items), home=home, cruise_mps=cruise_mps, fence=tuple(fence))

    # ------------------------------------------------------------------ storage model
    # (what the family stores of a mission it accepts: autopilots/storage.py)
    @property
    def storage(self) -> "StorageModel":
        """This family's storage table."""
        raise NotImplementedError

    def normalise(self, items: Sequence[MissionItem],
                  vehicle_home: "tuple[float, float, float] | None" = None) -> list[MissionItem]:
        """The items (laid out for this family) as the vehicle will report them on download."""
        return self.storage.normalise(items, vehicle_home)

    def refusal(self, items: Sequence[MissionItem]) -> "Refusal | None":
        """Why this family would refuse ``items`` (a ``Refusal``: MAV_MISSION_RESULT, item), or None."""
        return self.storage.refusal(items)
