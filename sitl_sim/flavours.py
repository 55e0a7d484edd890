"""The one registry of PX4-vs-ArduPilot differences.

Internal modes: MANUAL, CRUISE, TAKEOFF, AUTO, GUIDED, LOITER, RTL. Everything that depends on
the autopilot family is a field of ``Flavour``; nothing else in the package tests the name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

MODES = ("MANUAL", "CRUISE", "TAKEOFF", "AUTO", "GUIDED", "LOITER", "RTL")


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavour:
    """Per-autopilot behaviour (see MAVLINK-NOTES.md, "Mode numbers the clients send")."""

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
    guided_target_alt_only: bool = False   # GUIDED takes only the altitude of SET_POSITION_TARGET_*
    offboard_flies_trim: bool = False      # OFFBOARD flies the trim airspeed parameter: a setpoint's
    #                                        velocity gives only a direction, DO_CHANGE_SPEED is void
    params: dict[str, str] = field(default_factory=dict)  # logical key -> this flavour's param name
    int_params: frozenset[str] = frozenset()               # logical keys that are integer params

    def decode_custom_mode(self, custom_mode: int) -> str | None:
        """Internal mode for a HEARTBEAT/SET_MODE custom_mode, None if unknown."""
        if self.name == "px4":
            main = (custom_mode >> 16) & 0xFF
            sub = (custom_mode >> 24) & 0xFF
            return _PX4_DECODE.get((main, sub))
        return _AP_DECODE.get(custom_mode)

    def decode_do_set_mode(self, p2: float, p3: float) -> str | None:
        """Internal mode for MAV_CMD_DO_SET_MODE params 2 (custom) and 3 (custom sub)."""
        if not math.isfinite(p2) or not 0 <= p2 < 256:
            return None
        if self.name == "px4":
            sub = int(p3) if math.isfinite(p3) and 0 <= p3 < 256 else 0
            return _PX4_DECODE.get((int(p2), sub))
        return _AP_DECODE.get(int(p2))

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

PX4 = Flavour(
    name="px4",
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
    params={"sysid": "MAV_SYS_ID", "speedup": "SIM_SPEEDUP", "fs_timeout": "COM_OF_LOSS_T",
            "mis_tko_land_req": "MIS_TKO_LAND_REQ", "acceptance_radius_m": "NAV_ACC_RAD",
            "loiter_radius_m": "NAV_LOITER_RAD", "cruise_mps": "FW_AIRSPD_TRIM",
            "min_speed_mps": "FW_AIRSPD_MIN", "max_speed_mps": "FW_AIRSPD_MAX", "max_bank_deg": "FW_R_LIM",
            "takeoff_alt_m": "MIS_TAKEOFF_ALT", "rtl_alt_m": "RTL_RETURN_ALT"},
    int_params=frozenset({"sysid", "mis_tko_land_req"}),
)

ARDUPILOT = Flavour(
    name="ardupilot",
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
    params={"sysid": "SYSID_THISMAV", "speedup": "SIM_SPEEDUP", "fs_timeout": "GUID_TIMEOUT",
            "acceptance_radius_m": "WP_RADIUS", "loiter_radius_m": "WP_LOITER_RAD",
            "cruise_mps": "AIRSPEED_CRUISE", "min_speed_mps": "AIRSPEED_MIN", "max_speed_mps": "AIRSPEED_MAX",
            "max_bank_deg": "ROLL_LIMIT_DEG", "takeoff_alt_m": "TKOFF_ALT", "rtl_alt_m": "RTL_ALTITUDE"},
    int_params=frozenset({"sysid", "acceptance_radius_m", "loiter_radius_m", "takeoff_alt_m"}),
)

FLAVOURS: dict[str, Flavour] = {f.name: f for f in (PX4, ARDUPILOT)}


def get_flavour(name: str) -> Flavour:
    """Look a flavour up by name ('px4' | 'ardupilot'); ValueError otherwise."""
    try:
        return FLAVOURS[name.lower()]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown flavour {name!r} (expected one of: {', '.join(FLAVOURS)})") from None
