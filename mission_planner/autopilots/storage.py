"""How each autopilot family stores a mission it accepted: the one, table-driven storage model.

An autopilot does not hold the items it was sent: it converts each into its own record and
rebuilds a MISSION_ITEM_INT from that record on download. What survives is per command and per
family, measured on the real ArduPlane 4.7-dev and PX4 1.16-dev SITL builds
(``tests/peer/probe_missions.py``; docs/real-autopilots/missions.md has the tables):

* ArduPlane keeps params in small integers (uint8/uint16 fields, a sign bit for the loiter
  direction, a flag for cross-track), drops what it has no field for, stores altitudes in whole
  centimetres (truncated), reports location commands in frame 0 (AMSL) or 3 (relative) and
  everything else in frame 0 with x/y/z zero, always reports autocontinue 1, and replaces item
  0 with its own home. It refuses a NaN in a param it reads (MAV_MISSION_INVALID_PARAMn) and
  commands it does not know (MAV_MISSION_UNSUPPORTED).
* PX4 keeps float32 params except a few it drops and the yaws it keeps in radians, stores relative/AMSL frames as their INT
  variants (3 -> 6, 0 -> 5), keeps autocontinue and NaN, and refuses the whole mission when one
  item is a command it cannot fly (LOITER_TURNS, DO_SET_SERVO, DO_LAND_START: measured).

``StorageModel.normalise`` maps the items we send to the items the vehicle will report;
``StorageModel.refusal`` says, before anything is sent, whether the vehicle would refuse them.
A verifier compares the download with the normalised items: any difference the model does not
explain is a real failure. ``sitl_sim`` holds its own copy of these facts (the vehicle's side);
the tests check the two against each other and against the measured readback.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from ..mission import MissionItem, command_name, is_known_command

__all__ = ["StorageModel", "Refusal", "ARDUPILOT_STORAGE", "PX4_STORAGE", "PARAM_RULES"]

# MAV_MISSION_RESULT values (MAVLink common)
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_INVALID_PARAM1 = 6


def _f32(v: float) -> float:
    return float(np.float32(v))


def _trunc(v: float) -> float:
    """A C cast of a float to an integer field: toward zero; NaN -> 0."""
    return float(math.trunc(v)) if math.isfinite(v) else 0.0


def _uint(bits: int) -> Callable[[float], float]:
    top = float((1 << bits) - 1)

    def rule(v: float) -> float:
        return min(max(_trunc(v), 0.0), top)
    return rule


def _turns_radius(v: float) -> float:
    # ArduPlane packs LOITER_TURNS' radius in one byte: metres up to 255, above that in tens
    # of metres (measured: 350.5 -> 350)
    r = _trunc(abs(v))
    if r > 255:
        r = min(255.0, float(int(r) // 10)) * 10.0
    return -r if v < 0 else r


_DEG2RAD = np.float32(math.pi) / np.float32(180.0)
_RAD2DEG = np.float32(180.0) / np.float32(math.pi)


def _yaw_deg(v: float) -> float:
    # PX4 keeps a yaw in radians (float32) and converts it back to degrees on download:
    # 45.25 -> 45.249996 (measured; the exact float32 operations reproduce every probe value)
    if not math.isfinite(v):
        return v
    return float(np.float32(np.float32(np.float32(v) * _DEG2RAD) * _RAD2DEG))


#: Param rules by name (the tables below use the names: easy to read against the docs).
PARAM_RULES: dict[str, Callable[[float], float]] = {
    "keep": lambda v: v,
    "zero": lambda v: 0.0,
    "int": _trunc,                                  # signed integer field
    "uint8": _uint(8),
    "uint16": _uint(16),
    "sign": lambda v: -1.0 if v < 0 else 1.0,       # only a direction survives
    "flag": lambda v: 1.0 if v > 0 else 0.0,        # a 0/1 bit (e.g. cross-track exit)
    "turns_radius": _turns_radius,
    "yaw_deg": _yaw_deg,                            # degrees -> float32 radians -> degrees
}


@dataclass(frozen=True)
class Refusal:
    """Why a vehicle would refuse a mission: the MAV_MISSION_RESULT it answers and the item."""

    code: int
    seq: int
    reason: str

    @property
    def code_name(self) -> str:
        from ..mavlink.mission_transfer import mission_result_name
        return mission_result_name(self.code)

    def __str__(self) -> str:
        return f"{self.code_name} for item {self.seq}: {self.reason}"


@dataclass(frozen=True)
class StorageModel:
    """One family's storage: per-command param rules, frame mapping, altitude resolution."""

    family: str
    #: command -> rules for param1..4 (names of PARAM_RULES); commands absent keep their params
    params: Mapping[int, tuple[str, str, str, str]]
    #: commands stored with a position: their frame goes through ``frames``; the others are
    #: reported in ``positionless_frame`` (None: as sent) with x/y/z zero when ``zero_positionless``
    location_commands: frozenset[int]
    frames: Mapping[int, int]
    positionless_frame: int | None
    zero_positionless: bool
    alt_cm: bool                          # altitudes truncated to whole centimetres
    autocontinue_always_1: bool
    home_at_seq0: bool                    # item 0 is replaced by the vehicle's home
    refused: Mapping[int, int] = field(default_factory=dict)   # command -> MAV_MISSION_RESULT
    refuse_unknown: bool = True           # commands outside the MAVLink dialects
    #: NaN refused in every param, except these (command -> param indices 1..4 allowed NaN)
    nan_refused: bool = False
    nan_allowed: Mapping[int, frozenset[int]] = field(default_factory=dict)
    jump_target_checked: bool = False     # DO_JUMP to an item past the end: MAV_MISSION_ERROR
    fence_params: tuple[str, str, str, str] = ("keep", "zero", "zero", "zero")
    fence_frame: int | None = None        # None: kept
    fence_autocontinue: int = 0

    # ---------------------------------------------------------------- refusal
    def refusal(self, items: Sequence[MissionItem]) -> Refusal | None:
        """The first reason the vehicle would refuse ``items`` (laid out for it), or None."""
        n = len(items)
        for i, it in enumerate(items):
            if self.home_at_seq0 and i == 0:
                continue
            if it.command in self.refused:
                return Refusal(self.refused[it.command], i,
                               f"{self.family} does not accept {command_name(it.command)} "
                               f"in a mission (it refuses the whole mission)")
            if self.refuse_unknown and not is_known_command(it.command):
                return Refusal(MAV_MISSION_UNSUPPORTED, i,
                               f"command {it.command} is not a MAVLink command {self.family} knows")
            if self.nan_refused:
                allowed = self.nan_allowed.get(it.command, frozenset())
                for k, p in enumerate(it.params, start=1):
                    if math.isnan(p) and k not in allowed:
                        return Refusal(MAV_MISSION_INVALID_PARAM1 + k - 1, i,
                                       f"{self.family} refuses NaN in param{k} of "
                                       f"{command_name(it.command)}")
            if self.jump_target_checked and it.command == 177 and \
                    not (math.isfinite(it.param1) and int(it.param1) < n):
                return Refusal(MAV_MISSION_ERROR, i,
                               f"DO_JUMP to item {it.param1:g}, past the mission's end ({n} items)")
        return None

    # ---------------------------------------------------------------- normalise
    def normalise_item(self, it: MissionItem) -> MissionItem:
        """What the vehicle reports for a mission item it stored (``seq`` kept)."""
        rules = self.params.get(it.command, ("keep",) * 4)
        p = [_f32(PARAM_RULES[r](v)) for r, v in zip(rules, it.params)]
        frame, x, y, z = it.frame, it.x, it.y, it.z
        if it.command in self.location_commands:
            frame = self.frames.get(frame, frame)
            if self.alt_cm:
                z = _cm(z)
        else:
            if self.positionless_frame is not None:
                frame = self.positionless_frame
            if self.zero_positionless:
                x, y, z = 0, 0, 0.0
        auto = 1 if self.autocontinue_always_1 else it.autocontinue
        return replace(it, frame=frame, param1=p[0], param2=p[1], param3=p[2], param4=p[3],
                       x=x, y=y, z=z, autocontinue=auto)

    def home_item(self, lat: float, lon: float, alt_amsl: float) -> MissionItem:
        """The item 0 a home-at-seq-0 family reports for a vehicle home."""
        it = MissionItem(0, 0, 16, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=alt_amsl)
        return replace(it, z=_cm(it.z)) if self.alt_cm else it

    def normalise(self, items: Sequence[MissionItem],
                  vehicle_home: tuple[float, float, float] | None = None) -> list[MissionItem]:
        """The items the vehicle will report after accepting ``items`` (its layout).

        Home at seq 0 becomes ``vehicle_home`` (lat, lon, alt AMSL) when given, else the item
        sent (a verifier then checks only that item 0 is a home waypoint).
        """
        out = []
        for i, it in enumerate(items):
            if self.home_at_seq0 and i == 0:
                if vehicle_home is not None:
                    out.append(replace(self.home_item(*vehicle_home), seq=it.seq,
                                       current=it.current))
                else:
                    out.append(it)
                continue
            out.append(self.normalise_item(it))
        return out

    def normalise_fence(self, items: Sequence[MissionItem]) -> list[MissionItem]:
        """Fence items (mission_type FENCE) as the vehicle reports them."""
        out = []
        for it in items:
            p = [_f32(PARAM_RULES[r](v)) for r, v in zip(self.fence_params, it.params)]
            frame = it.frame if self.fence_frame is None else self.fence_frame
            out.append(replace(it, frame=frame, param1=p[0], param2=p[1], param3=p[2],
                               param4=p[3], autocontinue=self.fence_autocontinue))
        return out


def _cm(z: float) -> float:
    # ArduPilot: int32 alt_cm = z * 100.0f (float32 product, truncated), reported as
    # alt_cm * 0.01f (a float32 product: 95259 cm -> 952.58997, not 952.59003 -- measured)
    if not math.isfinite(z):
        return z
    cm = math.trunc(float(np.float32(z) * np.float32(100.0)))
    return float(np.float32(cm) * np.float32(0.01))


# MAV_CMD numbers (MAVLink common)
_WAYPOINT, _LOITER_UNLIM, _LOITER_TURNS, _LOITER_TIME, _RTL, _LAND, _TAKEOFF = 16, 17, 18, 19, 20, 21, 22
_LOITER_TO_ALT, _DELAY, _CONDITION_DELAY, _DO_JUMP, _DO_CHANGE_SPEED = 31, 93, 112, 177, 178
_DO_SET_SERVO, _DO_LAND_START = 183, 189
_NAV_CONTINUE_AND_CHANGE_ALT, _NAV_SPLINE_WAYPOINT, _DO_SET_HOME, _DO_SET_ROI = 30, 82, 179, 201

ARDUPILOT_STORAGE = StorageModel(
    family="ArduPilot",
    params={
        _WAYPOINT: ("zero", "uint8", "uint8", "zero"),          # hold dropped; accept/pass m
        _LOITER_UNLIM: ("zero", "zero", "int", "zero"),          # signed radius
        _LOITER_TURNS: ("uint8", "zero", "turns_radius", "flag"),
        _LOITER_TIME: ("uint16", "zero", "sign", "flag"),       # radius: only its direction
        _RTL: ("zero", "zero", "zero", "zero"),
        _LAND: ("uint16", "zero", "zero", "sign"),              # abort alt; yaw: direction
        _TAKEOFF: ("uint16", "zero", "zero", "zero"),           # pitch; yaw dropped
        _LOITER_TO_ALT: ("zero", "int", "zero", "flag"),        # heading-required dropped
        _DELAY: ("keep", "keep", "keep", "keep"),
        _CONDITION_DELAY: ("keep", "zero", "zero", "zero"),
        _DO_JUMP: ("uint16", "int", "zero", "zero"),
        _DO_CHANGE_SPEED: ("uint8", "keep", "keep", "zero"),
        _DO_SET_SERVO: ("uint8", "uint16", "zero", "zero"),
        _DO_LAND_START: ("zero", "zero", "zero", "zero"),
    },
    location_commands=frozenset({_WAYPOINT, _LOITER_UNLIM, _LOITER_TURNS, _LOITER_TIME, _RTL,
                                 _LAND, _TAKEOFF, _LOITER_TO_ALT, _DO_LAND_START,
                                 _NAV_CONTINUE_AND_CHANGE_ALT, _NAV_SPLINE_WAYPOINT,
                                 _DO_SET_HOME, _DO_SET_ROI}),
    frames={2: 0, 5: 0, 6: 3, 11: 10},
    positionless_frame=0,
    zero_positionless=True,
    alt_cm=True,
    autocontinue_always_1=True,
    home_at_seq0=True,
    nan_refused=True,
    # ArduPilot lets param4 (yaw) of these be NaN
    nan_allowed={_WAYPOINT: frozenset({4}), _LAND: frozenset({4}), _TAKEOFF: frozenset({4})},
    jump_target_checked=True,
    fence_params=("keep", "zero", "zero", "zero"),
    fence_frame=0,
    fence_autocontinue=0,
)

PX4_STORAGE = StorageModel(
    family="PX4",
    params={
        _TAKEOFF: ("zero", "keep", "keep", "yaw_deg"),          # pitch dropped
        _WAYPOINT: ("keep", "keep", "zero", "yaw_deg"),         # pass radius dropped
        _LOITER_UNLIM: ("keep", "keep", "keep", "yaw_deg"),
        _LAND: ("zero", "keep", "keep", "yaw_deg"),             # abort alt dropped
    },
    location_commands=frozenset({_WAYPOINT, _LOITER_UNLIM, _LOITER_TIME, _RTL, _LAND, _TAKEOFF,
                                 _LOITER_TO_ALT}),
    frames={0: 5, 3: 6, 10: 11},
    positionless_frame=None,
    zero_positionless=False,
    alt_cm=False,
    autocontinue_always_1=False,
    home_at_seq0=False,
    refused={_LOITER_TURNS: MAV_MISSION_UNSUPPORTED, _DO_SET_SERVO: MAV_MISSION_UNSUPPORTED,
             _DO_LAND_START: MAV_MISSION_UNSUPPORTED},
    fence_params=("keep", "zero", "zero", "zero"),
    fence_frame=None,
    fence_autocontinue=0,
)
