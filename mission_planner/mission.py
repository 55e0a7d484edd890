"""The one mission model: MAVLink mission items, independent of the autopilot family, and the one conversion
from a planned ENU path to items.

Every writer (``.waypoints``, ``.plan``) and both uploaders (pymavlink, mavsdk) start from a
``Mission`` and lay it out with the autopilot family's ``Autopilot.layout`` (``autopilots``),
the only place that knows where home goes:

* ArduPilot: item 0 is home (``MAV_CMD_NAV_WAYPOINT`` in ``MAV_FRAME_GLOBAL``, AMSL altitude),
  the mission proper follows from seq 1 -- what ArduPilot stores and returns on download.
* PX4: no home item; the mission starts at seq 0.

What the family then *stores* of those items (rounded, dropped params) is its storage model
(``autopilots/storage.py``).

Items hold exactly what goes on the wire (``MISSION_ITEM_INT``): lat/lon as 1e-7 degree integers
and params/altitude as float32 values, so a file round trip, an upload/download round trip and a
comparison are all exact.

Plan -> mission (``mission_from_waypoints``)::

    NAV_TAKEOFF        at the first waypoint, its altitude; param1 = climb pitch, param4 = the
                       first leg's heading, so the climb-out points along the first leg; launched
                       from the ground below that waypoint: ahead on the first leg, where the
                       climb ends (PX4 climbs out toward the item: ``_takeoff_point``)
    DO_CHANGE_SPEED    airspeed = cruise (optional)
    [form-up]          instead of the climb-out circle: NAV_WAYPOINT at the orbit's tangent
                       point, NAV_LOITER_UNLIM at the form-up centre (param3 = orbit radius,
                       positive = clockwise); the companion side ends the orbit with
                       MISSION_SET_CURRENT to the next item once the followers hold their
                       slots, where the orbit's tangent leaves for it; then NAV_WAYPOINTs on
                       the way out (a straight and an arc of the orbit's radius onto the path)
                       (docs/formation.md, "Form-up")
    NAV_WAYPOINT ...   every planned waypoint (with a form-up: from its rejoin waypoint),
                       MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, relative alt = geodetic alt - home alt
    end                NAV_LOITER_UNLIM at the goal | NAV_RETURN_TO_LAUNCH | NAV_LAND at the goal

The first waypoint is kept as a NAV_WAYPOINT after the takeoff because ArduPlane ends a takeoff
on reaching the altitude wherever it is; flying to the planned start first keeps the aircraft on
the planned (threat-free) path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Iterable, Literal, Sequence

import numpy as np

from .frames import GeoPoint, LocalFrame, enu_azimuth_to_ned_yaw
from .world import nearest_threat_is_left

if TYPE_CHECKING:  # only for annotations: the model does not need the threat world
    from .autopilots import Autopilot
    from .formation import FormUp
    from .scenario import Scenario
    from .world import World

__all__ = [
    "MissionItem", "Mission", "FenceCircle", "mission_from_waypoints", "split_climbs",
    "mission_for_scenario", "command_name", "frame_name", "is_known_command", "is_known_frame",
    "has_position",
    "MAV_CMD_NAV_WAYPOINT", "MAV_CMD_NAV_LOITER_UNLIM", "MAV_CMD_NAV_RETURN_TO_LAUNCH",
    "MAV_CMD_NAV_LAND", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_DO_CHANGE_SPEED", "MAV_CMD_NAV_LOITER_TO_ALT",
    "MAV_FRAME_GLOBAL", "MAV_FRAME_MISSION", "MAV_FRAME_GLOBAL_RELATIVE_ALT",
    "MAV_FRAME_GLOBAL_INT", "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT",
]

# MAVLink common-dialect numbers used by the model (values fixed by the MAVLink standard).
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_NAV_LOITER_TO_ALT = 31
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6

#: Frames whose x/y are a latitude/longitude (float frames carry them as 1e-7 ints on the INT wire).
_GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})

def _mav_enums() -> dict:
    # ardupilotmega includes common and adds ArduPilot's own commands: a file written by
    # Mission Planner may use either.
    from pymavlink.dialects.v20 import ardupilotmega
    return ardupilotmega.enums


def is_known_command(command: int) -> bool:
    """True for a MAV_CMD number of the common or ardupilotmega dialect."""
    entries = _mav_enums()["MAV_CMD"]
    return command in entries and not entries[command].name.endswith("ENUM_END")


def is_known_frame(frame: int) -> bool:
    """True for a MAV_FRAME number that is not reserved."""
    entries = _mav_enums()["MAV_FRAME"]
    return frame in entries and "RESERVED" not in entries[frame].name and \
        not entries[frame].name.endswith("ENUM_END")


def command_name(command: int) -> str:
    """``MAV_CMD_NAV_WAYPOINT`` for 16, ``MAV_CMD_<n>`` for an unknown number."""
    e = _mav_enums()["MAV_CMD"].get(command)
    return e.name if e is not None else f"MAV_CMD_{command}"


def frame_name(frame: int) -> str:
    e = _mav_enums()["MAV_FRAME"].get(frame)
    return e.name if e is not None else f"MAV_FRAME_{frame}"


def _f32(v: float) -> float:
    """The float32 value MAVLink carries (NaN stays NaN)."""
    return float(np.float32(v))


def has_position(frame: int) -> bool:
    """True when x/y of an item in this frame are latitude/longitude."""
    return frame in _GLOBAL_FRAMES


@dataclass(frozen=True)
class MissionItem:
    """One ``MISSION_ITEM_INT``: x/y are lat/lon in 1e-7 degrees, z the altitude (m) in ``frame``.

    Params and z are stored as the float32 values the wire carries, so comparisons are exact.
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0

    def __post_init__(self) -> None:
        for name in ("seq", "frame", "command", "current", "autocontinue", "x", "y"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("param1", "param2", "param3", "param4", "z"):
            object.__setattr__(self, name, _f32(getattr(self, name)))

    @property
    def lat(self) -> float:
        return self.x * 1e-7

    @property
    def lon(self) -> float:
        return self.y * 1e-7

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    def describe(self) -> str:
        """One line for logs and error messages."""
        where = f" at {self.lat:.7f}, {self.lon:.7f}, {self.z:g} m" if has_position(self.frame) else ""
        return f"#{self.seq} {command_name(self.command)}{where}"


@dataclass(frozen=True)
class FenceCircle:
    """A geofence circle (for ground-station display): centre lat/lon (deg), radius (m)."""

    lat: float
    lon: float
    radius: float
    inclusion: bool = False
    name: str = field(default="", compare=False)   # not stored by the .plan format


def _deg_to_e7(deg: float) -> int:
    return int(round(deg * 1e7))


@dataclass(frozen=True)
class Mission:
    """A mission independent of the autopilot family: items numbered from 0, no home item, plus home.

    ``home`` is the geodetic point relative altitudes refer to (None when unknown, e.g. a PX4
    download). ``fence`` and ``cruise_mps`` are carried for the ``.plan`` file only.
    """

    items: tuple[MissionItem, ...]
    home: GeoPoint | None = None
    cruise_mps: float | None = None
    fence: tuple[FenceCircle, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        # Renumber so seq always equals the index; "current" is a per-family upload detail.
        object.__setattr__(self, "items", tuple(
            replace(it, seq=i, current=0) for i, it in enumerate(self.items)))
        object.__setattr__(self, "fence", tuple(self.fence))

    def __len__(self) -> int:
        return len(self.items)

    def home_item(self) -> MissionItem:
        """ArduPilot's seq-0 home: NAV_WAYPOINT, MAV_FRAME_GLOBAL, AMSL altitude (zeros if unknown)."""
        h = self.home or GeoPoint(0.0, 0.0, 0.0)
        return MissionItem(seq=0, frame=MAV_FRAME_GLOBAL, command=MAV_CMD_NAV_WAYPOINT, current=0,
                           autocontinue=1, x=_deg_to_e7(h.lat), y=_deg_to_e7(h.lon), z=h.alt)

    def for_flavour(self, autopilot: "str | Autopilot") -> list[MissionItem]:
        """The items to upload or write for ``autopilot`` (an ``Autopilot`` or its name):
        ``autopilot.layout(self)``. Kept as a shorthand: many callers (tests, tools) use it."""
        from .autopilots import by_name
        return by_name(autopilot).layout(self)

    @classmethod
    def from_flavour(cls, items: Sequence[MissionItem], autopilot: "str | Autopilot", *,
                     cruise_mps: float | None = None,
                     fence: Iterable[FenceCircle] = (), home: GeoPoint | None = None) -> "Mission":
        """Inverse of ``for_flavour``: ``autopilot.unlayout(items, ...)``."""
        from .autopilots import by_name
        return by_name(autopilot).unlayout(items, cruise_mps=cruise_mps, fence=fence, home=home)

    def positions(self) -> list[tuple[int, float, float, float]]:
        """(seq, lat, lon, z) of every item that has a position (for drawing and checks)."""
        return [(it.seq, it.lat, it.lon, it.z) for it in self.items if has_position(it.frame)]


def _fence_from_world(world: "World") -> tuple[FenceCircle, ...]:
    """Each threat's ground footprint as an exclusion circle (the planning buffer is not added:
    the fence shows the threats themselves)."""
    frame = world.frame
    out = []
    for t in world.threats:
        lat, lon, _ = frame.to_geodetic(np.array([t.center[0], t.center[1], t.center[2]]))
        out.append(FenceCircle(float(lat), float(lon), float(t.radius), inclusion=False,
                               name=f"{t.kind} {t.name}"))
    return tuple(out)


def mission_from_waypoints(waypoints_enu: np.ndarray, frame: "LocalFrame | World", *,
                           cruise_mps: float | None, takeoff: bool = True,
                           end: Literal["loiter", "rtl", "land"] = "loiter",
                           change_speed: bool = True, home: GeoPoint | None = None,
                           takeoff_pitch_deg: float = 10.0,
                           loiter_radius_m: float = 0.0,
                           acceptance_radius_m: float = 0.0,
                           climb_out: Literal["direct", "loiter"] = "direct",
                           takeoff_alt_m: float = 100.0,
                           form_up: "FormUp | None" = None,
                           climb_step_m: float = 0.0) -> Mission:
    """Turn a planned path (``(W, 3)`` ENU metres) into a ``Mission``.

    ``frame`` is the ``LocalFrame`` of the ENU coordinates, or a ``World`` (its frame, and its
    threats become the ``.plan`` fence). ``home`` defaults to the frame's origin (the scenario's
    home): the reference of every relative altitude, and where the SITL vehicles keep home.
    ``loiter_radius_m``/``acceptance_radius_m`` of 0 leave the vehicle's defaults.

    ``climb_out="direct"``: NAV_TAKEOFF straight to the first waypoint's altitude. ``"loiter"``
    (for a launch from the ground below the first waypoint): NAV_TAKEOFF to ``takeoff_alt_m``,
    then NAV_LOITER_TO_ALT circling the first waypoint up to its altitude, then the rest of the
    path -- a fixed wing cannot climb hundreds of metres on the spot, and a straight climb-out
    would overfly the start and have to turn back through whatever lies beyond it.

    ``form_up`` (``formation.FormUp``: its ``entry`` points, orbit ``centre``, ``radius_m`` and
    direction, ``exit_route`` points, ``rejoin`` waypoint index): after the takeoff the way to an
    orbit the leader keeps until told to go on (``MISSION_SET_CURRENT``), the way out, then the
    planned path from waypoint ``rejoin``. It replaces the climb-out circle (the climb goes on
    along the way in and in the orbit) and points the takeoff at the first entry point.

    ``climb_step_m`` > 0 (``split_climbs``): legs after the climb-out that climb or sink more
    than this get waypoints in between, so an autopilot that climbs at its own limit to the
    next waypoint's height (PX4's, the bundled SITL's) keeps the planned gradient.
    """
    wp = np.asarray(waypoints_enu, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 3 or len(wp) < 1:
        raise ValueError(f"waypoints must be a non-empty (W, 3) array, got shape {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("waypoints contain non-finite values")
    if climb_out not in ("direct", "loiter"):
        raise ValueError(f"climb_out must be 'direct' or 'loiter', got {climb_out!r}")
    if end not in ("loiter", "rtl", "land"):
        raise ValueError(f"end must be 'loiter', 'rtl' or 'land', got {end!r}")
    if change_speed and (cruise_mps is None or not cruise_mps > 0):
        raise ValueError("change_speed needs a positive cruise_mps")

    fence: tuple[FenceCircle, ...] = ()
    if isinstance(frame, LocalFrame):
        local = frame
    else:
        local = frame.frame
        fence = _fence_from_world(frame)
    if home is None:
        home = local.origin
    lla = np.atleast_2d(local.to_geodetic(wp))

    def pos(i: int) -> dict:
        return dict(x=_deg_to_e7(lla[i, 0]), y=_deg_to_e7(lla[i, 1]), z=lla[i, 2] - home.alt)

    rel = MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items: list[MissionItem] = []
    if form_up is not None:
        rejoin = int(form_up.rejoin)
        if not 0 <= rejoin < len(wp) or not form_up.radius_m > 0:
            raise ValueError(f"form_up: rejoin {rejoin} outside 0..{len(wp) - 1} or radius "
                             f"{form_up.radius_m} <= 0")
        entry = np.asarray(form_up.entry, float).reshape(-1, 3)
        exit_route = np.asarray(form_up.exit_route, float).reshape(-1, 3)
    if takeoff:
        yaw_deg = 0.0
        toward = entry[0] if form_up is not None and len(entry) else (wp[1] if len(wp) > 1 else wp[0])
        if len(wp) > 1 or form_up is not None:
            d = toward - wp[0]
            if math.hypot(d[0], d[1]) > 0:
                azimuth = math.atan2(d[1], d[0])
                yaw_deg = math.degrees(float(enu_azimuth_to_ned_yaw(azimuth))) % 360.0
        first = pos(0)
        if climb_out == "loiter":
            first["z"] = min(float(takeoff_alt_m), first["z"])
        first = _takeoff_point(first, wp[0], toward, local, home, takeoff_pitch_deg)
        items.append(MissionItem(0, rel, MAV_CMD_NAV_TAKEOFF, param1=takeoff_pitch_deg,
                                 param4=yaw_deg, **first))
    if change_speed:
        # param1 0 = airspeed (a fixed wing flies airspeed), param3 -1 = throttle unchanged.
        items.append(MissionItem(0, MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED, param1=0.0,
                                 param2=float(cruise_mps), param3=-1.0))
    start = 0
    if climb_out == "loiter" and takeoff and form_up is None:
        # param1 1: leave only when heading toward the next waypoint; param2 radius (0 = default)
        radius = loiter_radius_m if loiter_radius_m > 0 else 0.0
        if fence and len(wp) > 1 and radius > 0 and not nearest_threat_is_left(frame, wp[0], wp[1]):
            radius = -radius          # negative: counter-clockwise
        items.append(MissionItem(0, rel, MAV_CMD_NAV_LOITER_TO_ALT, param1=1.0,
                                 param2=radius, **pos(0)))
        start = 1 if len(wp) > 1 else 0
    def at(p: np.ndarray) -> dict:
        g = np.atleast_2d(local.to_geodetic(np.asarray(p, float).reshape(1, 3)))[0]
        return dict(x=_deg_to_e7(g[0]), y=_deg_to_e7(g[1]), z=g[2] - home.alt)

    # what is flown as NAV_WAYPOINTs: ("wp", index) for a planned waypoint, ("pt", point) else
    flown: list = [("wp", i) for i in range(start, len(wp))]
    prev = wp[start - 1] if start > 0 else None
    if form_up is not None:
        for p in entry:
            items.append(MissionItem(0, rel, MAV_CMD_NAV_WAYPOINT, param2=acceptance_radius_m, **at(p)))
        # param3: radius, its sign the direction (positive = clockwise), as both families store it
        signed = float(round(form_up.radius_m)) * (1.0 if getattr(form_up, "clockwise", True) else -1.0)
        items.append(MissionItem(0, rel, MAV_CMD_NAV_LOITER_UNLIM, param3=signed, **at(form_up.centre)))
        flown = [("pt", p) for p in exit_route] + [("wp", i) for i in range(rejoin, len(wp))]
        exit_point = getattr(form_up, "exit_point", None)
        prev = None if exit_point is None else np.asarray(exit_point, float)
    if climb_step_m > 0 and prev is not None:
        split: list = []
        for kind, v in flown:
            q = wp[v] if kind == "wp" else v
            split += [("pt", m) for m in _climb_steps(prev, q, climb_step_m)]
            split.append((kind, v))
            prev = q
        flown = split
    for kind, v in flown:
        items.append(MissionItem(0, rel, MAV_CMD_NAV_WAYPOINT, param2=acceptance_radius_m,
                                 **(pos(v) if kind == "wp" else at(v))))
    last = len(wp) - 1
    if end == "loiter":
        items.append(MissionItem(0, rel, MAV_CMD_NAV_LOITER_UNLIM, param3=loiter_radius_m,
                                 **pos(last)))
    elif end == "rtl":
        items.append(MissionItem(0, MAV_FRAME_MISSION, MAV_CMD_NAV_RETURN_TO_LAUNCH))
    else:
        goal = pos(last)
        goal["z"] = 0.0  # land at the goal's ground point (relative alt 0 = home ground level)
        items.append(MissionItem(0, rel, MAV_CMD_NAV_LAND, **goal))
    return Mission(tuple(items), home=home, cruise_mps=cruise_mps, fence=fence)


def _takeoff_point(first: dict, launch: np.ndarray, toward: np.ndarray, local: LocalFrame,
                   home: GeoPoint, pitch_deg: float) -> dict:
    """Where the NAV_TAKEOFF item goes (``first``: at the first waypoint, the takeoff height).

    PX4 climbs a fixed wing out along the line from where it was launched to the takeoff item's
    position, and on its heading at the launch where that item is the launch point itself (the
    SIH airplane, launched facing north, climbed 200 m north before turning onto a first leg
    40 degrees east of it: measured). A mission launched from the ground below its first
    waypoint (home there) therefore puts the item ahead, on the first leg, where the climb at
    the takeoff pitch would end (no farther than the leg's end), so that the climb-out follows
    the planned leg whichever way the aircraft was launched. ArduPlane climbs out on its launch
    heading either way and ignores the item's position (docs/real-autopilots/missions.md)."""
    here = np.atleast_2d(local.to_enu(np.array([[home.lat, home.lon, home.alt]])))[0]
    d = np.asarray(toward, float)[:2] - np.asarray(launch, float)[:2]
    leg = math.hypot(d[0], d[1])
    if math.hypot(*(here[:2] - np.asarray(launch, float)[:2])) > 1.0 or leg < 1.0:
        return first                   # launched elsewhere: the item already gives the line
    run = float(first["z"]) / max(math.tan(math.radians(max(pitch_deg, 1.0))), 1e-3)
    p = np.array([launch[0], launch[1], 0.0])
    p[:2] += d / leg * min(run, leg)
    g = np.atleast_2d(local.to_geodetic(p.reshape(1, 3)))[0]
    return dict(first, x=_deg_to_e7(g[0]), y=_deg_to_e7(g[1]))


def split_climbs(points: np.ndarray, step_m: float, min_leg_m: float = 300.0) -> np.ndarray:
    """``points`` ``(W, 3)`` with every leg that climbs or sinks more than ``step_m`` cut into
    equal pieces that do not, none shorter than ``min_leg_m`` over the ground (a waypoint
    closer than a few acceptance radii is "reached" before the turn toward it began); pure
    geometry, the ground track is unchanged.

    Why: an autopilot that flies to each waypoint's height at its own climb limit (PX4's TECS,
    the bundled SITL) climbs a long leg at the start and levels off, steeper than planned; a
    follower with a smaller climb limit (the formation envelope's) falls behind its slot."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) < 2 or not step_m > 0:
        return pts.copy()
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        out += [_climb_steps(a, b, step_m, min_leg_m), b[None]]
    return np.vstack(out)


def _climb_steps(a: np.ndarray, b: np.ndarray, step_m: float, min_leg_m: float = 300.0) -> np.ndarray:
    """The points ``(K, 3)`` strictly between ``a`` and ``b`` that ``split_climbs`` inserts."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(math.ceil(abs(b[2] - a[2]) / step_m - 1e-9))
    if min_leg_m > 0:
        n = min(n, int(math.hypot(b[0] - a[0], b[1] - a[1]) // min_leg_m))
    n = max(1, n)
    return a + (np.arange(1, n)[:, None] / n) * (b - a)


def mission_for_scenario(waypoints_enu: np.ndarray, scenario: "Scenario", *,
                         end: Literal["loiter", "rtl", "land"] = "loiter",
                         change_speed: bool = True, takeoff: bool = True,
                         launch_below_start: bool = False, n_followers: int | None = None,
                         form_up: "FormUp | None" = None, climb_step_m: float = 0.0) -> Mission:
    """``mission_from_waypoints`` with the scenario's world, its formation speed (the leader's
    cruise, or a speed every follower can hold: ``Scenario.formation_speed``), climb angle and
    a loiter radius the aircraft can fly (1.2 x its minimum turn radius at cruise).

    ``launch_below_start``: the aircraft takes off from the ground point below the first
    waypoint (which becomes the mission's home) and circles up to it (``climb_out="loiter"``).
    ``n_followers``: how many of the scenario's followers fly (default: all it lists).
    """
    a = scenario.aircraft
    home = None
    if launch_below_start:
        wp0 = np.asarray(waypoints_enu, dtype=float)[0]
        lat, lon, alt = scenario.world.frame.to_geodetic(np.array([wp0[0], wp0[1], 0.0]))
        home = GeoPoint(float(lat), float(lon), float(alt))
    return mission_from_waypoints(
        waypoints_enu, scenario.world, cruise_mps=scenario.formation_speed(n_followers).speed_mps,
        takeoff=takeoff, end=end,
        change_speed=change_speed, home=home,
        takeoff_pitch_deg=round(math.degrees(math.atan(a.climb_gradient)), 1),
        loiter_radius_m=float(math.ceil(1.2 / a.kappa_max)),
        climb_out="loiter" if launch_below_start else "direct", form_up=form_up,
        climb_step_m=climb_step_m)
