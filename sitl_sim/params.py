"""The parameter protocol: a handful of real-looking parameters, flavour-named and flavour-packed."""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .flavours import TECS_PARAMS, Flavour


@dataclass(frozen=True)
class ParamRange:
    lo: float
    hi: float
    read_only: bool = False


# logical key -> allowed range. What each key does is in Vehicle.get_param / set_param.
RANGES: dict[str, ParamRange] = {
    "sysid": ParamRange(1, 255, read_only=True),
    "speedup": ParamRange(0.01, 100000.0),
    "fs_timeout": ParamRange(0.1, 600.0),
    "mis_tko_land_req": ParamRange(0, 2),
    "acceptance_radius_m": ParamRange(1.0, 5000.0),
    "loiter_radius_m": ParamRange(0.0, 20000.0),
    "cruise_mps": ParamRange(1.0, 400.0),
    "min_speed_mps": ParamRange(1.0, 400.0),
    "max_speed_mps": ParamRange(1.0, 400.0),
    "max_bank_deg": ParamRange(1.0, 85.0),
    "takeoff_alt_m": ParamRange(1.0, 5000.0),
    "rtl_alt_m": ParamRange(1.0, 10000.0),
    # PX4 TECS rates (m/s): the real PX4 took and echoed values beyond its documented ranges
    **{"tecs." + f: ParamRange(0.1, 100.0) for f in TECS_PARAMS.values()},
}


def encode_value(value: float, is_int: bool, bytewise: bool) -> tuple[float, int]:
    """(param_value, param_type) as the flavour puts them on the wire."""
    if not is_int:
        return float(value), mavlink.MAV_PARAM_TYPE_REAL32
    if bytewise:   # PX4: the int32's bytes reinterpreted as a float
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(int(value)), mavlink.MAV_PARAM_TYPE_INT32


def decode_value(param_value: float, param_type: int, is_int: bool, bytewise: bool) -> float | None:
    """The number a PARAM_SET means, or None if it is not a valid number."""
    if is_int and bytewise and param_type != mavlink.MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack("<i", struct.pack("<f", param_value))[0])
    if not math.isfinite(param_value):
        return None
    if is_int:
        return float(round(param_value))
    return float(param_value)


class ParamServer:
    """PARAM_REQUEST_LIST / _READ / PARAM_SET for one vehicle."""

    def __init__(self, flavour: Flavour, get: Callable[[str], float], set_: Callable[[str, float], bool],
                 send: Callable[[object, object], None], say: Callable[[str], None]) -> None:
        self.flavour = flavour
        self._get, self._set, self._send, self._say = get, set_, send, say
        self.names: list[str] = sorted(flavour.params.values())
        self._key = {name: key for key, name in flavour.params.items()}

    def value_msg(self, index: int):
        name = self.names[index]
        key = self._key[name]
        value, ptype = encode_value(self._get(key), key in self.flavour.int_params, self.flavour.param_int_bytewise)
        return mavlink.MAVLink_param_value_message(name.encode(), value, ptype, len(self.names), index)

    def handle(self, m, peer) -> None:
        """Handle a PARAM_* message; replies go to ``peer`` (None: broadcast)."""
        t = m.get_type()
        if t == "PARAM_REQUEST_LIST":
            for i in range(len(self.names)):
                self._send(self.value_msg(i), peer)
        elif t == "PARAM_REQUEST_READ":
            if m.param_index >= 0:
                if m.param_index < len(self.names):
                    self._send(self.value_msg(m.param_index), peer)
                return
            name = _name(m.param_id)
            if name in self._key:
                self._send(self.value_msg(self.names.index(name)), peer)
        elif t == "PARAM_SET":
            name = _name(m.param_id)
            key = self._key.get(name)
            if key is None:
                return        # unknown names are ignored, like PX4 and ArduPilot
            rng = RANGES[key]
            value = decode_value(m.param_value, m.param_type, key in self.flavour.int_params,
                                 self.flavour.param_int_bytewise)
            if value is None or rng.read_only or not rng.lo <= value <= rng.hi or not self._set(key, value):
                self._say(f"Param {name}: rejected {m.param_value!r}")
            # Either way the current value goes back: that is how a client learns the outcome.
            self._send(self.value_msg(self.names.index(name)), None)


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]
