"""The ``Autopilot`` base class: what a client needs to know of one autopilot family."""
from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Callable, ClassVar, Iterable, Sequence, Union

import numpy as np

from ..mission import MissionItem

if TYPE_CHECKING:
    from ..frames import GeoPoint, LocalFrame
    from ..mavlink.vehicle import Vehicle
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
    #: airspeed parameters (min, cruise/trim, max) the guidance clamps its speed command to
    airspeed_params: ClassVar[tuple[str, str, str]]
    #: serves MISSION_WRITE_PARTIAL_LIST (items replaced in place while the mission flies on;
    #: measured, docs/threat-announce.md); False: only a full upload replaces a mission
    partial_mission_write: ClassVar[bool] = False
    #: DO_REPOSITION's altitude (param 7) is taken as AMSL whatever the COMMAND_INT frame says, so
    #: a client sends it in MAV_FRAME_GLOBAL_INT (measured on PX4: docs/real-autopilots/guidance.md)
    reposition_alt_amsl: ClassVar[bool] = False
    #: its guided mode ("offboard") needs a setpoint stream and leaves it on a gap (PX4:
    #: COM_OF_LOSS_T, 1 sim-s in its SITL); a client keeps streaming while a mode change is confirmed
    offboard_stream: ClassVar[bool] = False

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

    # ------------------------------------------------------------------ takeoff
    def takeoff(self, vehicle: "Vehicle", alt_rel_m: float, timeout_sim_s: float = 30.0) -> None:
        """Get ``vehicle`` (a fixed wing on the ground) airborne, climbing to ``alt_rel_m`` above
        home, the way this family supports it. Returns once the climb-out is commanded and the
        vehicle is armed; the caller watches the altitude. VehicleError when refused."""
        raise NotImplementedError

    def before_takeoff(self, vehicle: "Vehicle", timeout_sim_s: float = 10.0) -> bool:
        """Prepare ``vehicle`` (disarmed, on the ground, position valid) for a takeoff, its own
        or a mission's takeoff item; True when something was done. Nothing for most families."""
        return False

    def set_climb_limits(self, vehicle: "Vehicle", climb_mps: float, sink_mps: float) -> dict[str, float]:
        """Make the autopilot's altitude controller climb and sink at up to ``climb_mps`` /
        ``sink_mps`` (the aircraft the mission was planned for), verified by the vehicle's echo;
        returns what was set (parameter -> value). VehicleError when the vehicle does not echo a
        value or holds another. Nothing for a family whose climb our SITL does not limit."""
        return {}

    # ------------------------------------------------------------------ guidance
    def guidance(self, vehicle: "Vehicle", frame: "LocalFrame", rate_hz: float,
                 take_control: Callable[[], bool]) -> "Guidance":
        """The strategy that turns a follower's commanded motion into messages for ``vehicle``.

        ``take_control()`` asks for the guided mode (OFFBOARD / GUIDED) and reports a refusal;
        the strategy decides when to call it."""
        raise NotImplementedError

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


class Guidance:
    """How one follower's desired motion becomes setpoints for one autopilot family.

    ``send`` is called once per follower tick with the follower's own position ``p`` (ENU m)
    and the commanded ground velocity ``vel`` (ENU m/s). The speed is clamped to the vehicle's
    own airspeed limits (read by ``start`` from ``Autopilot.airspeed_params``; the follower's
    limits when the vehicle does not answer).
    """

    def __init__(self, autopilot: Autopilot, vehicle: "Vehicle", frame: "LocalFrame", rate_hz: float,
                 take_control: Callable[[], bool]) -> None:
        self.autopilot, self.vehicle, self.frame = autopilot, vehicle, frame
        self.rate_hz = rate_hz
        self.take_control = take_control
        self.report: Callable[[str], None] | None = None    # the follower's event lines
        self.speed_limits: tuple[float, float] | None = None
        self.cruise: float | None = None
        #: the follower's slot this tick (position ENU m, velocity ENU m/s), from ``set_slot``
        self.slot: tuple[np.ndarray, np.ndarray] | None = None

    def start(self, fallback: tuple[float, float, float]) -> None:
        """Read the vehicle's (min, cruise, max) airspeed; ``fallback`` where it does not answer."""
        got = [self.vehicle.get_param(n) for n in self.autopilot.airspeed_params]
        lo, cr, hi = (g if g is not None and g > 0 else f for g, f in zip(got, fallback))
        if hi < lo:
            lo, hi = hi, lo
        self.speed_limits, self.cruise = (lo, hi), min(max(cr, lo), hi)

    def clamp_speed(self, speed: float) -> float:
        lo, hi = self.speed_limits if self.speed_limits is not None else (0.0, math.inf)
        return float(min(max(speed, lo), hi))

    def set_slot(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """The slot the follower is steering for this tick (ENU m, ENU m/s), given before ``send``:
        a strategy whose speed channel needs its own loop on the slot error uses it."""
        self.slot = (np.asarray(position, float), np.asarray(velocity, float))

    def send(self, now: float, p: np.ndarray, vel: np.ndarray) -> None:
        raise NotImplementedError

    def in_control(self) -> bool:
        """True while the vehicle flies our setpoints (its guided mode)."""
        return self.vehicle.in_mode("offboard")

    def release(self) -> None:
        """Undo what ``send`` changed on the vehicle beyond the setpoints (best effort)."""
