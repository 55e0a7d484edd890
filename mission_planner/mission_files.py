"""Mission files, read and written: QGC WPL 110 ``.waypoints`` and QGroundControl ``.plan``.

Both go through the one model (``mission.Mission``):

* ``.waypoints`` (MAVProxy, Mission Planner): the ArduPilot layout, row 0 is home (frame 0,
  AMSL), then ``INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE``, tab separated.
  Home, cruise speed and fence beyond that are not part of the format.
* ``.plan`` (QGroundControl, MAVSDK ``import_qgroundcontrol_mission``): JSON with the mission
  items (no home item), ``plannedHomePosition``, ``cruiseSpeed`` and the threats as exclusion
  circles in ``geoFence``.

Latitude/longitude are 1e-7 degree integers in the model. MAVProxy reads a file's degrees back
with ``int(deg * 1e7)`` (truncation), which loses one unit on ~6 % of coordinates written to
exactly 7 decimals; so coordinates are written with 9 decimals, 0.2e-7 degrees (2 mm) away from
zero, and every reader -- truncating (MAVProxy) or rounding (ours) -- recovers the integer.

Readers raise ``InputError`` (exit 2) naming the file and the line (``.waypoints``) or the JSON
field (``.plan``); nothing is returned, so nothing is sent, for a bad file.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .atomic import write_text_atomic
from .errors import InputError
from .frames import GeoPoint
from .mission import (FenceCircle, Mission, MissionItem, has_position, is_known_command,
                      is_known_frame, mission_for_scenario)

if TYPE_CHECKING:
    from .autopilots import Autopilot

__all__ = [
    "read_mission", "write_mission", "read_waypoints", "write_waypoints", "read_plan",
    "write_plan", "waypoints_text", "plan_text", "MISSION_SUFFIXES", "PLAN_WRITERS",
    "write_plan_mission",
]

WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = "INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE"
MISSION_SUFFIXES = (".waypoints", ".plan")
_MAV_TYPE_FIXED_WING = 1


def _ardupilot() -> "Autopilot":
    from .autopilots import ArduPilot
    return ArduPilot()


# ------------------------------------------------------------------ number formatting
def _e7_text(v: int) -> str:
    """Degrees text for a 1e-7 integer that both truncating and rounding readers map back."""
    if v == 0:
        return "0"
    return f"{(v + math.copysign(0.2, v)) / 1e7:.9f}"


def _e7_from(deg: float) -> int:
    return int(round(deg * 1e7))


def _f32_text(v: float) -> str:
    """Shortest text that reads back to the same float32 (``nan`` kept)."""
    return str(np.float32(v)) if math.isfinite(v) else ("nan" if math.isnan(v) else str(v))


def _xy_text(item: MissionItem, v: int) -> str:
    return _e7_text(v) if has_position(item.frame) else str(v)


# ------------------------------------------------------------------ .waypoints
def waypoints_text(mission: Mission) -> str:
    """The QGC WPL 110 text of ``mission`` (ArduPilot layout: home at row 0)."""
    lines = [WPL_HEADER]
    for it in _ardupilot().layout(mission):
        cols = [str(it.seq), str(it.current), str(it.frame), str(it.command),
                *(_f32_text(p) for p in it.params),
                _xy_text(it, it.x), _xy_text(it, it.y), _f32_text(it.z), str(it.autocontinue)]
        lines.append("\t".join(cols))
    return "\n".join(lines) + "\n"


def write_waypoints(mission: Mission, path: str | Path) -> None:
    """Write a QGC WPL 110 file atomically."""
    write_text_atomic(path, waypoints_text(mission))


class _RowReader:
    def __init__(self, src: str, lineno: int) -> None:
        self.src, self.lineno = src, lineno

    def fail(self, message: str, field: str | None = None) -> InputError:
        return InputError(message, file=self.src, line=self.lineno, field=field)

    def integer(self, text: str, name: str) -> int:
        try:
            return int(text)
        except ValueError:
            raise self.fail(f"{text!r} is not an integer", name) from None

    def number(self, text: str, name: str, *, allow_nan: bool = False) -> float:
        try:
            v = float(text)
        except ValueError:
            raise self.fail(f"{text!r} is not a number", name) from None
        if math.isinf(v) or (math.isnan(v) and not allow_nan):
            raise self.fail(f"{text!r} is not a finite number", name)
        return v


def _check_item(fail, command: int, frame: int, current: int, autocontinue: int,
                lat: float | None, lon: float | None) -> None:
    """Shared semantic checks; ``fail(message, field)`` builds the InputError."""
    if not is_known_command(command):
        raise fail(f"unknown command number {command}", "COMMAND")
    if not is_known_frame(frame):
        raise fail(f"unknown frame number {frame}", "FRAME")
    if current not in (0, 1):
        raise fail(f"must be 0 or 1, got {current}", "CURRENT")
    if autocontinue not in (0, 1):
        raise fail(f"must be 0 or 1, got {autocontinue}", "AUTOCONTINUE")
    if lat is not None and not -90.0 <= lat <= 90.0:
        raise fail(f"latitude {lat} out of range [-90, 90]", "LAT")
    if lon is not None and not -180.0 <= lon <= 180.0:
        raise fail(f"longitude {lon} out of range [-180, 180]", "LON")


def _parse_waypoints(text: str, src: str) -> Mission:
    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        raise InputError(f"empty file, not a mission (expected the header {WPL_HEADER!r})", file=src)
    header = lines[first].strip()
    if header != WPL_HEADER:
        if header.startswith("QGC WPL"):
            raise InputError(f"wrong header {header!r}: only {WPL_HEADER!r} is supported",
                             file=src, line=first + 1)
        raise InputError(f"not a mission file: first line {header[:40]!r} is not the header "
                         f"{WPL_HEADER!r}", file=src, line=first + 1)
    items: list[MissionItem] = []
    for i in range(first + 1, len(lines)):
        raw = lines[i].strip()
        if not raw or raw.startswith("#"):
            continue
        r = _RowReader(src, i + 1)
        cols = raw.split()
        if len(cols) != 12:
            raise r.fail(f"row has {len(cols)} columns, expected 12 ({WPL_COLUMNS})")
        seq = r.integer(cols[0], "INDEX")
        if seq != len(items):
            raise r.fail(f"INDEX {seq} out of sequence, expected {len(items)}", "INDEX")
        current, frame, command = (r.integer(cols[k], n) for k, n in
                                   ((1, "CURRENT"), (2, "FRAME"), (3, "COMMAND")))
        params = [r.number(cols[k], f"P{k - 3}", allow_nan=True) for k in range(4, 8)]
        autocontinue = r.integer(cols[11], "AUTOCONTINUE")
        positional = has_position(frame)
        if positional:
            lat, lon = r.number(cols[8], "LAT"), r.number(cols[9], "LON")
            x, y = _e7_from(lat), _e7_from(lon)
        else:
            lat = lon = None
            x = int(round(r.number(cols[8], "LAT")))
            y = int(round(r.number(cols[9], "LON")))
        z = r.number(cols[10], "ALT")
        _check_item(r.fail, command, frame, current, autocontinue, lat, lon)
        items.append(MissionItem(seq, frame, command, current, autocontinue, *params, x=x, y=y, z=z))
    if not items:
        raise InputError("no home row: a QGC WPL 110 mission has at least row 0 (home)",
                         file=src, line=first + 1)
    return _ardupilot().unlayout(items)


def read_waypoints(path: str | Path) -> Mission:
    """Read a QGC WPL 110 file (row 0 is home). ``InputError`` naming the file and line."""
    return _parse_waypoints(_read_text(path), str(path))


# ------------------------------------------------------------------ .plan
def _num_or_null(v: float) -> float | None:
    return None if math.isnan(v) else v


def plan_text(mission: Mission, *, firmware: "str | Autopilot" = "px4") -> str:
    """QGroundControl ``.plan`` JSON of ``mission`` (items without home, fence, cruise speed).

    ``firmware`` (an ``Autopilot`` or its name) only sets ``firmwareType``, the MAV_AUTOPILOT
    number QGroundControl uses to place home on upload.
    """
    from .autopilots import by_name
    firmware_type = by_name(firmware).mav_autopilot
    items = []
    for it in mission.items:
        if has_position(it.frame):
            lat, lon = float(_e7_text(it.x)), float(_e7_text(it.y))
        else:
            lat, lon = float(it.x), float(it.y)
        item: dict[str, Any] = {
            "type": "SimpleItem",
            "autoContinue": bool(it.autocontinue),
            "command": it.command,
            "doJumpId": it.seq + 1,
            "frame": it.frame,
            "params": [_num_or_null(p) for p in it.params] + [lat, lon, _num_or_null(it.z)],
        }
        if has_position(it.frame):
            item["Altitude"] = it.z
            item["AltitudeMode"] = 1 if it.frame in (3, 6) else 2   # 1 relative, 2 AMSL
            item["AMSLAltAboveTerrain"] = None
        items.append(item)
    home = mission.home or GeoPoint(0.0, 0.0, 0.0)
    doc = {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": firmware_type,
            "vehicleType": _MAV_TYPE_FIXED_WING,
            "cruiseSpeed": mission.cruise_mps if mission.cruise_mps is not None else 0,
            "hoverSpeed": 0,
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [home.lat, home.lon, home.alt],
            "items": items,
        },
        "geoFence": {
            "version": 2,
            "circles": [{"circle": {"center": [c.lat, c.lon], "radius": c.radius},
                         "inclusion": c.inclusion, "version": 1} for c in mission.fence],
            "polygons": [],
        },
        "rallyPoints": {"version": 2, "points": []},
    }
    return json.dumps(doc, indent=4) + "\n"


def write_plan(mission: Mission, path: str | Path, *, firmware: "str | Autopilot" = "px4") -> None:
    """Write a QGroundControl ``.plan`` atomically."""
    write_text_atomic(path, plan_text(mission, firmware=firmware))


class _JsonReader:
    """Typed access to a parsed ``.plan`` that names the file and the JSON field on every error."""

    def __init__(self, src: str) -> None:
        self.src = src

    def fail(self, message: str, field: str) -> InputError:
        return InputError(message, file=self.src, field=field)

    def number(self, v: Any, field: str, *, allow_null: bool = False) -> float:
        if v is None and allow_null:
            return math.nan
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(f"must be a finite number, got {v!r}", field)
        return float(v)

    def integer(self, v: Any, field: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"must be an integer, got {v!r}", field)
        return v


def _parse_plan(text: str, src: str) -> Mission:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"not a mission file: not valid JSON ({e.msg}, column {e.colno})",
                         file=src, line=e.lineno) from None
    r = _JsonReader(src)
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        got = doc.get("fileType") if isinstance(doc, dict) else type(doc).__name__
        raise r.fail(f"not a QGroundControl plan (fileType {got!r}, expected 'Plan')", "fileType")
    m = doc.get("mission")
    if not isinstance(m, dict):
        raise r.fail("missing or not an object", "mission")
    raw_items = m.get("items")
    if not isinstance(raw_items, list):
        raise r.fail("missing or not a list", "mission.items")
    items = [_plan_item(r, raw, i) for i, raw in enumerate(raw_items)]
    home = _plan_home(r, m.get("plannedHomePosition"))
    cruise = m.get("cruiseSpeed")
    cruise_mps = r.number(cruise, "mission.cruiseSpeed") if cruise is not None else None
    return Mission(tuple(items), home=home, cruise_mps=cruise_mps or None, fence=_plan_fence(r, doc))


def _plan_item(r: _JsonReader, raw: Any, i: int) -> MissionItem:
    """``mission.items[i]``: a SimpleItem -> ``MissionItem`` (positions in 1e-7 degrees)."""
    where = f"mission.items[{i}]"
    if not isinstance(raw, dict):
        raise r.fail("must be an object", where)
    if raw.get("type") != "SimpleItem":
        raise r.fail(f"unsupported item type {raw.get('type')!r} (only SimpleItem; complex "
                     f"items such as surveys must be converted in QGroundControl first)",
                     f"{where}.type")
    command = r.integer(raw.get("command"), f"{where}.command")
    frame = r.integer(raw.get("frame"), f"{where}.frame")
    params = raw.get("params")
    if not isinstance(params, list) or len(params) != 7:
        raise r.fail(f"must be a list of 7 numbers, got {params!r}", f"{where}.params")
    p = [r.number(v, f"{where}.params[{k}]", allow_null=True) for k, v in enumerate(params[:4])]
    auto = raw.get("autoContinue", True)
    if not isinstance(auto, bool):
        raise r.fail(f"must be true or false, got {auto!r}", f"{where}.autoContinue")
    positional = has_position(frame)
    lat = r.number(params[4], f"{where}.params[4]", allow_null=not positional)
    lon = r.number(params[5], f"{where}.params[5]", allow_null=not positional)
    z = r.number(params[6], f"{where}.params[6]", allow_null=not positional)
    lat, lon, z = (0.0 if math.isnan(v) else v for v in (lat, lon, z))

    def item_fail(message: str, field: str) -> InputError:
        col = {"COMMAND": "command", "FRAME": "frame", "AUTOCONTINUE": "autoContinue",
               "LAT": "params[4]", "LON": "params[5]"}.get(field, field)
        return r.fail(message, f"{where}.{col}")

    _check_item(item_fail, command, frame, 0, int(auto), lat if positional else None,
                lon if positional else None)
    x, y = (_e7_from(lat), _e7_from(lon)) if positional else (int(round(lat)), int(round(lon)))
    return MissionItem(i, frame, command, 0, int(auto), *p, x=x, y=y, z=z)


def _plan_home(r: _JsonReader, hp: Any) -> GeoPoint | None:
    """``mission.plannedHomePosition`` ([lat, lon, alt]; absent or all zero: unknown)."""
    if hp is None:
        return None
    if not isinstance(hp, list) or len(hp) != 3:
        raise r.fail(f"must be [lat, lon, alt], got {hp!r}", "mission.plannedHomePosition")
    lat, lon, alt = (r.number(v, f"mission.plannedHomePosition[{k}]") for k, v in enumerate(hp))
    if not -90.0 <= lat <= 90.0 or not -180.0 <= lon <= 180.0:
        raise r.fail(f"lat/lon out of range: {hp!r}", "mission.plannedHomePosition")
    return GeoPoint(lat, lon, alt) if (lat, lon, alt) != (0.0, 0.0, 0.0) else None


def _plan_fence(r: _JsonReader, doc: dict) -> tuple[FenceCircle, ...]:
    """``geoFence.circles`` (its polygons are not read)."""
    gf = doc.get("geoFence") or {}
    circles = gf.get("circles", []) if isinstance(gf, dict) else None
    if not isinstance(circles, list):
        raise r.fail("must be a list", "geoFence.circles")
    fence: list[FenceCircle] = []
    for k, c in enumerate(circles):
        where = f"geoFence.circles[{k}]"
        try:
            (clat, clon), radius = c["circle"]["center"], c["circle"]["radius"]
        except (KeyError, TypeError, ValueError):
            raise r.fail("must be {circle: {center: [lat, lon], radius}, inclusion}", where) from None
        fence.append(FenceCircle(r.number(clat, f"{where}.circle.center[0]"),
                                 r.number(clon, f"{where}.circle.center[1]"),
                                 r.number(radius, f"{where}.circle.radius"),
                                 inclusion=bool(c.get("inclusion", False))))
    return tuple(fence)


def read_plan(path: str | Path) -> Mission:
    """Read a QGroundControl ``.plan``. ``InputError`` naming the file and the JSON field."""
    return _parse_plan(_read_text(path), str(path))


# ------------------------------------------------------------------ dispatch
def _read_text(path: str | Path) -> str:
    src = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("no such file", file=src) from None
    except IsADirectoryError:
        raise InputError("is a directory, not a mission file", file=src) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=src) from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError("not a mission file (not UTF-8 text)", file=src) from None


def read_mission(path: str | Path) -> Mission:
    """Read a ``.plan`` or QGC WPL 110 file, told apart by content (JSON or the WPL header)."""
    text = _read_text(path)
    src = str(path)
    if text.lstrip().startswith("{"):
        return _parse_plan(text, src)
    return _parse_waypoints(text, src)


def write_mission(mission: Mission, path: str | Path, *,
                  firmware: "str | Autopilot" = "px4") -> None:
    """Write ``mission`` as ``.waypoints`` or ``.plan`` by the file's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".waypoints":
        write_waypoints(mission, path)
    elif suffix == ".plan":
        write_plan(mission, path, firmware=firmware)
    else:
        raise InputError(f"unknown mission file type {suffix or '(none)'!r} "
                         f"(use {' or '.join(MISSION_SUFFIXES)})", file=str(path))


# ------------------------------------------------------------------ plan -o FILE.waypoints|.plan
def write_plan_mission(plan, scenario, path: str | Path) -> None:
    """``plan`` command writer: the plan's waypoints as the scenario's mission file."""
    write_mission(mission_for_scenario(plan.waypoints, scenario), path)


#: Mission formats of ``mission-planner plan -o FILE``: suffix -> writer(plan, scenario, path).
PLAN_WRITERS: dict[str, Callable[[Any, Any, Path], None]] = {
    suffix: write_plan_mission for suffix in MISSION_SUFFIXES}
