"""Scenario files: TOML, loaded and validated into a ``Scenario``; the bundled ones by name.

The bundled scenarios live in ``missions/`` and ship as the package ``mission_planner.missions``;
``resolve_scenario`` is the one place that turns a command's scenario argument (a bundled name
such as ``scenario1``, or a path) into a file, never relative to a guessed folder.

The schema (names are a contract, see README "Scenario format")::

    name, description
    [world]      size_m = [x, y, z], home = {lat, lon, alt_amsl_m}
    [mission]    start_m, goal_m, planning_buffer_m
    [aircraft]   cruise_mps, min_speed_mps, max_speed_mps, max_bank_deg, max_climb_mps, max_sink_mps
    [formation]  offsets_m = [[x_right, y_forward, z_up], ...]   (leader body frame)
                 or, per follower (not both, at most MAX_FOLLOWERS):
    [[formation.followers]]   offset_m = [x_right, y_forward, z_up]
    [formation.followers.aircraft]   any [aircraft] key: overrides it for this follower
    [[threats]]  kind = "radar" | "aaa", name, center_m, radius_m, (aaa) height_m,
                 (optional) appears_at_s = T: a pop-up threat, see below

A threat with ``appears_at_s`` is a *pop-up*: it exists from T sim seconds after the leader's
mission starts, and nobody knows of it before then. ``Scenario.world`` holds only the threats
known at the start (what the planner, the leader and the followers start with);
``Scenario.popups`` the pop-ups with their times; ``Scenario.full_world`` every threat (what the
report counts entries against, each pop-up from its appearance on).

Every table rejects keys it does not know (a misspelt or newer key would silently mean
something else). Every error is an ``InputError`` naming the file and the field.
"""
from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .frames import GeoPoint
from .world import AAA, Radar, Threat, World

__all__ = ["AircraftLimits", "PopupThreat", "Scenario", "FormationSpeed", "formation_speed", "formation_envelope", "MAX_FOLLOWERS", "load_scenario", "scenario_from_dict", "resolve_scenario",
           "bundled_scenarios", "bundled_dir", "DEFAULT_SCENARIO"]

G = 9.80665

#: the package that holds the bundled scenarios (the repository's ``missions/`` folder)
BUNDLED_PACKAGE = "mission_planner.missions"
#: what a command uses when no scenario is given
DEFAULT_SCENARIO = "scenario1"
#: most followers a scenario (and a demo) may have
MAX_FOLLOWERS = 8
#: speed margin (m/s) the formation speed keeps from every aircraft's min and max speed, when
#: the common speed band is wide enough: a follower catches up or drops back only with headroom
SPEED_HEADROOM_MPS = 10.0


@dataclass(frozen=True)
class AircraftLimits:
    """Limits that the planner, the SITL and the follower all respect (the ``[aircraft]`` table)."""

    cruise_mps: float = 60.0
    min_speed_mps: float = 45.0
    max_speed_mps: float = 80.0
    max_bank_deg: float = 45.0
    max_climb_mps: float = 10.0
    max_sink_mps: float = 10.0

    @property
    def climb_gradient(self) -> float:
        """Max |dz| per metre flown horizontally when climbing at cruise speed."""
        return self.max_climb_mps / self.cruise_mps

    @property
    def sink_gradient(self) -> float:
        """Max |dz| per metre flown horizontally when descending at cruise speed."""
        return self.max_sink_mps / self.cruise_mps

    @property
    def kappa_max(self) -> float:
        """Max path curvature at cruise: g*tan(bank)/V^2 (1/m)."""
        return G * math.tan(math.radians(self.max_bank_deg)) / self.cruise_mps ** 2

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class PopupThreat:
    """A threat that appears ``appears_at_s`` sim seconds after the leader's mission starts."""

    threat: Threat
    appears_at_s: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the world, the mission, the aircraft and the formation."""

    name: str
    description: str
    world: World
    start: np.ndarray
    goal: np.ndarray
    aircraft: AircraftLimits
    offsets: np.ndarray          # (F, 3) leader body frame: x right, y forward, z up
    source: str = "<memory>"
    #: per-follower limits, one per offset (empty: every follower has ``aircraft``)
    follower_aircraft: tuple[AircraftLimits, ...] = ()
    popups: tuple[PopupThreat, ...] = ()     # unknown to everyone until they appear

    def aircraft_of(self, i: int) -> AircraftLimits:
        """Limits of follower ``i`` (0-based); followers beyond the listed ones fly ``aircraft``."""
        if 0 <= i < len(self.follower_aircraft):
            return self.follower_aircraft[i]
        return self.aircraft

    def formation_speed(self, n_followers: int | None = None) -> "FormationSpeed":
        """The leader's speed for this formation (see ``formation_speed``)."""
        n = len(self.offsets) if n_followers is None else n_followers
        return formation_speed(self.aircraft, [self.aircraft_of(i) for i in range(n)])

    @property
    def full_world(self) -> World:
        """The world with every threat, pop-ups included (same buffer and home)."""
        if not self.popups:
            return self.world
        return replace(self.world, threats=self.world.threats + tuple(p.threat for p in self.popups))

    @property
    def home(self) -> GeoPoint:
        return self.world.home

    @property
    def planning_buffer(self) -> float:
        return self.world.buffer

    @property
    def formation_extent(self) -> float:
        """Largest follower offset norm (m); 0 with no followers."""
        return float(np.linalg.norm(self.offsets, axis=1).max()) if len(self.offsets) else 0.0

    def straight_line_length(self) -> float:
        return float(np.linalg.norm(self.goal - self.start))


@dataclass(frozen=True)
class FormationSpeed:
    """The speed the leader flies so that every follower can hold its slot, and why."""

    speed_mps: float
    feasible: bool            # some speed leaves every aircraft within its own speed range
    note: str                 # one line for the plan / report


def formation_speed(leader: AircraftLimits, followers: list[AircraftLimits]) -> FormationSpeed:
    """A leader speed every follower can hold, with headroom to catch up and to drop back.

    The common band is [max of the min speeds, min of the max speeds] over every aircraft; the
    speed keeps ``SPEED_HEADROOM_MPS`` (or half the band, if narrower) from both ends and is
    otherwise the slowest cruise speed of the formation (a follower holds its own cruise best).
    With no follower that is the leader's cruise. If the band is empty no common speed exists:
    the leader flies its cruise and ``feasible`` is False, with the reason in ``note``.
    """
    every = [leader] + list(followers)
    lo = max(a.min_speed_mps for a in every)
    hi = min(a.max_speed_mps for a in every)
    want = min(a.cruise_mps for a in every)
    if lo > hi:
        slow = min(range(len(every)), key=lambda k: every[k].max_speed_mps)
        fast = max(range(len(every)), key=lambda k: every[k].min_speed_mps)
        name = lambda k: "the leader" if k == 0 else f"follower {k}"   # noqa: E731
        return FormationSpeed(leader.cruise_mps, False,
                              f"no common speed: {name(slow)} flies at most {hi:g} m/s, "
                              f"{name(fast)} at least {lo:g} m/s; the leader flies its cruise "
                              f"{leader.cruise_mps:g} m/s and some slots cannot be held")
    h = min(SPEED_HEADROOM_MPS, (hi - lo) / 2.0)
    speed = float(min(max(want, lo + h), hi - h))
    note = (f"formation speed {speed:g} m/s (common band {lo:g}..{hi:g} m/s, headroom {h:g} m/s)")
    return FormationSpeed(speed, True, note)


def _formation_kappa(v: float, x: float, a: AircraftLimits) -> float:
    """Largest leader path curvature (1/m) at speed ``v`` that a follower with limits ``a`` at
    lateral offset ``x`` (m, either side: the leader turns both ways) can follow in its slot.

    Outside the turn the slot flies radius R + x at v (R + x) / R: within max speed and within
    the bank limit (kappa (1 + kappa x) <= g tan(bank) / v^2); inside, v (R - x) / R must stay
    above the min speed."""
    c = G * math.tan(math.radians(a.max_bank_deg)) / v ** 2
    if x <= 1e-9:
        return c
    bank = (-1.0 + math.sqrt(1.0 + 4.0 * x * c)) / (2.0 * x)
    outside = max(a.max_speed_mps / v - 1.0, 0.0) / x
    inside = max(1.0 - a.min_speed_mps / v, 0.0) / x
    return min(bank, outside, inside)


def formation_envelope(sc: "Scenario", n_followers: int | None = None,
                       offsets: np.ndarray | None = None) -> AircraftLimits:
    """The limits the leader's path must keep so that every follower can hold its slot: cruise
    at the formation speed, the smallest climb and sink rates, and a bank limit whose curvature
    at that speed every slot can follow (``_formation_kappa``). ``offsets`` (default: the
    scenario's) are the slots actually flown. With no follower: the scenario's aircraft."""
    n = len(sc.offsets) if n_followers is None else n_followers
    if n == 0:
        return sc.aircraft
    offs = sc.offsets if offsets is None else np.asarray(offsets, float).reshape(-1, 3)
    v = sc.formation_speed(n).speed_mps
    every = [sc.aircraft] + [sc.aircraft_of(i) for i in range(n)]
    kappa = _formation_kappa(v, 0.0, sc.aircraft)
    for i in range(n):
        x = abs(float(offs[i][0])) if i < len(offs) else 0.0
        kappa = min(kappa, _formation_kappa(v, x, sc.aircraft_of(i)))
    bank = math.degrees(math.atan(kappa * v ** 2 / G))
    return AircraftLimits(cruise_mps=v, min_speed_mps=min(v, max(a.min_speed_mps for a in every)),
                          max_speed_mps=max(v, min(a.max_speed_mps for a in every)),
                          max_bank_deg=bank, max_climb_mps=min(a.max_climb_mps for a in every),
                          max_sink_mps=min(a.max_sink_mps for a in every))


class _Reader:
    """Typed field access that names the file and the dotted field on every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, message: str) -> InputError:
        return InputError(message, file=self.source, field=field)

    def table(self, data: dict, key: str, where: str = "") -> dict:
        field = f"{where}{key}"
        if key not in data:
            raise self.fail(field, "missing table")
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(field, "must be a table")
        return value

    def number(self, data: dict, key: str, where: str, *, required: bool = True,
               default: float | None = None, positive: bool = False,
               nonneg: bool = False) -> float:
        field = f"{where}{key}"
        if key not in data:
            if required:
                raise self.fail(field, "missing field")
            return float(default)  # type: ignore[arg-type]
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(field, f"must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(field, f"must be > 0, got {v!r}")
        if nonneg and v < 0:
            raise self.fail(field, f"must be >= 0, got {v!r}")
        return float(v)

    def vector(self, data: dict, key: str, where: str, n: int = 3) -> np.ndarray:
        field = f"{where}{key}"
        if key not in data:
            raise self.fail(field, "missing field")
        v = data[key]
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise self.fail(field, f"must be a list of {n} finite numbers, got {v!r}")
        return np.asarray(v, dtype=float)

    def string(self, data: dict, key: str, where: str, default: str | None = None) -> str:
        field = f"{where}{key}"
        if key not in data:
            if default is None:
                raise self.fail(field, "missing field")
            return default
        if not isinstance(data[key], str):
            raise self.fail(field, f"must be a string, got {data[key]!r}")
        return data[key]

    def only(self, data: dict, known: tuple[str, ...], where: str) -> None:
        """Reject any key of ``data`` outside ``known`` (``where`` is the table's dotted prefix)."""
        for key in data:
            if key not in known:
                raise self.fail(f"{where}{key}", f"unknown field (known: {', '.join(known)})")


_TOP_FIELDS = ("name", "description", "world", "mission", "aircraft", "formation", "threats")
_WORLD_FIELDS = ("size_m", "home")
_HOME_FIELDS = ("lat", "lon", "alt_amsl_m")
_MISSION_FIELDS = ("start_m", "goal_m", "planning_buffer_m")
_FORMATION_FIELDS = ("offsets_m", "followers")
_FOLLOWER_FIELDS = ("offset_m", "aircraft")
_THREAT_FIELDS = {"radar": ("kind", "name", "center_m", "radius_m", "appears_at_s"),
                  "aaa": ("kind", "name", "center_m", "radius_m", "height_m", "appears_at_s")}


_AIRCRAFT_FIELDS = tuple(AircraftLimits.__dataclass_fields__)


def _threat(r: _Reader, t: Any, i: int) -> tuple[Threat, float | None]:
    """One ``[[threats]]`` entry and its ``appears_at_s`` (None: known from the start)."""
    where = f"threats[{i}]."
    if not isinstance(t, dict):
        raise r.fail(f"threats[{i}]", "must be a table")
    kind = r.string(t, "kind", where)
    if kind not in _THREAT_FIELDS:
        raise r.fail(f"{where}kind", f"unknown threat kind {kind!r} (expected 'radar' or 'aaa')")
    r.only(t, _THREAT_FIELDS[kind], where)
    name = r.string(t, "name", where, default=f"T{i + 1}")
    center = r.vector(t, "center_m", where)
    radius = r.number(t, "radius_m", where, positive=True)
    appears = (r.number(t, "appears_at_s", where, nonneg=True) if "appears_at_s" in t else None)
    if kind == "radar":
        return Radar(name, tuple(float(c) for c in center), radius), appears
    if kind == "aaa":
        height = r.number(t, "height_m", where, positive=True)
        return AAA(name, tuple(float(c) for c in center), radius, height), appears
    raise AssertionError(kind)            # unreachable: kinds checked above


def _aircraft(r: _Reader, a: Any, where: str, base: AircraftLimits) -> AircraftLimits:
    """An ``[aircraft]``-style table over ``base`` (missing keys keep ``base``'s values)."""
    if not isinstance(a, dict):
        raise r.fail(where, "must be a table")
    r.only(a, _AIRCRAFT_FIELDS, f"{where}.")
    limits = AircraftLimits(**{
        k: r.number(a, k, f"{where}.", required=False, default=getattr(base, k), positive=True)
        for k in _AIRCRAFT_FIELDS})
    if not limits.min_speed_mps <= limits.cruise_mps <= limits.max_speed_mps:
        bad = next((k for k in ("cruise_mps", "min_speed_mps", "max_speed_mps") if k in a), "cruise_mps")
        raise r.fail(f"{where}.{bad}", f"cruise_mps {limits.cruise_mps:g} must lie within "
                                       f"[min_speed_mps {limits.min_speed_mps:g}, "
                                       f"max_speed_mps {limits.max_speed_mps:g}]")
    if limits.max_bank_deg >= 90.0:
        raise r.fail(f"{where}.max_bank_deg", f"must be < 90, got {limits.max_bank_deg}")
    return limits


def _formation(r: _Reader, f: Any, aircraft: AircraftLimits
               ) -> tuple[np.ndarray, tuple[AircraftLimits, ...]]:
    """``[formation]``: (offsets ``(F, 3)``, per-follower limits, empty with ``offsets_m``)."""
    if not isinstance(f, dict):
        raise r.fail("formation", "must be a table")
    r.only(f, _FORMATION_FIELDS, "formation.")
    if "offsets_m" in f and "followers" in f:
        raise r.fail("formation.followers", "give either offsets_m or [[formation.followers]], not both")
    follower_aircraft: tuple[AircraftLimits, ...] = ()
    if "followers" in f:
        raw = f["followers"]
        if not isinstance(raw, list) or not all(isinstance(x, dict) for x in raw):
            raise r.fail("formation.followers", "must be an array of tables ([[formation.followers]])")
        rows, limits = [], []
        for i, entry in enumerate(raw):
            where = f"formation.followers[{i}]."
            r.only(entry, _FOLLOWER_FIELDS, where)
            rows.append(r.vector(entry, "offset_m", where))
            limits.append(_aircraft(r, entry.get("aircraft", {}), f"{where}aircraft", aircraft))
        offsets = np.array(rows, dtype=float).reshape(-1, 3)
        follower_aircraft = tuple(limits)
        field = "formation.followers"
    else:
        raw = f.get("offsets_m", [])
        if not isinstance(raw, list):
            raise r.fail("formation.offsets_m", "must be a list of [x, y, z] offsets")
        offsets = np.array([r.vector({f"offsets_m[{i}]": o}, f"offsets_m[{i}]", "formation.")
                            for i, o in enumerate(raw)], dtype=float).reshape(-1, 3)
        field = "formation.offsets_m"
    if len(offsets) > MAX_FOLLOWERS:
        raise r.fail(field, f"at most {MAX_FOLLOWERS} followers, got {len(offsets)}")
    return offsets, follower_aircraft


def scenario_from_dict(data: dict, source: str = "<memory>") -> Scenario:
    """Validate a parsed scenario mapping; raises ``InputError`` naming ``source`` and the field."""
    r = _Reader(source)
    r.only(data, _TOP_FIELDS, "")
    name = r.string(data, "name", "", default=Path(source).stem)
    description = r.string(data, "description", "", default="")
    w = r.table(data, "world")
    r.only(w, _WORLD_FIELDS, "world.")
    size = r.vector(w, "size_m", "world.")
    if np.any(size <= 0):
        raise r.fail("world.size_m", f"every size must be > 0, got {size.tolist()}")
    home_t = r.table(w, "home", "world.")
    r.only(home_t, _HOME_FIELDS, "world.home.")
    lat = r.number(home_t, "lat", "world.home.")
    lon = r.number(home_t, "lon", "world.home.")
    alt = r.number(home_t, "alt_amsl_m", "world.home.")
    if not -90.0 <= lat <= 90.0:
        raise r.fail("world.home.lat", f"must be within [-90, 90], got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise r.fail("world.home.lon", f"must be within [-180, 180], got {lon}")
    m = r.table(data, "mission")
    r.only(m, _MISSION_FIELDS, "mission.")
    start = r.vector(m, "start_m", "mission.")
    goal = r.vector(m, "goal_m", "mission.")
    buffer = r.number(m, "planning_buffer_m", "mission.", required=False, default=0.0, nonneg=True)

    aircraft = _aircraft(r, data.get("aircraft", {}), "aircraft", AircraftLimits())
    offsets, follower_aircraft = _formation(r, data.get("formation", {}), aircraft)

    raw_threats = data.get("threats", [])
    if not isinstance(raw_threats, list):
        raise r.fail("threats", "must be an array of tables ([[threats]])")
    entries = [_threat(r, t, i) for i, t in enumerate(raw_threats)]
    names = [t.name for t, _ in entries]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise r.fail(f"threats[{i}].name", f"duplicate threat name {n!r}")

    threats = tuple(t for t, at in entries if at is None)
    popups = tuple(PopupThreat(t, at) for t, at in entries if at is not None)
    world = World(tuple(size.tolist()), threats, GeoPoint(lat, lon, alt), buffer)
    # start and goal are checked against the threats known at the start: a pop-up may cover
    # either (then no safe path exists once it appears, and the leader must say so and hold)
    for label, p in (("start_m", start), ("goal_m", goal)):
        field = f"mission.{label}"
        if not world.in_box(p)[0]:
            raise r.fail(field, f"{p.tolist()} lies outside the world box {size.tolist()}")
        idx, d, _ = world.nearest_threat(p)
        if len(threats) and d[0] <= 0.0:
            raise r.fail(field, f"{p.tolist()} lies inside threat {threats[idx[0]].name!r} "
                                f"inflated by the planning buffer {buffer:g} m "
                                f"(signed distance {d[0]:.1f} m)")
    return Scenario(name, description, world, start, goal, aircraft, offsets, source,
                    follower_aircraft, popups)


def bundled_dir() -> Path:
    """The folder of the bundled scenarios, wherever the package is installed."""
    try:
        return Path(str(importlib.resources.files(BUNDLED_PACKAGE)))
    except ModuleNotFoundError:
        # an editable install made before missions/ became a package (reinstall to fix):
        # the source tree's folder, found from this file, never from the current folder
        return Path(__file__).resolve().parent.parent / "missions"


def bundled_scenarios() -> dict[str, Path]:
    """Name -> file of every bundled scenario (``scenario1``, ...), sorted by name."""
    return {p.stem: p for p in sorted(bundled_dir().glob("*.toml"))}


def resolve_scenario(name_or_path: str | Path) -> Path:
    """The scenario file a command's argument names: an existing file, else a bundled name.

    ``scenario1`` (or ``scenario1.toml``, when no such file is in the current folder) is the
    bundled one; anything else is a path. A name that is neither gives an ``InputError``
    (exit 2) listing the bundled scenarios.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    text = str(name_or_path)
    bare = path.parent == Path(".") and not text.startswith(".")     # no folder in it
    bundled = bundled_scenarios()
    if bare:
        name = path.stem if path.suffix == ".toml" else text
        if name in bundled:
            return bundled[name]
    if path.exists():
        return path                       # a folder or a device: load_scenario says what is wrong
    known = ", ".join(bundled) or "none found"
    if bare and not path.suffix:
        raise InputError(f"unknown scenario {text!r} (bundled: {known}; or give the path of a "
                         ".toml file)", field="scenario")
    raise InputError(f"no such file (bundled scenarios: {known})", file=text)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario (a TOML file or a bundled name, see ``resolve_scenario``);
    ``InputError`` (exit 2) on any problem."""
    path = resolve_scenario(path)
    src = str(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise InputError("no such file", file=src) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=src) from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError("not a text (UTF-8) file", file=src) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML: {e}", file=src) from None
    return scenario_from_dict(data, source=src)
