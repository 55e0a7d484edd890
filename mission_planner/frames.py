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

__all__ = [
    "GeoPoint", "LocalFrame", "enu_to_ned", "ned_to_enu", "ned_yaw_to_enu_azimuth",
    "enu_azimuth_to_ned_yaw", "wrap_pi", "body_rates_to_enu_turn_rate", "ned_yaw_to_enu_azimuth_float",
]


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: degrees, degrees, metres AMSL."""

    lat: float
    lon: float
    alt: float


_A = 6378137.0                      # WGS-84 semi-major axis, m (pymap3d's "wgs84")
_B = 6356752.31424518               # semi-minor axis, m
_E = math.sqrt(_A * _A - _B * _B)


def _geodetic_to_ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """One point, radians: the same closed form as pymap3d.geodetic2ecef."""
    cl, sl = math.cos(lat), math.sin(lat)
    n = _A * _A / math.hypot(_A * cl, _B * sl)
    return (n + alt) * cl * math.cos(lon), (n + alt) * cl * math.sin(lon), (n * (_B / _A) ** 2 + alt) * sl


def _ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One point, radians: You (2000), without iterations, as pymap3d.ecef2geodetic."""
    r2 = x * x + y * y + z * z
    u = math.sqrt(0.5 * (r2 - _E * _E) + 0.5 * math.hypot(r2 - _E * _E, 2.0 * _E * z))
    hxy = math.hypot(x, y)
    hue = math.hypot(u, _E)
    if u == 0.0 or hxy == 0.0:        # on the axis or at the centre
        beta = 0.0 if z == 0.0 else math.copysign(math.pi / 2, z)
    else:
        beta = math.atan(hue / u * z / hxy)
        beta += ((_B * u - _A * hue + _E * _E) * math.sin(beta)) / (_A * hue / math.cos(beta) - _E * _E * math.cos(beta))
    lat = math.atan(_A / _B * math.tan(beta))
    alt = math.hypot(z - _B * math.sin(beta), hxy - _A * math.cos(beta))
    if (x * x + y * y) / (_A * _A) + z * z / (_B * _B) < 1.0:
        alt = -alt
    return lat, math.atan2(y, x), alt


class LocalFrame:
    """ENU metres about a geodetic origin, and back (WGS-84, via pymap3d; one point at a time,
    as the follower's every tick converts, by the same closed forms in plain floats: numpy's
    per-call overhead made a single conversion cost ~0.15 ms)."""

    def __init__(self, origin: GeoPoint) -> None:
        self.origin = origin
        lat0, lon0 = math.radians(origin.lat), math.radians(origin.lon)
        self._trig = (math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0))
        self._ecef0 = _geodetic_to_ecef(lat0, lon0, origin.alt)

    def point_to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        """One ENU point (floats) -> (lat_deg, lon_deg, alt_m): ``to_geodetic``'s numbers."""
        slat, clat, slon, clon = self._trig
        t = clat * u - slat * n
        x0, y0, z0 = self._ecef0
        lat, lon, alt = _ecef_to_geodetic(x0 + clon * t - slon * e, y0 + slon * t + clon * e,
                                          z0 + slat * u + clat * n)
        return math.degrees(lat), math.degrees(lon), alt

    def point_to_enu(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """One geodetic point (degrees, degrees, m; floats) -> ENU: ``to_enu``'s numbers."""
        slat, clat, slon, clon = self._trig
        x, y, z = _geodetic_to_ecef(math.radians(lat), math.radians(lon), alt)
        x0, y0, z0 = self._ecef0
        du, dv, dw = x - x0, y - y0, z - z0
        t = clon * du + slon * dv
        return -slon * du + clon * dv, -slat * t + clat * dw, clat * t + slat * dw

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        """ENU points ``(..., 3)`` -> geodetic ``(..., 3)`` as (lat_deg, lon_deg, alt_m)."""
        enu = np.asarray(enu, dtype=float)
        if enu.shape == (3,):
            return np.array(self.point_to_geodetic(float(enu[0]), float(enu[1]), float(enu[2])))
        import pymap3d      # arrays only: its import (with dateutil) costs a process ~0.5 CPU-s
        o = self.origin
        lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2], o.lat, o.lon, o.alt)
        return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(alt)], axis=-1)

    def to_enu(self, lla: np.ndarray) -> np.ndarray:
        """Geodetic ``(..., 3)`` (lat_deg, lon_deg, alt_m) -> ENU metres ``(..., 3)``."""
        lla = np.asarray(lla, dtype=float)
        if lla.shape == (3,):
            return np.array(self.point_to_enu(float(lla[0]), float(lla[1]), float(lla[2])))
        import pymap3d
        o = self.origin
        e, n, u = pymap3d.geodetic2enu(lla[..., 0], lla[..., 1], lla[..., 2], o.lat, o.lon, o.alt)
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """ENU vectors ``(..., 3)`` -> NED (swap x/y, negate z)."""
    v = np.asarray(v, dtype=float)
    if v.shape == (3,):     # one vector (every tick, several times): np.stack costs 5x this
        return np.array((v[1], v[0], -v[2]))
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


def ned_yaw_to_enu_azimuth_float(yaw: float) -> float:
    """``ned_yaw_to_enu_azimuth`` of one angle in plain floats (the same bits: Python's float %
    is numpy's remainder); numpy's scalar path costs ~3 us a call, every tick."""
    return (math.pi / 2.0 - yaw + math.pi) % (2.0 * math.pi) - math.pi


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
