"""The one registry of PX4-vs-ArduPilot differences.

Internal modes: MANUAL, CRUISE, TAKEOFF, AUTO, GUIDED, LOITER, RTL. Everything that depends on
the autopilot family is a field of ``Flavour``; nothing else in the package tests the name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

MODES = ("MANUAL", "CRUISE", "TAKEOFF", "AUTO", "GUIDED", "LOITER", "RTL")


@dataclass(frozen=True)
class MissionStorage:
    """What the autopilot keeps of a mission item it accepts, as measured on the real ones
    (ArduPlane 4.7-dev, PX4 1.16-dev SITL: upload, download; docs/real-autopilots/missions.md).

    ``params``: command -> four letters, one per param1..4 (absent: all kept)::

        k kept (float32)   0 dropped (reads 0)       i integer (toward zero)
        b 0..255 integer   w 0..65535 integer         s only the sign (-1 | 1)
        f a 0/1 flag (>0)  t LOITER_TURNS radius (m to 255, then tens of m)
        y a yaw kept in float32 radians (degrees -> radians -> degrees)
    """

    params: dict[int, str]
    location_commands: frozenset[int]      # stored with a position (their frame is mapped)
    frames: dict[int, int]                 # frame sent -> frame reported (location commands)
    positionless_frame: int | None         # frame reported for the others (None: as sent)
    zero_positionless: bool                # ... with x, y, z reported 0
    alt_cm: bool                           # altitude kept in whole centimetres (truncated)
    autocontinue_always_1: bool
    refused: dict[int, int]                # command -> MAV_MISSION_RESULT (whole mission refused)
    nan_checked: bool                      # NaN params refused (MAV_MISSION_INVALID_PARAMn) ...
    nan_ok: dict[int, str]                 # ... except these ("4": param4 may be NaN)
    jump_checked: bool                     # DO_JUMP past the mission's end: MAV_MISSION_ERROR
    fence_params: str                      # fence items (mission_type FENCE), same letters
    fence_frame: int | None
    fence_autocontinue: int
    boot_no_space_s: float                 # uploads this soon after boot: MAV_MISSION_NO_SPACE
    accepted: frozenset[int] = frozenset()  # commands stored; any other: MAV_MISSION_UNSUPPORTED


@dataclass(frozen=True)
class TecsModel:
    """PX4 1.16's fixed-wing TECS altitude reference, as read in its source and measured on the
    real PX4 SIH airplane (docs/real-autopilots/guidance.md, "the sink after the climb-out" and
    "the climb and sink parameters"): initialised once at the first run after boot at
    ``boot_ref_amsl_m`` (the position is not global yet: 0 m), then moved towards the altitude
    setpoint at no more than min(FW_T_CLMB_R_SP, FW_T_CLMB_MAX) up (FW_T_CLMB_MAX in a takeoff)
    and min(FW_T_SINK_R_SP, FW_T_SINK_MAX) down; the aircraft tracks the reference at no more than
    FW_T_CLMB_MAX up and FW_T_SINK_MAX down. Re-initialised at the aircraft's altitude only after
    more than ``dt_max_s`` without a run: the controller runs in every mode with altitude control,
    on the ground too, armed or not. The rates are PX4's defaults, served as its parameters
    (``TECS_PARAMS``) and changed by PARAM_SET at once, as on the real one."""

    boot_ref_amsl_m: float = 0.0
    climb_sp_mps: float = 3.0       # FW_T_CLMB_R_SP
    sink_sp_mps: float = 2.0        # FW_T_SINK_R_SP
    climb_max_mps: float = 5.0      # FW_T_CLMB_MAX
    sink_max_mps: float = 5.0       # FW_T_SINK_MAX
    sink_min_mps: float = 2.0       # FW_T_SINK_MIN (served; the model has no idle-descent law)
    dt_max_s: float = 1.0           # DT_MAX

    def ref_up_mps(self, takeoff: bool) -> float:
        """How fast the reference may rise (m/s)."""
        return self.climb_max_mps if takeoff else min(self.climb_sp_mps, self.climb_max_mps)

    def ref_down_mps(self) -> float:
        """How fast the reference may fall (m/s)."""
        return min(self.sink_sp_mps, self.sink_max_mps)


@dataclass(frozen=True)
class ClimbLimits:
    """ArduPlane's climb and sink limits (its TECS parameters): every climb the autopilot demands
    is held to ``climb_max_mps`` (TECS_CLMB_MAX) and every sink to ``sink_max_mps``
    (TECS_SINK_MAX), on top of what the aircraft can do; ``sink_min_mps`` (TECS_SINK_MIN, the
    sink at idle throttle) is served only. The defaults are the real build's; a PARAM_SET is
    flown at once (docs/real-autopilots/guidance.md, "ArduPlane: the climb and sink parameters")."""

    climb_max_mps: float = 5.0
    sink_max_mps: float = 5.0
    sink_min_mps: float = 2.0


#: ArduPlane parameter name -> ``ClimbLimits`` field
CLIMB_LIMIT_PARAMS: dict[str, str] = {"TECS_CLMB_MAX": "climb_max_mps", "TECS_SINK_MAX": "sink_max_mps",
                                      "TECS_SINK_MIN": "sink_min_mps"}


@dataclass(frozen=True)
class AutosaveModel:
    """A parameter store that saves itself after a change, and a lock-step clock that stops
    for good when a change lands in the middle of a save: the real PX4 SITL (1.16, measured
    and read in its source; docs/real-autopilots/guidance.md). PX4 writes its parameter file
    ``delay_s`` after the first change since its last save, at most once per
    ``min_interval_s``, then reads it back to verify it; a change in between fails the verify,
    and the retry sleeps on a thread that the lock-step clock waits for. The real save takes no
    sim time and a few wall milliseconds; here it takes ``save_s`` sim-s: a changed value set at
    or after the save's instant and less than ``save_s`` after it stops the vehicle's clock
    (no telemetry, no physics, no command served; PARAM_SET still answered, as on the real one)."""

    delay_s: float = 0.3
    min_interval_s: float = 2.0
    save_s: float = 0.05

    def save_at(self, t: float, last_save: float) -> float:
        """The instant of the save that a change at ``t`` starts (the last save at ``last_save``)."""
        return max(t + self.delay_s, last_save + self.min_interval_s)


#: PX4 parameter name -> ``TecsModel`` field (the parameters a PX4 user tunes the climb with)
TECS_PARAMS: dict[str, str] = {"FW_T_CLMB_R_SP": "climb_sp_mps", "FW_T_SINK_R_SP": "sink_sp_mps",
                               "FW_T_CLMB_MAX": "climb_max_mps", "FW_T_SINK_MAX": "sink_max_mps",
                               "FW_T_SINK_MIN": "sink_min_mps"}


def _cmds(*names: str) -> frozenset[int]:
    return frozenset(getattr(mavlink, "MAV_CMD_" + n) for n in names if hasattr(mavlink, "MAV_CMD_" + n))


# Commands each family stores in a mission (ArduPlane: the cases of its mission-item conversion;
# PX4: the ones measured accepted plus its VTOL/camera/ROI items); the SITL flies the navigation
# ones it knows and skips the others, as the real ones skip what the airframe cannot do.
_AP_ACCEPTED = _cmds(
    "NAV_WAYPOINT", "NAV_LOITER_UNLIM", "NAV_LOITER_TURNS", "NAV_LOITER_TIME", "NAV_RETURN_TO_LAUNCH",
    "NAV_LAND", "NAV_TAKEOFF", "NAV_CONTINUE_AND_CHANGE_ALT", "NAV_LOITER_TO_ALT", "NAV_SPLINE_WAYPOINT",
    "NAV_GUIDED_ENABLE", "NAV_DELAY", "CONDITION_DELAY", "CONDITION_DISTANCE", "CONDITION_YAW",
    "DO_SET_MODE", "DO_JUMP", "DO_CHANGE_SPEED", "DO_SET_HOME", "DO_SET_RELAY", "DO_REPEAT_RELAY",
    "DO_SET_SERVO", "DO_REPEAT_SERVO", "DO_LAND_START", "DO_GO_AROUND", "DO_SET_ROI",
    "DO_DIGICAM_CONFIGURE", "DO_DIGICAM_CONTROL", "DO_MOUNT_CONTROL", "DO_SET_CAM_TRIGG_DIST",
    "DO_FENCE_ENABLE", "DO_PARACHUTE", "DO_INVERTED_FLIGHT", "DO_GRIPPER", "DO_GUIDED_LIMITS",
    "DO_AUTOTUNE_ENABLE", "NAV_ALTITUDE_WAIT", "NAV_VTOL_TAKEOFF", "NAV_VTOL_LAND",
    "DO_VTOL_TRANSITION", "DO_SET_REVERSE", "DO_ENGINE_CONTROL", "NAV_PAYLOAD_PLACE",
    "NAV_SET_YAW_SPEED", "DO_WINCH", "DO_SET_RESUME_REPEAT_DIST")
_PX4_ACCEPTED = _cmds(
    "NAV_WAYPOINT", "NAV_LOITER_UNLIM", "NAV_LOITER_TIME", "NAV_RETURN_TO_LAUNCH", "NAV_LAND",
    "NAV_TAKEOFF", "NAV_LOITER_TO_ALT", "NAV_DELAY", "NAV_VTOL_TAKEOFF", "NAV_VTOL_LAND",
    "CONDITION_DELAY", "DO_JUMP", "DO_CHANGE_SPEED", "DO_SET_HOME", "DO_VTOL_TRANSITION",
    "DO_SET_ROI_LOCATION", "DO_SET_ROI_NONE", "DO_DIGICAM_CONTROL", "DO_SET_CAM_TRIGG_DIST",
    "IMAGE_START_CAPTURE", "IMAGE_STOP_CAPTURE")


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavour:
    """Per-autopilot behaviour (the numbers real clients send: docs/mavlink.md, "Mode numbers")."""

    name: str
    autopilot: int                         # HEARTBEAT.autopilot
    custom_modes: dict[str, int]           # internal mode -> HEARTBEAT custom_mode
    mission_home_at_seq0: bool             # ArduPilot: mission item 0 is home
    param_int_bytewise: bool               # PX4 packs int bytes into the float; ArduPilot casts
    unused_param: float                    # what clients put in unused command params (NaN | 0)
    takeoff_alt_amsl: bool                 # MAV_CMD_NAV_TAKEOFF param7 is AMSL (PX4) or relative
    reposition_mode: str                   # DO_REPOSITION puts the vehicle in this mode
    reposition_needs_flag_or_guided: bool  # ArduPlane: FAILED unless CHANGE_MODE flag or in GUIDED
    guided_needs_setpoint: bool            # PX4: OFFBOARD denied without a fresh setpoint stream
    setpoint_frames: frozenset[int]        # accepted SET_POSITION_TARGET_GLOBAL_INT frames
    mission_end_mode: str | None           # after the last item: None = loiter there in AUTO
    initial_ground_mode: str
    capabilities: int                      # AUTOPILOT_VERSION.capabilities
    flight_sw_version: int
    # -- guided flight and takeoff, as measured on the real autopilots (docs/real-autopilots/guidance.md)
    takeoff_command: bool = True           # serves a MAV_CMD_NAV_TAKEOFF *command* (ArduPlane: FAILED)
    takeoff_disarmed: bool = False         # ... also while disarmed: takeoff mode, rolls once armed (PX4)
    # a mission NAV_TAKEOFF item away from the launch point: the climb-out follows the line from
    # the launch point through it (PX4); else (ArduPlane: always) the heading at the launch
    takeoff_toward_item: bool = False
    guided_target_alt_only: bool = False   # GUIDED takes only the altitude of SET_POSITION_TARGET_*
    offboard_flies_trim: bool = False      # OFFBOARD flies the trim airspeed parameter: a setpoint's
    #                                        velocity gives only a direction, DO_CHANGE_SPEED is void
    params: dict[str, str] = field(default_factory=dict)  # logical key -> this flavour's param name
    int_params: frozenset[str] = frozenset()               # logical keys that are integer params
    mission_storage: MissionStorage | None = None          # None: items kept exactly as sent
    gps_ready_s: float = 0.0                               # measured default of VehicleConfig
    mode_decode: dict[int, str] = field(default_factory=dict)  # custom_mode -> internal mode (what clients send)
    set_mode_sub_mode: bool = False        # DO_SET_MODE carries (main, sub) in params 2/3 (PX4)
    mode_mask: int = 0xFFFFFFFF            # custom_mode bits that name the mode (PX4: bytes 2 and 3)
    #: serves MISSION_WRITE_PARTIAL_LIST (ArduPilot: items replaced in place, one appended at the
    #: end, the item being flown kept); False: the message is ignored without an answer (PX4)
    mission_partial_write: bool = False
    #: DO_REPOSITION's param7 is AMSL whatever the command's frame (PX4 1.16, measured: a hold
    #: sent in GLOBAL_RELATIVE_ALT_INT descended towards the number taken as AMSL); False: the frame decides
    reposition_alt_amsl: bool = False
    #: the fixed-wing altitude controller's reference (PX4 TECS): None = the altitude loop tracks
    #: the setpoint directly; else how the reference is kept (``TecsModel``)
    tecs: "TecsModel | None" = None
    #: OFFBOARD takes SET_ATTITUDE_TARGET (attitude and thrust, no altitude control: PX4)
    attitude_offboard: bool = False
    #: MISSION_REQUEST(_INT) is answered only inside a download (after MISSION_REQUEST_LIST, before
    #: its MISSION_ACK); outside one it is ignored without an answer (PX4 1.16, measured, with and
    #: without a stored mission). False: an item is served whenever asked for (ArduPilot)
    mission_request_needs_download: bool = False
    #: parameters saved after a change, and the stall a change in a save causes (PX4 SITL in
    #: lock-step); None: changes are never saved
    autosave: "AutosaveModel | None" = None
    #: the climb and sink limits a client sets as parameters (ArduPlane's TECS_CLMB_MAX and
    #: TECS_SINK_MAX); None: only the aircraft's own (PX4 has its ``tecs`` model instead)
    climb_limits: "ClimbLimits | None" = None

    def decode_custom_mode(self, custom_mode: int) -> str | None:
        """Internal mode for a HEARTBEAT/SET_MODE custom_mode, None if unknown."""
        return self.mode_decode.get(int(custom_mode) & self.mode_mask)

    def decode_do_set_mode(self, p2: float, p3: float) -> str | None:
        """Internal mode for MAV_CMD_DO_SET_MODE params 2 (custom) and 3 (custom sub)."""
        if not math.isfinite(p2) or not 0 <= p2 < 256:
            return None
        if self.set_mode_sub_mode:
            sub = int(p3) if math.isfinite(p3) and 0 <= p3 < 256 else 0
            return self.mode_decode.get(_px4(int(p2), sub))
        return self.mode_decode.get(int(p2))

    def unused(self, value: float) -> bool:
        """True if a command param means "unused / keep current" for this flavour's clients."""
        return not math.isfinite(value) or (self.unused_param == 0.0 and value == 0.0)


_PX4_DECODE = {
    (1, 0): "MANUAL", (7, 0): "MANUAL", (5, 0): "MANUAL",
    (2, 0): "CRUISE", (3, 0): "CRUISE",
    (4, 2): "TAKEOFF", (4, 4): "AUTO", (6, 0): "GUIDED", (4, 3): "LOITER", (4, 5): "RTL",
}
_AP_DECODE = {0: "MANUAL", 2: "MANUAL", 5: "MANUAL", 7: "CRUISE", 10: "AUTO", 11: "RTL",
              12: "LOITER", 13: "TAKEOFF", 15: "GUIDED", 1: "LOITER"}

_CAPS = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
         | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
         | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
         | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
         | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

_C = mavlink
_PX4_STORAGE = MissionStorage(
    params={_C.MAV_CMD_NAV_TAKEOFF: "0kky", _C.MAV_CMD_NAV_WAYPOINT: "kk0y",
            _C.MAV_CMD_NAV_LOITER_UNLIM: "kkky", _C.MAV_CMD_NAV_LAND: "0kky"},
    location_commands=frozenset({_C.MAV_CMD_NAV_WAYPOINT, _C.MAV_CMD_NAV_LOITER_UNLIM,
                                 _C.MAV_CMD_NAV_LOITER_TIME, _C.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                                 _C.MAV_CMD_NAV_LAND, _C.MAV_CMD_NAV_TAKEOFF,
                                 _C.MAV_CMD_NAV_LOITER_TO_ALT}),
    frames={_C.MAV_FRAME_GLOBAL: _C.MAV_FRAME_GLOBAL_INT,
            _C.MAV_FRAME_GLOBAL_RELATIVE_ALT: _C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            _C.MAV_FRAME_GLOBAL_TERRAIN_ALT: _C.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT},
    positionless_frame=None,
    zero_positionless=False,
    alt_cm=False,
    autocontinue_always_1=False,
    refused={_C.MAV_CMD_NAV_LOITER_TURNS: _C.MAV_MISSION_UNSUPPORTED,
             _C.MAV_CMD_DO_SET_SERVO: _C.MAV_MISSION_UNSUPPORTED,
             _C.MAV_CMD_DO_LAND_START: _C.MAV_MISSION_UNSUPPORTED},
    nan_checked=False,
    nan_ok={},
    jump_checked=False,
    fence_params="k000",
    fence_frame=None,
    fence_autocontinue=0,
    boot_no_space_s=0.0,
    accepted=_PX4_ACCEPTED,
)

_AP_STORAGE = MissionStorage(
    params={_C.MAV_CMD_NAV_WAYPOINT: "0bb0", _C.MAV_CMD_NAV_LOITER_UNLIM: "00i0",
            _C.MAV_CMD_NAV_LOITER_TURNS: "b0tf", _C.MAV_CMD_NAV_LOITER_TIME: "w0sf",
            _C.MAV_CMD_NAV_RETURN_TO_LAUNCH: "0000", _C.MAV_CMD_NAV_LAND: "w00s",
            _C.MAV_CMD_NAV_TAKEOFF: "w000", _C.MAV_CMD_NAV_LOITER_TO_ALT: "0i0f",
            _C.MAV_CMD_NAV_DELAY: "kkkk", _C.MAV_CMD_CONDITION_DELAY: "k000",
            _C.MAV_CMD_DO_JUMP: "wi00", _C.MAV_CMD_DO_CHANGE_SPEED: "bkk0",
            _C.MAV_CMD_DO_SET_SERVO: "bw00", _C.MAV_CMD_DO_LAND_START: "0000"},
    location_commands=frozenset({_C.MAV_CMD_NAV_WAYPOINT, _C.MAV_CMD_NAV_LOITER_UNLIM,
                                 _C.MAV_CMD_NAV_LOITER_TURNS, _C.MAV_CMD_NAV_LOITER_TIME,
                                 _C.MAV_CMD_NAV_RETURN_TO_LAUNCH, _C.MAV_CMD_NAV_LAND,
                                 _C.MAV_CMD_NAV_TAKEOFF, _C.MAV_CMD_NAV_LOITER_TO_ALT,
                                 _C.MAV_CMD_DO_LAND_START, _C.MAV_CMD_NAV_CONTINUE_AND_CHANGE_ALT,
                                 _C.MAV_CMD_NAV_SPLINE_WAYPOINT, _C.MAV_CMD_DO_SET_HOME,
                                 _C.MAV_CMD_DO_SET_ROI}),
    frames={_C.MAV_FRAME_MISSION: _C.MAV_FRAME_GLOBAL, _C.MAV_FRAME_GLOBAL_INT: _C.MAV_FRAME_GLOBAL,
            _C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: _C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            _C.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: _C.MAV_FRAME_GLOBAL_TERRAIN_ALT},
    positionless_frame=_C.MAV_FRAME_GLOBAL,
    zero_positionless=True,
    alt_cm=True,
    autocontinue_always_1=True,
    refused={},
    nan_checked=True,
    nan_ok={_C.MAV_CMD_NAV_WAYPOINT: "4", _C.MAV_CMD_NAV_LAND: "4", _C.MAV_CMD_NAV_TAKEOFF: "4"},
    jump_checked=True,
    fence_params="k000",
    fence_frame=_C.MAV_FRAME_GLOBAL,
    fence_autocontinue=0,
    boot_no_space_s=3.0,     # NO_SPACE at 2.0 sim-s after boot, ACCEPTED at 3.1 (measured)
    accepted=_AP_ACCEPTED,
)

PX4 = Flavour(
    name="px4",
    mode_decode={_px4(main, sub): mode for (main, sub), mode in _PX4_DECODE.items()},
    set_mode_sub_mode=True,
    mode_mask=0xFFFF0000,
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    custom_modes={"MANUAL": _px4(1), "CRUISE": _px4(3), "TAKEOFF": _px4(4, 2), "AUTO": _px4(4, 4),
                  "GUIDED": _px4(6), "LOITER": _px4(4, 3), "RTL": _px4(4, 5)},
    mission_home_at_seq0=False,
    param_int_bytewise=True,
    unused_param=math.nan,
    takeoff_alt_amsl=True,
    reposition_mode="LOITER",
    reposition_needs_flag_or_guided=False,
    guided_needs_setpoint=True,
    setpoint_frames=frozenset({mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                               mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}),
    mission_end_mode=None,
    initial_ground_mode="LOITER",
    capabilities=_CAPS | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    flight_sw_version=(1 << 24) | (16 << 16) | (0 << 8) | 255,
    offboard_flies_trim=True,
    reposition_alt_amsl=True,
    tecs=TecsModel(),
    attitude_offboard=True,
    mission_request_needs_download=True,
    autosave=AutosaveModel(),
    takeoff_disarmed=True,   # NAV_TAKEOFF disarmed: ACCEPTED, mode takeoff, climbs once armed (measured)
    takeoff_toward_item=True,  # launched facing north, item 400 m at 40 deg: climbed out along that line (measured)
    params={"sysid": "MAV_SYS_ID", "speedup": "SIM_SPEEDUP", "fs_timeout": "COM_OF_LOSS_T",
            "mis_tko_land_req": "MIS_TKO_LAND_REQ", "acceptance_radius_m": "NAV_ACC_RAD",
            "loiter_radius_m": "NAV_LOITER_RAD", "cruise_mps": "FW_AIRSPD_TRIM",
            "min_speed_mps": "FW_AIRSPD_MIN", "max_speed_mps": "FW_AIRSPD_MAX", "max_bank_deg": "FW_R_LIM",
            "takeoff_alt_m": "MIS_TAKEOFF_ALT", "rtl_alt_m": "RTL_RETURN_ALT",
            **{"tecs." + f: n for n, f in TECS_PARAMS.items()}},
    int_params=frozenset({"sysid", "mis_tko_land_req"}),
    mission_storage=_PX4_STORAGE,
    gps_ready_s=0.0,         # a 3D fix at the first sample (3.7 sim-s); earlier not measured
)

ARDUPILOT = Flavour(
    name="ardupilot",
    mode_decode=dict(_AP_DECODE),
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    custom_modes={"MANUAL": 0, "CRUISE": 7, "TAKEOFF": 13, "AUTO": 10, "GUIDED": 15, "LOITER": 12, "RTL": 11},
    mission_home_at_seq0=True,
    param_int_bytewise=False,
    unused_param=0.0,
    takeoff_alt_amsl=False,
    reposition_mode="GUIDED",
    reposition_needs_flag_or_guided=True,
    guided_needs_setpoint=False,
    setpoint_frames=frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                               mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                               mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}),
    mission_end_mode="RTL",
    initial_ground_mode="MANUAL",
    capabilities=_CAPS | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
    flight_sw_version=(4 << 24) | (6 << 16) | (0 << 8) | 255,
    takeoff_command=False,
    guided_target_alt_only=True,
    mission_partial_write=True,
    params={"sysid": "SYSID_THISMAV", "speedup": "SIM_SPEEDUP", "fs_timeout": "GUID_TIMEOUT",
            "acceptance_radius_m": "WP_RADIUS", "loiter_radius_m": "WP_LOITER_RAD",
            "cruise_mps": "AIRSPEED_CRUISE", "min_speed_mps": "AIRSPEED_MIN", "max_speed_mps": "AIRSPEED_MAX",
            "max_bank_deg": "ROLL_LIMIT_DEG", "takeoff_alt_m": "TKOFF_ALT", "rtl_alt_m": "RTL_ALTITUDE",
            **{"climb." + f: n for n, f in CLIMB_LIMIT_PARAMS.items()}},
    int_params=frozenset({"sysid", "acceptance_radius_m", "loiter_radius_m", "takeoff_alt_m"}),
    climb_limits=ClimbLimits(),
    mission_storage=_AP_STORAGE,
    gps_ready_s=9.0,         # fix_type 0 and position ~0,0 until 9.1-9.5 sim-s (measured)
)

FLAVOURS: dict[str, Flavour] = {f.name: f for f in (PX4, ARDUPILOT)}


def get_flavour(name: str) -> Flavour:
    """Look a flavour up by name ('px4' | 'ardupilot'); ValueError otherwise."""
    try:
        return FLAVOURS[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown flavour {name!r} (expected one of: {', '.join(FLAVOURS)})") from None
