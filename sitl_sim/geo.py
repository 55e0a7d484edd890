"""All geodetic <-> local NED conversions of sitl_sim (WGS-84, via pymap3d).

Altitudes: pymap3d's ellipsoidal height is treated as AMSL (the sim has no geoid);
relative altitude is ``alt - home_alt``. Nothing else in the package converts coordinates.
"""
from __future__ import annotations

import math

import numpy as np
import pymap3d

# A linearisation of ned->geodetic about an anchor is exact to first order; the neglected
# second-order (earth-curvature) term is about d**2 / (2 R) = 3 mm at 200 m from the anchor (measured < 1 cm in the tests).
ANCHOR_RADIUS_M = 200.0
_FD_STEP_M = 10.0
_OFF = np.array([[0.0, 1, -1, 0, 0, 0, 0], [0.0, 0, 0, 1, -1, 0, 0], [0.0, 0, 0, 0, 0, 1, -1]])


class LocalFrame:
    """A NED frame about a geodetic origin (normally a vehicle's home).

    ``ned_to_geodetic`` is exact (pymap3d). ``ned_to_geodetic_fast`` serves the telemetry
    hot path: pymap3d's ned2geodetic costs ~80 us, so it re-anchors a first-order expansion
    whenever the point moves more than ``ANCHOR_RADIUS_M`` from the anchor (error < 1 cm).
    """

    __slots__ = ("lat0", "lon0", "alt0", "_anchor", "_jac", "_origin")

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self.lat0 = float(lat_deg)
        self.lon0 = float(lon_deg)
        self.alt0 = float(alt_m)
        self._anchor: tuple[float, float, float, float, float, float] | None = None
        self._jac: tuple[float, ...] = ()
        self._origin: tuple | None = None

    def ned_to_geodetic(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        """Exact NED (m) -> (lat deg, lon deg, alt m AMSL)."""
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, self.lat0, self.lon0, self.alt0)
        return float(lat), float(lon), float(alt)

    def geodetic_to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """Exact (lat deg, lon deg, alt m AMSL) -> NED (m): pymap3d's closed form (ECEF, then
        the rotation into the origin's frame) in plain floats, ~3 us instead of pymap3d's
        ~60 us per point (every follower setpoint comes through here); equal within 1e-9 m."""
        o = self._origin
        if o is None:
            la0, lo0 = math.radians(self.lat0), math.radians(self.lon0)
            o = self._origin = (math.sin(la0), math.cos(la0), math.sin(lo0), math.cos(lo0),
                                _ecef(la0, lo0, self.alt0))
        slat, clat, slon, clon, (x0, y0, z0) = o
        x, y, z = _ecef(math.radians(lat), math.radians(lon), alt)
        du, dv, dw = x - x0, y - y0, z - z0
        t = clon * du + slon * dv
        return -slat * t + clat * dw, -slon * du + clon * dv, -(clat * t + slat * dw)

    def _reanchor(self, n: float, e: float, d: float) -> None:
        # One vectorised pymap3d call: the anchor and central differences along n, e, d.
        h = _FD_STEP_M
        lat, lon, alt = pymap3d.ned2geodetic(n + _OFF[0] * h, e + _OFF[1] * h, d + _OFF[2] * h,
                                             self.lat0, self.lon0, self.alt0)
        jac = []
        for out in (lat, lon, alt):
            jac.extend(float(out[1 + 2 * k] - out[2 + 2 * k]) / (2 * h) for k in range(3))
        self._jac = tuple(jac)   # rows: dlat, dlon, dalt; columns: per dn, de, dd
        self._anchor = (n, e, d, float(lat[0]), float(lon[0]), float(alt[0]))

    def ned_to_geodetic_fast(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        """NED -> geodetic within 1 cm of pymap3d, ~1 us when the anchor is near."""
        a = self._anchor
        if a is None:
            self._reanchor(n, e, d)
            a = self._anchor
        dn, de, dd = n - a[0], e - a[1], d - a[2]
        if dn * dn + de * de + dd * dd > ANCHOR_RADIUS_M * ANCHOR_RADIUS_M:
            self._reanchor(n, e, d)
            a = self._anchor
            dn, de, dd = n - a[0], e - a[1], d - a[2]
        j = self._jac
        return (a[3] + j[0] * dn + j[1] * de + j[2] * dd,
                a[4] + j[3] * dn + j[4] * de + j[5] * dd,
                a[5] + j[6] * dn + j[7] * de + j[8] * dd)


_A = 6378137.0                      # WGS-84 semi-major axis, m (pymap3d's default ellipsoid)
_B = 6356752.31424518               # semi-minor axis, m


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """One point, radians -> ECEF m: the same closed form as pymap3d.geodetic2ecef."""
    cl, sl = math.cos(lat), math.sin(lat)
    n = _A * _A / math.hypot(_A * cl, _B * sl)
    return (n + alt) * cl * math.cos(lon), (n + alt) * cl * math.sin(lon), (n * (_B / _A) ** 2 + alt) * sl


def offset_geodetic(lat: float, lon: float, alt: float, north_m: float, east_m: float) -> tuple[float, float, float]:
    """The point ``north_m``/``east_m`` from (lat, lon) at the same altitude."""
    la, lo, al = pymap3d.ned2geodetic(north_m, east_m, 0.0, lat, lon, alt)
    return float(la), float(lo), float(alt)


def ground_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Horizontal distance between two geodetic points (m), via the NED frame of the first."""
    n, e, _ = pymap3d.geodetic2ned(lat2, lon2, 0.0, lat1, lon1, 0.0)
    return math.hypot(float(n), float(e))
