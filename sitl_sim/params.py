"""The parameter protocol: a handful of real-looking parameters, flavour-named and flavour-packed."""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .flavours import CLIMB_LIMIT_PARAMS, TECS_PARAMS, Flavour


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
    # ArduPlane TECS limits (m/s)
    **{"climb." + f: ParamRange(0.1, 100.0) for f in CLIMB_LIMIT_PARAMS.values()},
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
                 send: Callable[[object, object], None], say: Callable[[str], None],
                 now: Callable[[], float] = lambda: 0.0) -> None:
        self.flavour = flavour
        self._get, self._set, self._send, self._say, self._now = get, set_, send, say, now
        self.names: list[str] = sorted(flavour.params.values())
        self._key = {name: key for key, name in flavour.params.items()}
        #: the flavour's autosave (a test may widen its ``save_s``); the stall it may cause
        self.autosave = flavour.autosave
        self.stalled_at: float | None = None
        self._save_at: float | None = None
        self._last_save = -math.inf
        self.saves: list[float] = []        # the instants of the saves done so far

    @property
    def stalled(self) -> bool:
        """True once a change landed in a save: the vehicle's clock has stopped for good."""
        return self.stalled_at is not None

    def _changed(self, t: float) -> None:
        """A parameter's value changed at sim time ``t``: schedule the save, or stall in one."""
        a = self.autosave
        if a is None:
            return
        if self._save_at is not None and t >= self._save_at + a.save_s:
            self._last_save = self._save_at
            self.saves.append(self._save_at)
            self._save_at = None
        if self._save_at is not None and t >= self._save_at:
            self.stalled_at = t
        elif self._save_at is None:
            self._save_at = a.save_at(t, self._last_save)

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
            before = self._get(key)
            if value is None or rng.read_only or not rng.lo <= value <= rng.hi or not self._set(key, value):
                if not self.stalled:
                    self._say(f"Param {name}: rejected {m.param_value!r}")
            elif abs(self._get(key) - before) > 1.2e-7 * max(1.0, abs(before)) and not self.stalled:
                self._changed(self._now())
            # Either way the current value goes back: that is how a client learns the outcome.
            self._send(self.value_msg(self.names.index(name)), None)


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]
