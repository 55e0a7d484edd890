"""Decoupled smoothing: a filleted ground track, then the altitude profile along it (an LP).

Why decoupled (measured): a 3-D Bezier through the waypoints fails where a climb at the gradient
limit meets a threat -- cutting the corner loses the horizontal distance the climb needs. Both
threat solids are height fields over the ground (a radar's hemisphere and an AAA cylinder stand on
their base; we never plan *under* a threat, which only gives up the sliver below a raised one), so
a curve is clear exactly when its altitude stays above the *floor* of the buffered threats along
its ground track. That splits the problem:

1. Ground track: the path's (x, y) polyline with every corner replaced by a circular fillet of
   radius ``R_h`` (lines and arcs, horizontal curvature 0 or 1/R_h). A fillet whose radius does
   not exceed a convex obstacle's own radius of curvature stays outside it when the corner's edges
   do (the smaller circle inscribed in the same wedge sits nearer the vertex), so fillets round the
   buffered AAA cylinders (radius >= the buffer) keep clear; domes are the profile's business.
2. Altitude profile z(s) along the track's arc length: a linear programme on a uniform grid --
   minimise a convex piecewise-linear fit of the 3-D length subject to z above the floor (plus a
   margin), climb and sink gradient per step, bounded second differences, fixed start and goal
   altitudes. The profile is the uniform quadratic B-spline of the LP's values (C1, z'' constant
   per span and bounded, slopes within the control polygon's), so the curve's 3-D curvature is
   bounded by sqrt(k_h^2 + z''^2) <= kappa_max by the split of the curvature budget.

The floor of a grid interval is taken over its whole chord (closed form per threat: the maximum is
at the chord's closest point to the threat's axis) against threats inflated by ``margin``, so the
whole chord polyline is ``margin`` clear in 3-D, and the curve, within centimetres of it, too.
The caller still checks the result exactly (``SmoothResult`` chords against buffer + eps).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_matrix

from ..world import AAA, Radar, World
from .smooth import SmoothResult

__all__ = ["fillet_track", "FilletTrack", "segment_floor", "altitude_profile", "smooth_decoupled",
           "H_SHARE", "V_SHARE"]

#: Share of kappa_max given to the horizontal turns and to the vertical bends (squares sum < 1).
H_SHARE = 0.8
V_SHARE = 0.55
_TURN_EPS = 1e-6


class FilletTrack:
    """Ground track of lines and arcs; ``sample(s)`` gives (x, y) and horizontal curvature bound."""

    def __init__(self, vertices: list, kinds: list, data: list, lengths: np.ndarray, radius: float) -> None:
        self.vertices = vertices            # the corner polyline after merging (2-D)
        self.kinds, self.data, self.radius = kinds, data, radius
        self.lengths = lengths
        self.offsets = np.concatenate([[0.0], np.cumsum(lengths)])
        self.length = float(self.offsets[-1])

    def sample(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(N, 2)`` at arc lengths ``s`` and the piece index of each."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        idx = np.clip(np.searchsorted(self.offsets, s, side="right") - 1, 0, len(self.kinds) - 1)
        out = np.empty((len(s), 2))
        for k in np.unique(idx).tolist():
            m = idx == k
            u = s[m] - self.offsets[k]
            if self.kinds[k] == "line":
                a, d = self.data[k]
                out[m] = a + u[:, None] * d
            else:
                c, r, phi0, sign = self.data[k]
                ang = phi0 + sign * u / r
                out[m] = c + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return out, idx

    def arc_spans(self) -> list[tuple[float, float]]:
        """Arc-length intervals covered by arcs (where the horizontal curvature is 1/radius)."""
        return [(float(self.offsets[k]), float(self.offsets[k + 1]))
                for k, kind in enumerate(self.kinds) if kind == "arc"]


def _turn(d0: np.ndarray, d1: np.ndarray) -> float:
    return math.atan2(d0[0] * d1[1] - d0[1] * d1[0], d0[0] * d1[0] + d0[1] * d1[1])


def fillet_track(xy: np.ndarray, radius: float, max_rounds: int = 200) -> FilletTrack:
    """Fillet every corner of the ground polyline ``xy`` with arcs of ``radius``.

    Where two fillets do not fit on the edge between them, the two corners merge into one at the
    intersection of the outer edges when they turn the same way (that moves the track *away* from
    whatever it turns round), else the gentler corner is dropped. The profile and the exact check
    decide whether the changed track is still clear.
    """
    pts = [np.asarray(p, dtype=float) for p in np.asarray(xy, dtype=float)[:, :2]]
    for _ in range(max_rounds):
        # Drop repeated and collinear vertices.
        clean = [pts[0]]
        for p in pts[1:]:
            if np.linalg.norm(p - clean[-1]) > 1e-6:
                clean.append(p)
        pts = clean
        if len(pts) < 3:
            break
        keep = [pts[0]]
        for i in range(1, len(pts) - 1):
            d0 = pts[i] - keep[-1]
            d1 = pts[i + 1] - pts[i]
            if abs(_turn(d0, d1)) > _TURN_EPS:
                keep.append(pts[i])
        keep.append(pts[-1])
        pts = keep
        n = len(pts)
        if n < 3:
            break
        dirs = [(pts[i + 1] - pts[i]) / np.linalg.norm(pts[i + 1] - pts[i]) for i in range(n - 1)]
        L = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(n - 1)]
        th = [0.0] + [_turn(dirs[i - 1], dirs[i]) for i in range(1, n - 1)] + [0.0]
        t = [radius * math.tan(abs(a) / 2.0) for a in th]
        bad = None
        worst = 0.0
        for j in range(n - 1):
            over = t[j] + t[j + 1] - L[j]
            if over > 1e-9 and over > worst:
                bad, worst = j, over
        if bad is None:
            break
        j = bad
        i0, i1 = j, j + 1               # the two corners at the ends of edge j (0 / n-1: endpoints)
        merged = False
        if 0 < i0 and i1 < n - 1 and th[i0] * th[i1] > 0 and abs(th[i0]) + abs(th[i1]) < math.pi * 0.95:
            # Intersection of line (pts[i0-1] -> pts[i0]) and (pts[i1] -> pts[i1+1]).
            d0, d1 = dirs[i0 - 1], dirs[i1]
            den = d0[0] * d1[1] - d0[1] * d1[0]
            if abs(den) > 1e-12:
                w = pts[i1] - pts[i0]
                a = (w[0] * d1[1] - w[1] * d1[0]) / den
                b = (w[0] * d0[1] - w[1] * d0[0]) / den
                if a > 0 and b < 0:
                    pts = pts[:i0] + [pts[i0] + a * d0] + pts[i1 + 1:]
                    merged = True
        if not merged:
            cands = [i for i in (i0, i1) if 0 < i < n - 1]
            drop = min(cands, key=lambda i: abs(th[i]))
            pts = pts[:drop] + pts[drop + 1:]
    n = len(pts)
    kinds: list = []
    data: list = []
    lengths: list[float] = []
    if n == 2:
        d = (pts[1] - pts[0]) / max(np.linalg.norm(pts[1] - pts[0]), 1e-12)
        return FilletTrack(pts, ["line"], [(pts[0], d)], np.array([float(np.linalg.norm(pts[1] - pts[0]))]), radius)
    dirs = [(pts[i + 1] - pts[i]) / np.linalg.norm(pts[i + 1] - pts[i]) for i in range(n - 1)]
    th = [0.0] + [_turn(dirs[i - 1], dirs[i]) for i in range(1, n - 1)] + [0.0]
    t = [radius * math.tan(abs(a) / 2.0) for a in th]
    cur = pts[0]
    for j in range(n - 1):
        end = pts[j + 1] - t[j + 1] * dirs[j]
        ln = float(np.dot(end - cur, dirs[j]))
        if ln > 1e-9:
            kinds.append("line")
            data.append((cur.copy(), dirs[j]))
            lengths.append(ln)
        if j + 1 < n - 1:
            a = th[j + 1]
            sign = 1.0 if a > 0 else -1.0
            nrm = np.array([-dirs[j][1], dirs[j][0]]) * sign      # toward the turn's centre
            c = end + radius * nrm
            phi0 = math.atan2(end[1] - c[1], end[0] - c[0])
            kinds.append("arc")
            data.append((c, radius, phi0, sign))
            lengths.append(radius * abs(a))
            cur = pts[j + 1] + t[j + 1] * dirs[j + 1]
    return FilletTrack(pts, kinds, data, np.array(lengths), radius)


def _push_out(pts: list, i: int, radius: float) -> None:
    """Move corner ``i`` outward along its bisector until its fillet passes the old vertex.

    A fillet cuts the corner and so loses 2 R tan(theta/2) - R theta of ground distance; where a
    climb needs that distance (a switchback), the pushed-out corner's arc runs through the old
    vertex instead, so the track is no shorter there than the polyline was.
    """
    v = np.asarray(pts[i], dtype=float)
    d0 = v - pts[i - 1]
    d1 = pts[i + 1] - v
    d0, d1 = d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1)
    inward = d1 - d0
    nrm = np.linalg.norm(inward)
    if nrm < 1e-9:
        return
    inward /= nrm
    push = 0.0
    for _ in range(4):                  # fixed point: the pushed corner turns a little sharper
        q = v - push * inward
        a0, a1 = q - pts[i - 1], pts[i + 1] - q
        th = abs(_turn(a0, a1))
        push = radius * (1.0 / math.cos(min(th, 3.0) / 2.0) - 1.0)
    pts[i] = v - push * inward


def segment_floor(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Highest floor of ``world``'s buffered threats over each ground chord a->b ``(N, 2)``.

    The floor of a threat at horizontal distance d from its axis: radar ``z0 + sqrt((r+B)^2 - d^2)``
    (its buffered hemisphere), AAA ``z1 + B`` inside the radius and ``z1 + sqrt(B^2 - (d-r)^2)``
    over the rounded rim; both fall with d, so a chord's maximum sits at its closest point to the
    axis (closed form). -inf where no threat covers the chord.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    out = np.full(len(a), -np.inf)
    B = world.buffer
    for t in world.threats:
        c = np.asarray(t.center[:2], dtype=float)
        s = np.clip(np.einsum("ij,ij->i", c - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        d = np.linalg.norm(a + s[:, None] * ab - c, axis=1)
        if isinstance(t, Radar):
            R = t.radius + B
            f = np.where(d < R, t.center[2] + np.sqrt(np.maximum(R * R - d * d, 0.0)), -np.inf)
        elif isinstance(t, AAA):
            top = t.center[2] + t.height
            rim = np.sqrt(np.maximum(B * B - (d - t.radius) ** 2, 0.0))
            f = np.where(d <= t.radius, top + B, np.where(d < t.radius + B, top + rim, -np.inf))
        else:                                     # pragma: no cover - only two kinds exist
            raise TypeError(type(t))
        out = np.maximum(out, f)
    return out


def altitude_profile(floor: np.ndarray, ds: float, z0: float, z1: float, climb: float, sink: float,
                     d2_max: float, z_top: float, n_tangents: int = 6) -> np.ndarray | None:
    """LP: control values z_0..z_n on a uniform grid of step ``ds`` (None when infeasible).

    ``floor[i]`` bounds z_i from below (``-inf``: only the ground), ``|z_{i+1} - 2 z_i + z_{i-1}|
    <= d2_max * ds^2``, ``-sink*ds <= z_{i+1} - z_i <= climb*ds``; objective: sum of t_i >= the
    tangent lines of sqrt(ds^2 + dz^2) at ``n_tangents`` slopes per sign (a convex fit of length).
    """
    n = len(floor)                     # z_0 .. z_{n-1}
    m = n - 1                          # steps
    nv = n + m
    slopes = np.concatenate([-np.linspace(0.0, sink, n_tangents), np.linspace(0.0, climb, n_tangents)[1:]])
    idx = np.arange(m)
    blocks = []
    # Tangent lines: sqrt(ds^2 + dz^2) >= (ds + g dz) / sqrt(1 + g^2)  =>  -t_i + (g/q)(z_{i+1}-z_i) <= -ds/q
    for g in slopes:
        q = math.sqrt(1.0 + g * g)
        blocks.append((np.column_stack([idx, idx + 1, n + idx]), np.array([-g / q, g / q, -1.0]),
                       np.full(m, -ds / q)))
    blocks.append((np.column_stack([idx, idx + 1]), np.array([-1.0, 1.0]), np.full(m, climb * ds)))
    blocks.append((np.column_stack([idx, idx + 1]), np.array([1.0, -1.0]), np.full(m, sink * ds)))
    if n >= 3:
        j = np.arange(1, n - 1)
        cc = np.column_stack([j - 1, j, j + 1])
        blocks.append((cc, np.array([1.0, -2.0, 1.0]), np.full(n - 2, d2_max * ds * ds)))
        blocks.append((cc, np.array([-1.0, 2.0, -1.0]), np.full(n - 2, d2_max * ds * ds)))
    R, C, V, Bv = [], [], [], []
    off = 0
    for cols_, coef, b in blocks:
        k = len(b)
        R.append(np.repeat(np.arange(off, off + k), cols_.shape[1]))
        C.append(cols_.ravel())
        V.append(np.tile(coef, k))
        Bv.append(b)
        off += k
    A = coo_matrix((np.concatenate(V), (np.concatenate(R), np.concatenate(C))), shape=(off, nv)).tocsr()
    lo = np.maximum(np.where(np.isfinite(floor), floor, 0.0), 0.0)
    bounds_z = [(float(l), float(z_top)) for l in lo]
    if lo[0] > z0 + 1e-9 or lo[-1] > z1 + 1e-9:
        return None
    bounds_z[0] = (z0, z0)
    bounds_z[-1] = (z1, z1)
    cost = np.concatenate([np.zeros(n), np.ones(m)])
    res = linprog(cost, A_ub=A, b_ub=np.concatenate(Bv), bounds=bounds_z + [(0.0, None)] * m,
                  method="highs")
    if res.status != 0:
        return None
    return np.asarray(res.x[:n])


def _spline_samples(zc: np.ndarray, ds: float, sub: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform quadratic B-spline of control values ``zc`` (clamped ends), ``sub`` samples a span.

    Span i (i = 1 .. n-2) runs from s_i - ds/2 to s_i + ds/2: a parabola from the midpoint of the
    control polygon's edge i-1 to that of edge i, tangent to both, z'' = (z_{i+1} - 2 z_i +
    z_{i-1}) / ds^2. The first and last half steps are the control polygon's (straight). Returns
    arc lengths, z, and z'' of each interval between consecutive samples.
    """
    n = len(zc)
    if n == 2:
        return np.array([0.0, ds]), np.array([float(zc[0]), float(zc[1])]), np.zeros(1)
    s_parts = [np.array([0.0])]
    z_parts = [np.array([float(zc[0])])]
    d2_parts = [np.zeros(1)]
    u = np.arange(1, sub + 1) / sub * ds
    for i in range(1, n - 1):
        mid_l = 0.5 * (zc[i - 1] + zc[i])
        if i == 1:
            s_parts.append(np.array([0.5 * ds]))
            z_parts.append(np.array([mid_l]))
        slope = (zc[i] - zc[i - 1]) / ds
        acc = (zc[i + 1] - 2.0 * zc[i] + zc[i - 1]) / (ds * ds)
        s_parts.append((i - 0.5) * ds + u)
        z_parts.append(mid_l + slope * u + 0.5 * acc * u * u)
        d2_parts.append(np.full(sub, acc))
    s_parts.append(np.array([(n - 1) * ds]))
    z_parts.append(np.array([float(zc[-1])]))
    d2_parts.append(np.zeros(1))
    return np.concatenate(s_parts), np.concatenate(z_parts), np.concatenate(d2_parts)


def smooth_decoupled(path: np.ndarray, world_margin: World, kappa_max: float, climb: float, sink: float,
                     *, ds_m: float = 150.0, sub: int = 6, max_points: int = 600,
                     max_push: int = 4, n_tangents: int = 3) -> SmoothResult | None:
    """Fillet the ground track of ``path``, fit the altitude profile; None when infeasible.

    ``world_margin`` is the threat world inflated by buffer + the margin the curve must keep (the
    caller's exact check then runs against buffer + eps). ``climb``/``sink`` are the gradients the
    profile may use (give them a little slack below the aircraft's). The curve's ``point_kappa`` is
    the bound sqrt(k_h^2 + z''^2) of the spans on either side of each sample.
    """
    path = np.asarray(path, dtype=float)
    radius = 1.0 / (H_SHARE * kappa_max)
    xy = [p for p in path[:, :2]]
    pushed = 0
    while True:
        track = fillet_track(np.array(xy), radius)
        out = _profile_along(track, path, world_margin, kappa_max, climb, sink, ds_m, sub, max_points,
                             n_tangents)
        if out is not None or pushed >= max_push:
            return out
        # Infeasible: give the corner that loses the most ground distance its full length back.
        v = track.vertices
        best, loss = None, 1.0
        for i in range(1, len(v) - 1):
            th = abs(_turn(v[i] - v[i - 1], v[i + 1] - v[i]))
            lo = 2.0 * radius * math.tan(th / 2.0) - radius * th
            if lo > loss:
                best, loss = i, lo
        if best is None:
            return None
        xy = [np.array(p, dtype=float) for p in v]
        _push_out(xy, best, radius)
        pushed += 1


def _profile_along(track: FilletTrack, path: np.ndarray, world_margin: World, kappa_max: float,
                   climb: float, sink: float, ds_m: float, sub: int, max_points: int,
                   n_tangents: int) -> SmoothResult | None:
    """The altitude profile along one ground track, as the dense curve (None when infeasible)."""
    S = track.length
    if S <= 1e-6:
        return None
    n_steps = max(2, int(math.ceil(S / ds_m)))
    if n_steps + 1 > max_points:
        n_steps = max_points - 1
    ds = S / n_steps
    sg = np.linspace(0.0, S, n_steps * sub + 1)
    xy, _ = track.sample(sg)
    # The floor of a grid step is the highest over its ``sub`` ground chords; the track's arcs
    # stray up to k_h h^2 / 8 from those chords (h = ds / sub, horizontally) and the spline up to
    # z''max ds^2 / 8 below its control polygon (vertically): both gaps go into the margin.
    h = ds / sub
    gap_h = h * h / (8.0 * track.radius)
    gap_v = V_SHARE * kappa_max * ds * ds / 8.0
    fine = segment_floor(world_margin.inflated(world_margin.buffer + gap_h), xy[:-1], xy[1:])
    segf = fine.reshape(n_steps, sub).max(axis=1) + gap_v
    fl = np.full(n_steps + 1, -np.inf)
    fl[:-1] = segf
    fl[1:] = np.maximum(fl[1:], segf)
    zc = altitude_profile(fl, ds, float(path[0, 2]), float(path[-1, 2]), climb, sink,
                          V_SHARE * kappa_max, float(world_margin.size[2]), n_tangents)
    if zc is None:
        return None
    s, z, d2 = _spline_samples(zc, ds, sub)
    pxy, _ = track.sample(s)
    pts = np.column_stack([pxy, z])
    pts[0], pts[-1] = path[0], path[-1]
    # Horizontal curvature per half span: 1/R where an arc overlaps it.
    kh = np.zeros(len(s) - 1)
    for a0, a1 in track.arc_spans():
        kh[(s[1:] > a0) & (s[:-1] < a1)] = 1.0 / track.radius
    kspan = np.sqrt(kh * kh + d2 * d2)
    pk = np.zeros(len(s))
    pk[:-1] = kspan
    pk[1:] = np.maximum(pk[1:], kspan)
    return SmoothResult(pts, pk, kspan, np.zeros(0), [], np.zeros((0, 4, 3)))
