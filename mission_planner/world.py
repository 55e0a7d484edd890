"""The threat world of the paper (section 2.2): radar hemispheres and AAA cylinders.

Every query works on the *signed distance to the threat surface* (negative inside), which is
what "distance to threat" means in the paper's tables. Both threat solids are convex, so their
signed distance is a convex function of position and therefore convex along any segment: the
segment queries below find its minimum by closed form (radar) or by golden-section search on a
bracket that convexity guarantees (AAA), to ``SEGMENT_TOL_M``.

Inflating a threat by a buffer ``b`` is exact: the inflated solid is ``{p : sd(p) <= b}`` (the
Minkowski sum with a ball), so its signed distance is ``sd(p) - b``. A ``World`` carries one
buffer for all its threats (the scenario's planning buffer); ``World.inflated(b)`` makes another.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .frames import GeoPoint, LocalFrame

__all__ = ["Radar", "AAA", "Threat", "World", "SEGMENT_TOL_M", "nearest_threat_is_left"]

#: Absolute error bound (metres) of segment clearance minima found by golden-section search.
SEGMENT_TOL_M = 1e-3
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


_GRADIENT_H = 0.5
_UP = np.array([0.0, 0.0, 1.0])
# p + h e_i and p - h e_i (the same bits: x - y is x + (-y)), as one (2, 3, 3) offset table
_PROBES = np.stack([_GRADIENT_H * np.eye(3), -(_GRADIENT_H * np.eye(3))])


def _numeric_gradient(sd, p: np.ndarray, h: float = _GRADIENT_H) -> np.ndarray:
    """Unit gradient of a signed distance by central differences (h metres).

    One code path for both solids: the gradient is the outward normal of the nearest surface
    point, including the base disk and the cylinder's rims where closed forms branch.
    """
    p = np.asarray(p, dtype=float)
    g = np.stack([sd(p + h * e) - sd(p - h * e) for e in np.eye(3)], axis=-1)
    return _unit_or_up(g)


def _unit_or_up(g: np.ndarray) -> np.ndarray:
    """Rows of ``g`` ``(..., 3)`` normalised; straight up where a gradient vanishes."""
    n = np.sqrt(np.add.reduce(g * g, axis=-1, keepdims=True))   # np.linalg.norm, bit for bit
    return np.where(n > 1e-12, g / np.maximum(n, 1e-12), _UP)


def _radar_sd(p: np.ndarray, c: np.ndarray, radius) -> np.ndarray:
    """The half-ball signed distance; ``c`` ``(..., 3)`` and ``radius`` broadcast against the
    points ``p`` ``(..., 3)``, so that ``World`` evaluates all its radars in one call."""
    d = p - c
    r = np.sqrt(np.add.reduce(d * d, axis=-1))    # == np.linalg.norm(d, axis=-1), bit for bit
    below = c[..., 2] - p[..., 2]                 # > 0 below the base plane
    rho = np.hypot(d[..., 0], d[..., 1])
    # Outside: above the base plane the nearest point is on the dome; below it, on the disk.
    out_above = r - radius
    out_below = np.hypot(np.maximum(rho - radius, 0.0), below)
    outside = np.where(below > 0.0, out_below, out_above)
    inside = np.maximum(out_above, below)
    return np.where(inside < 0.0, inside, np.maximum(outside, 0.0))


def _aaa_sd(p: np.ndarray, cx, cy, z0, z1, radius) -> np.ndarray:
    """The finite vertical cylinder's signed distance; the parameters broadcast like ``_radar_sd``."""
    dr = np.hypot(p[..., 0] - cx, p[..., 1] - cy) - radius
    dz = np.maximum(z0 - p[..., 2], p[..., 2] - z1)
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    inside = np.maximum(dr, dz)
    return np.where(inside < 0.0, inside, outside)


def _radar_sd_point(x: float, y: float, z: float, cx: float, cy: float, cz: float, radius: float) -> float:
    """``_radar_sd`` of one point in plain floats, operation for operation (the same bits)."""
    dx, dy, dz = x - cx, y - cy, z - cz
    out_above = math.sqrt(dx * dx + dy * dy + dz * dz) - radius
    below = cz - z
    inside = max(out_above, below)
    if inside < 0.0:
        return inside
    if below > 0.0:          # numpy's hypot: math.hypot differs from it in the last bit now and then
        outside = float(np.hypot(max(float(np.hypot(dx, dy)) - radius, 0.0), below))
    else:
        outside = out_above
    return max(outside, 0.0)


def _aaa_sd_point(x: float, y: float, z: float, cx: float, cy: float, z0: float, z1: float,
                  radius: float) -> float:
    """``_aaa_sd`` of one point in plain floats (the same bits)."""
    dr = float(np.hypot(x - cx, y - cy)) - radius
    dz = max(z0 - z, z - z1)
    inside = max(dr, dz)
    if inside < 0.0:
        return inside
    a, b = max(dr, 0.0), max(dz, 0.0)
    return float(np.hypot(a, b)) if a and b else a + b       # hypot(a, 0) is a, exactly


@dataclass(frozen=True)
class Radar:
    """Radar detection zone: the half-ball of radius ``radius`` above the ground point ``center``."""

    name: str
    center: tuple[float, float, float]
    radius: float
    kind: str = field(default="radar", init=False)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance of points ``(..., 3)`` to the half-ball's surface."""
        return _radar_sd(np.asarray(p, dtype=float), np.asarray(self.center), self.radius)

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal of the nearest surface point (radial from the centre above the base)."""
        return _numeric_gradient(self.signed_distance, p)

    def top(self) -> float:
        return self.center[2] + self.radius


@dataclass(frozen=True)
class AAA:
    """Anti-aircraft artillery zone: vertical cylinder from ``center[2]`` up ``height`` metres."""

    name: str
    center: tuple[float, float, float]
    radius: float
    height: float
    kind: str = field(default="aaa", init=False)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance of points ``(..., 3)`` to the finite cylinder's surface."""
        cx, cy, z0 = self.center
        return _aaa_sd(np.asarray(p, dtype=float), cx, cy, z0, z0 + self.height, self.radius)

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normal of the nearest surface point."""
        return _numeric_gradient(self.signed_distance, p)

    def top(self) -> float:
        return self.center[2] + self.height


Threat = Radar | AAA


def _segment_min_radar(t: Radar, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimum signed distance to ``t`` along segments a->b ``(N, 3)``."""
    c = np.asarray(t.center)
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    closest = a + s[:, None] * ab
    exact = t.signed_distance(closest)
    # Above the base plane the half-ball's signed distance is |p - c| - r (or the base-plane
    # depth inside), minimised at the closest point to the centre. Segments that dip below the
    # base plane (a radar on raised ground) take the general convex search.
    below = np.minimum(a[:, 2], b[:, 2]) < c[2]
    if np.any(below):
        exact[below] = _segment_min_convex(t, a[below], b[below])
    inside_depth = np.maximum(np.linalg.norm(closest - c, axis=1) - t.radius, c[2] - closest[:, 2])
    # Inside the dome the minimum of max(|p-c|-r, z0-z) can sit elsewhere: search those too.
    deep = (inside_depth < 0.0) & ~below
    if np.any(deep):
        exact[deep] = _segment_min_convex(t, a[deep], b[deep])
    return exact


def _segment_min_convex(t: Threat, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Golden-section minimum of a convex signed distance along segments, to SEGMENT_TOL_M."""
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    lo = np.zeros(len(a))
    hi = np.ones(len(a))
    # Error in t times the segment length bounds the distance error (1-Lipschitz).
    n_iter = int(math.ceil(math.log(SEGMENT_TOL_M / max(float(length.max(initial=1.0)), 1.0)) / math.log(_GOLDEN))) + 1
    x1 = hi - _GOLDEN * (hi - lo)
    x2 = lo + _GOLDEN * (hi - lo)
    f1 = t.signed_distance(a + x1[:, None] * ab)
    f2 = t.signed_distance(a + x2[:, None] * ab)
    for _ in range(max(n_iter, 1)):
        left = f1 < f2
        hi = np.where(left, x2, hi)
        lo = np.where(left, lo, x1)
        x2n = np.where(left, x1, lo + _GOLDEN * (hi - lo))
        x1n = np.where(left, hi - _GOLDEN * (hi - lo), x2)
        new = np.where(left, x1n, x2n)
        fn = t.signed_distance(a + new[:, None] * ab)
        f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
        x1, x2 = x1n, x2n
    ends = np.minimum(t.signed_distance(a), t.signed_distance(b))
    return np.minimum(np.minimum(f1, f2), ends)


def _segment_min_aaa(t: AAA, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimum signed distance to an AAA cylinder along segments (convex: golden search)."""
    return _segment_min_convex(t, a, b)


def _clip_z(az: float, dz: float, zlo: float, zhi: float) -> tuple[float, float] | None:
    """Parameter interval of the segment az + t*dz, t in [0, 1], inside zlo <= z <= zhi."""
    if dz == 0.0:
        return (0.0, 1.0) if zlo <= az <= zhi else None
    ta, tb = (zlo - az) / dz, (zhi - az) / dz
    t0, t1 = max(0.0, min(ta, tb)), min(1.0, max(ta, tb))
    return (t0, t1) if t0 <= t1 else None


def _hits_vertical_cylinder(ax: float, ay: float, az: float, dx: float, dy: float, dz: float,
                            cx: float, cy: float, r: float, zlo: float, zhi: float) -> bool:
    """Exact: does the segment meet the solid vertical cylinder (axis cx, cy; zlo..zhi; radius r)?"""
    span = _clip_z(az, dz, zlo, zhi)
    if span is None:
        return False
    t0, t1 = span
    h2 = dx * dx + dy * dy
    s = ((cx - ax) * dx + (cy - ay) * dy) / h2 if h2 > 0.0 else t0
    s = t0 if s < t0 else (t1 if s > t1 else s)
    ex, ey = ax + s * dx - cx, ay + s * dy - cy
    return ex * ex + ey * ey <= r * r


def _segment_clear_rounded_cylinder(ax: float, ay: float, az: float, dx: float, dy: float, dz: float,
                                    cx: float, cy: float, z0: float, z1: float, r: float,
                                    b: float) -> bool:
    """Exact (to SEGMENT_TOL_M on the rims): does the segment miss the cylinder inflated by b?

    The inflated solid is the union of a wide slab (radius r+b, z0..z1), a tall slab
    (radius r, z0-b..z1+b) and two solid tori round the rims; the slabs are tested in closed
    form, the rim regions by a scalar golden search on the (convex) signed distance.
    """
    if _hits_vertical_cylinder(ax, ay, az, dx, dy, dz, cx, cy, r + b, z0, z1):
        return False
    if b <= 0.0:
        return True
    if _hits_vertical_cylinder(ax, ay, az, dx, dy, dz, cx, cy, r, z0 - b, z1 + b):
        return False
    for zlo, zhi in ((z1, z1 + b), (z0 - b, z0)):
        if not _hits_vertical_cylinder(ax, ay, az, dx, dy, dz, cx, cy, r + b, zlo, zhi):
            continue
        span = _clip_z(az, dz, zlo, zhi)
        lo, hi = span if span is not None else (0.0, 1.0)

        def sd(t: float) -> float:
            x, y, z = ax + t * dx - cx, ay + t * dy - cy, az + t * dz
            dr = math.hypot(x, y) - r
            dzz = max(z0 - z, z - z1)
            return math.hypot(max(dr, 0.0), max(dzz, 0.0)) if (dr > 0.0 or dzz > 0.0) else max(dr, dzz)

        length = math.sqrt(dx * dx + dy * dy + dz * dz) * (hi - lo)
        x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
        f1, f2 = sd(x1), sd(x2)
        while length > SEGMENT_TOL_M:
            if min(f1, f2) <= b:
                return False
            if f1 < f2:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - _GOLDEN * (hi - lo)
                f1 = sd(x1)
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + _GOLDEN * (hi - lo)
                f2 = sd(x2)
            length *= _GOLDEN
        if min(f1, f2, sd(lo), sd(hi)) <= b:
            return False
    return True


@dataclass(frozen=True)
class World:
    """The box, the threats and the geodetic home, with one planning buffer for every threat.

    Coordinates are local ENU metres from the box's south-west ground corner (see ``frames``).
    """

    size: tuple[float, float, float]
    threats: tuple[Threat, ...]
    home: GeoPoint
    buffer: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "_radars", tuple(t for t in self.threats if isinstance(t, Radar)))
        object.__setattr__(self, "_aaas", tuple(t for t in self.threats if isinstance(t, AAA)))
        # Plain-float tables for the scalar hot path used by the planners.
        object.__setattr__(self, "_radar_rows", tuple(
            (t.center[0], t.center[1], t.center[2], t.radius + self.buffer) for t in self._radars))
        object.__setattr__(self, "_aaa_rows", tuple(
            (t.center[0], t.center[1], t.center[2], t.center[2] + t.height, t.radius)
            for t in self._aaas))
        # The same parameters as arrays, for point queries over every threat in one call.
        kinds = [isinstance(t, Radar) for t in self.threats]
        object.__setattr__(self, "_radar_idx", np.flatnonzero(kinds))
        object.__setattr__(self, "_aaa_idx", np.flatnonzero(np.logical_not(kinds)))
        object.__setattr__(self, "_kind_order", np.argsort(np.concatenate([self._radar_idx, self._aaa_idx])))
        object.__setattr__(self, "_radar_c", np.array([t.center for t in self._radars], float).reshape(-1, 3))
        object.__setattr__(self, "_radar_r", np.array([t.radius for t in self._radars], float))
        object.__setattr__(self, "_aaa_p", np.array([row for row in self._aaa_rows], float).reshape(-1, 5).T.copy())
        # ... and per threat, in order, for one point in plain floats (point_distances_and_normals)
        object.__setattr__(self, "_point_sd", tuple(
            (_radar_sd_point, (*map(float, t.center), float(t.radius))) if isinstance(t, Radar) else
            (_aaa_sd_point, (float(t.center[0]), float(t.center[1]), float(t.center[2]),
                             float(t.center[2] + t.height), float(t.radius))) for t in self.threats))

    # ----------------------------------------------------------------- construction helpers
    def inflated(self, buffer: float) -> "World":
        """The same world with another planning buffer (metres)."""
        return replace(self, buffer=float(buffer))

    @property
    def frame(self) -> LocalFrame:
        """ENU <-> geodetic about the world's home."""
        return LocalFrame(self.home)

    # ----------------------------------------------------------------- point queries
    def _surface_distances(self, p: np.ndarray) -> np.ndarray:
        """Unbuffered signed distances of points ``(..., 3)`` to every threat: ``(..., T)``,
        each kind in one broadcast call of the threats' own formula."""
        q = p[..., None, :]
        if not len(self._aaa_idx):
            return _radar_sd(q, self._radar_c, self._radar_r)
        cx, cy, z0, z1, r = self._aaa_p
        if not len(self._radar_idx):
            return _aaa_sd(q, cx, cy, z0, z1, r)
        both = np.concatenate([_radar_sd(q, self._radar_c, self._radar_r),
                               _aaa_sd(q, cx, cy, z0, z1, r)], axis=-1)
        return both[..., self._kind_order]          # back to the order of self.threats

    def threat_distances(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of each point to each (buffered) threat surface: ``(N, T)``."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if not self.threats:
            return np.full((len(p), 0), np.inf)
        return self._surface_distances(p) - self.buffer

    def threat_distances_and_normals(self, points: np.ndarray, reach: float = math.inf
                                     ) -> tuple[np.ndarray, np.ndarray]:
        """``threat_distances`` ``(N, T)`` and each threat's ``gradient`` ``(N, T, 3)`` where the
        (buffered) distance is within ``reach``, zero beyond; every threat in one batched call."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if not self.threats:
            return np.full((len(p), 0), np.inf), np.zeros((len(p), 0, 3))
        d = self._surface_distances(p) - self.buffer
        near = d <= reach
        normals = np.zeros(d.shape + (3,))
        if not near.any():                  # the common case, far from every threat
            return d, normals
        rows = np.flatnonzero(near.any(axis=1))
        # (B, 2, 3, T): the central-difference probes of _numeric_gradient, every threat at once
        sd = self._surface_distances(p[rows, None, None, :] + _PROBES)
        g = np.ascontiguousarray((sd[:, 0] - sd[:, 1]).transpose(0, 2, 1))       # (B, T, 3)
        normals[rows] = _unit_or_up(g) * near[rows][..., None]      # zero beyond reach
        return d, normals

    def point_distances_and_normals(self, x: float, y: float, z: float, reach: float = math.inf
                                    ) -> tuple[list[float], list[tuple[float, float, float]]]:
        """``threat_distances_and_normals`` of the one point (x, y, z) in plain floats, with the
        same bits: the follower's query every tick, where numpy's per-call overhead on one point
        is most of the cost. Distances and normals per threat, as lists."""
        h = _GRADIENT_H
        d = [sd(x, y, z, *prm) - self.buffer for sd, prm in self._point_sd]
        zero = (0.0, 0.0, 0.0)
        normals = [zero] * len(d)
        for k, (sd, prm) in enumerate(self._point_sd):
            if not d[k] <= reach:
                continue
            gx = sd(x + h, y, z, *prm) - sd(x - h, y, z, *prm)
            gy = sd(x, y + h, z, *prm) - sd(x, y - h, z, *prm)
            gz = sd(x, y, z + h, *prm) - sd(x, y, z - h, *prm)
            n = math.sqrt(gx * gx + gy * gy + gz * gz)           # _unit_or_up
            normals[k] = (gx / n, gy / n, gz / n) if n > 1e-12 else (0.0, 0.0, 1.0)
        return d, normals

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance to the nearest (buffered) threat surface, ``(N,)``; +inf with no threats."""
        d = self.threat_distances(points)
        return d.min(axis=1) if d.shape[1] else np.full(len(d), np.inf)

    def nearest_threat(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index of the nearest threat, its signed distance and its outward unit normal, per point."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if not self.threats:            # nothing to be near: infinitely far, no direction
            return np.zeros(len(p), dtype=int), np.full(len(p), np.inf), np.zeros_like(p)
        d = self.threat_distances(p)
        idx = d.argmin(axis=1)
        normals = np.zeros_like(p)
        for k, t in enumerate(self.threats):
            m = idx == k
            if np.any(m):
                normals[m] = t.gradient(p[m])
        return idx, d[np.arange(len(p)), idx], normals

    def in_box(self, points: np.ndarray) -> np.ndarray:
        """True where points lie inside the world box (ground included)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all((p >= 0.0) & (p <= np.asarray(self.size)), axis=1)

    # ----------------------------------------------------------------- segment queries
    def segment_clearance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Minimum signed distance to any buffered threat along each segment a->b, ``(N,)``.

        Exact for radars (closed form), within ``SEGMENT_TOL_M`` for AAA zones.
        """
        a = np.atleast_2d(np.asarray(a, dtype=float))
        b = np.atleast_2d(np.asarray(b, dtype=float))
        out = np.full(len(a), np.inf)
        for t in self._radars:
            out = np.minimum(out, _segment_min_radar(t, a, b))
        for t in self._aaas:
            out = np.minimum(out, _segment_min_aaa(t, a, b))
        return out - self.buffer

    def segment_clear(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Batched: True where segment a->b stays outside every buffered threat."""
        return self.segment_clearance(a, b) > 0.0

    def segment_clear_one(self, ax: float, ay: float, az: float,
                          bx: float, by: float, bz: float) -> bool:
        """Scalar exact test for one segment, written for the planners' inner loop.

        Radars: closest point of the segment to the centre (exact above the base plane; a
        segment that dips below a raised radar's base goes to the batched path). AAA: a segment
        whose ground track or height range misses the inflated cylinder is clear; the rest go
        to the batched path, so the answer is always the exact one.
        """
        dx, dy, dz = bx - ax, by - ay, bz - az
        L2 = dx * dx + dy * dy + dz * dz
        for cx, cy, cz, r in self._radar_rows:
            if az < cz or bz < cz:
                return bool(self.segment_clear(np.array([ax, ay, az]), np.array([bx, by, bz]))[0])
            s = ((cx - ax) * dx + (cy - ay) * dy + (cz - az) * dz) / L2 if L2 > 0.0 else 0.0
            s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
            ex, ey, ez = ax + s * dx - cx, ay + s * dy - cy, az + s * dz - cz
            if ex * ex + ey * ey + ez * ez <= r * r:
                return False
        for cx, cy, z0, z1, r in self._aaa_rows:
            if not _segment_clear_rounded_cylinder(ax, ay, az, dx, dy, dz, cx, cy, z0, z1, r, self.buffer):
                return False
        return True

    def point_clear_one(self, x: float, y: float, z: float) -> bool:
        """Scalar: True if the point is outside every buffered threat."""
        return self.segment_clear_one(x, y, z, x, y, z)


def nearest_threat_is_left(world: "World", start: np.ndarray, toward: np.ndarray) -> bool:
    """Whether the threat nearest ``start`` lies left of the heading start->toward: then a
    clockwise climb circle (right turns) and aircraft lined up to the right stay away from it."""
    if not world.threats:
        return True
    idx, _, _ = world.nearest_threat(np.asarray(start, dtype=float))
    c = np.asarray(world.threats[int(idx[0])].center, dtype=float)
    h = np.asarray(toward, dtype=float)[:2] - np.asarray(start, dtype=float)[:2]
    to_threat = c[:2] - np.asarray(start, dtype=float)[:2]
    # ENU: cross > 0 means the threat lies to the left of the heading
    return float(h[0] * to_threat[1] - h[1] * to_threat[0]) > 0.0
