"""The one place for frame conversions.

Frames used in this project:

* **ENU** (local, metres): x east, y north, z up, origin at the scenario box's south-west
  ground corner, which maps to the scenario's geodetic *home* (lat, lon, alt AMSL).
* **NED** (local, metres): x north, y east, z down -- what MAVLink's local frames and velocity
  fields (``GLOBAL_POSITION_INT.vx/vy/vz``) use.
* **Geodetic**: WGS-84 latitude/longitude in degrees, altitude in metres. pymap3d's ellipsoidal
  height is used as "AMSL" throughout (the bundled SITL does the same), so a round trip through
  MAVLink is exact to the 1e-7 degree integer encoding.
* **Headings**: MAVLink ``ATTITUDE.yaw`` / ``VFR_HUD.heading`` are NED yaw, clockwise from north.
  Inside the planner and the APF we use the ENU *azimuth*, counter-clockwise from east.

The geodesy itself is pymap3d's; this module only fixes conventions and vectorises.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = [
    "GeoPoint", "LocalFrame", "enu_to_ned", "ned_to_enu", "ned_yaw_to_enu_azimuth",
    "enu_azimuth_to_ned_yaw", "wrap_pi", "body_rates_to_enu_turn_rate",
]


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: degrees, degrees, metres AMSL."""

    lat: float
    lon: float
    alt: float


class LocalFrame:
    """ENU metres about a geodetic origin, and back (WGS-84, via pymap3d)."""

    def __init__(self, origin: GeoPoint) -> None:
        self.origin = origin

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        """ENU points ``(..., 3)`` -> geodetic ``(..., 3)`` as (lat_deg, lon_deg, alt_m)."""
        enu = np.asarray(enu, dtype=float)
        o = self.origin
        lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2], o.lat, o.lon, o.alt)
        return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(alt)], axis=-1)

    def to_enu(self, lla: np.ndarray) -> np.ndarray:
        """Geodetic ``(..., 3)`` (lat_deg, lon_deg, alt_m) -> ENU metres ``(..., 3)``."""
        lla = np.asarray(lla, dtype=float)
        o = self.origin
        e, n, u = pymap3d.geodetic2enu(lla[..., 0], lla[..., 1], lla[..., 2], o.lat, o.lon, o.alt)
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """ENU vectors ``(..., 3)`` -> NED (swap x/y, negate z)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """NED vectors ``(..., 3)`` -> ENU; the map is its own inverse."""
    return enu_to_ned(v)


def wrap_pi(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def ned_yaw_to_enu_azimuth(yaw: np.ndarray | float) -> np.ndarray | float:
    """MAVLink NED yaw (rad, clockwise from north) -> ENU azimuth (rad, counter-clockwise from east)."""
    return wrap_pi(np.pi / 2.0 - np.asarray(yaw))


def body_rates_to_enu_turn_rate(roll: float, pitch: float, q: float, r: float) -> float:
    """ATTITUDE's body rates (rad/s; q pitch, r yaw, body frame) -> the ENU azimuth rate
    (rad/s, counter-clockwise positive): the Euler yaw rate (q sin(roll) + r cos(roll)) / cos(pitch),
    which is clockwise positive in NED. In a banked turn the body yaw rate alone is short by
    cos(roll)."""
    c = math.cos(pitch)
    return -(q * math.sin(roll) + r * math.cos(roll)) / (c if abs(c) > 1e-3 else 1e-3)


def enu_azimuth_to_ned_yaw(azimuth: np.ndarray | float) -> np.ndarray | float:
    """ENU azimuth (rad, CCW from east) -> NED yaw (rad, CW from north); inverse of the above."""
    return wrap_pi(np.pi / 2.0 - np.asarray(azimuth))
