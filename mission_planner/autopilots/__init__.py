"""One client-side class per autopilot family, chosen from the HEARTBEAT.

Everything that differs between ArduPilot and PX4 *as seen from a client* lives in a subclass of
``Autopilot``: mode numbers and how a HEARTBEAT's ``custom_mode`` is matched, the mission layout
(ArduPilot keeps home at seq 0, PX4 has no home item), the storage model (how the autopilot
normalises a mission it stores, see ``storage``), takeoff and the guidance strategy of a
follower. Nothing outside this package compares autopilot names; callers ask the object.

The numbers are our own knowledge of the two families (the ones MAVSDK, MAVProxy and
QGroundControl send; docs/mavlink.md). They are deliberately not shared with ``sitl_sim``, whose
flavour table is the vehicle's side: the two tables check each other in the tests.
"""
from __future__ import annotations

from .base import Autopilot, Guidance, ModeTarget
from .ardupilot import ArduPilot
from .px4 import PX4

__all__ = ["Autopilot", "Guidance", "ModeTarget", "ArduPilot", "PX4", "AUTOPILOTS", "NAMES",
           "by_name", "for_autopilot_id", "for_heartbeat"]

#: One instance per family; the first whose ``mav_autopilot`` matches wins, PX4 serves the rest.
AUTOPILOTS: tuple[Autopilot, ...] = (ArduPilot(), PX4())
NAMES: tuple[str, ...] = tuple(a.name for a in AUTOPILOTS)


def by_name(name: "str | Autopilot") -> Autopilot:
    """The autopilot called ``name`` ('ardupilot' | 'px4'); an ``Autopilot`` is returned as is.

    ValueError names the known ones.
    """
    if isinstance(name, Autopilot):
        return name
    for a in AUTOPILOTS:
        if isinstance(name, str) and name.lower() == a.name:
            return a
    raise ValueError(f"unknown autopilot {name!r} (expected one of: {', '.join(NAMES)})")


def for_autopilot_id(autopilot: int) -> Autopilot:
    """HEARTBEAT.autopilot -> its family: ArduPilot for MAV_AUTOPILOT_ARDUPILOTMEGA, else PX4
    (PX4 and generic autopilots use the PX4 mode layout, as MAVSDK assumes)."""
    for a in AUTOPILOTS:
        if a.mav_autopilot == autopilot:
            return a
    return AUTOPILOTS[-1]


def for_heartbeat(heartbeat) -> Autopilot:
    """The family of the autopilot that sent ``heartbeat``."""
    return for_autopilot_id(int(heartbeat.autopilot))
