"""Route candidates from visibility graphs of the threats' horizontal sections at a few altitudes.

The tree finds *a* route quickly; which side of each threat it passes is what decides the length
(measured: the best routes turned up in only some seeds). The threats are height fields (see
``track``), so at altitude z each one blocks a disk: a radar of buffered radius R at height h
above its base blocks sqrt(R^2 - h^2), an AAA its buffered radius between its buffered bottom and
top. The shortest ground track around disks is made of tangents and arcs; circumscribed polygons
(edges tangent to the disk, so clear of it) make that a visibility graph over their vertices, and
Dijkstra gives the shortest track at that altitude. A track found at a high slice may cross low
parts of a dome; the altitude profile along it (``track.smooth_decoupled``) says whether it can
be flown and how long it is. The lowest slice treats every dome at its full footprint.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from ..world import AAA, Radar, World
from .smooth import SmoothResult
from .track import smooth_decoupled

__all__ = ["section_disks", "reachable_altitudes", "disks_along", "shortest_track", "best_track", "critical_altitudes"]


def section_disks(world: World, z: float, cap: np.ndarray | None = None) -> np.ndarray:
    """Disks ``(K, 3)`` [cx, cy, radius] that ``world``'s buffered threats block at altitude z.

    ``cap`` (one altitude per threat, ``reachable_altitudes``): threat k is sectioned at
    min(z, cap[k]), the highest altitude any route can pass it at.
    """
    out = []
    B = world.buffer
    for k, t in enumerate(world.threats):
        cx, cy, z0 = t.center
        zk = z if cap is None else min(z, float(cap[k]))
        if isinstance(t, Radar):
            R, h = t.radius + B, max(zk - z0, 0.0)
            if h < R:
                out.append((cx, cy, math.sqrt(R * R - h * h)))
        elif isinstance(t, AAA):
            if z0 - B <= zk <= z0 + t.height + B:
                out.append((cx, cy, t.radius + B))
    return np.array(out, dtype=float).reshape(-1, 3)


def reachable_altitudes(world: World, start: np.ndarray, goal: np.ndarray, climb: float,
                        sink: float) -> np.ndarray:
    """Per threat, the highest altitude a route can have where it first meets its buffered footprint.

    Any route reaches the footprint after at least the straight ground distance from the start
    to its edge, and leaves it at least that far from the goal, so it is there at most
    ``start_z + climb * d_start`` and ``goal_z + sink * d_goal`` high (and within the box). A slice
    above that altitude shows a threat's section smaller than a route can meet it: its track
    hugs a dome too closely to be flown. Sectioning each threat at the lower of the slice and
    this altitude gives the track of a route that climbs as it goes; the section is if anything
    too wide (the route climbs on while it passes), which the altitude-consistency rounds of
    ``best_track`` then narrow. A threat a route can get over at all (``_overflyable``: the
    section shrinks inside the footprint) gets the box's top instead, so the slices above its
    top do not show it.
    """
    B = world.buffer
    if not world.threats:
        return np.zeros(0)
    c = np.array([t.center[:2] for t in world.threats], float)
    r = np.array([t.radius + B for t in world.threats], float)
    Ds = np.hypot(*(c - np.asarray(start, float)[:2]).T)
    Dg = np.hypot(*(c - np.asarray(goal, float)[:2]).T)
    ds = np.maximum(Ds - r, 0.0)
    dg = np.maximum(Dg - r, 0.0)
    zmax = float(world.size[2])
    cap = np.minimum(np.minimum(start[2] + climb * ds, goal[2] + sink * dg), zmax)
    for k, t in enumerate(world.threats):
        if _overflyable(t, B, Ds[k], Dg[k], start[2], goal[2], climb, sink, zmax):
            cap[k] = zmax
    return cap


def _overflyable(t, B: float, Ds: float, Dg: float, zs: float, zg: float, climb: float, sink: float,
                 zmax: float, levels: int = 64) -> bool:
    """Whether a route can pass over the buffered threat ``t`` at all, by the climb/sink bounds.

    The footprint-edge cap of ``reachable_altitudes`` is the route's highest altitude where it
    *enters* the footprint; over it the solid falls away (a dome's shell, an AAA zone's rounded rim
    of the buffer's radius), so the route climbs on while the section shrinks. At altitude z the
    section has radius rho(z); a route there is at least ``D - rho(z)`` from the start (D: to the
    axis), so at most ``zs + climb (D - rho(z))`` high (likewise from the goal). It can cross the
    circle rho(z) above the solid only if z is within that bound, and it gets over the top only if
    that holds at every altitude up to the top (checked on ``levels`` altitudes). Then no slice
    above the top should show the threat: a route over a cylinder whose buffered top the climb
    reaches only past the rim (it enters the footprint a little below it) is otherwise never seen.
    """
    z0 = float(t.center[2])
    if isinstance(t, Radar):
        R = t.radius + B
        top = z0 + R
        z = np.linspace(z0, top, levels + 1)
        rho = np.sqrt(np.maximum(R * R - (z - z0) ** 2, 0.0))
    elif isinstance(t, AAA):
        top = z0 + t.height + B
        z = np.linspace(z0, top, levels + 1)
        over = np.maximum(z - (z0 + t.height), 0.0)
        rho = t.radius + np.sqrt(np.maximum(B * B - over * over, 0.0))
    else:
        return False
    if top >= zmax:
        return False
    h = np.minimum(zs + climb * np.maximum(Ds - rho, 0.0), zg + sink * np.maximum(Dg - rho, 0.0))
    return bool(np.all(z <= h))


def _section_radius(t, B: float, z: float) -> float:
    cx, cy, z0 = t.center
    if isinstance(t, Radar):
        R, h = t.radius + B, z - z0
        return math.sqrt(R * R - h * h) if 0.0 <= h < R else 0.0
    return t.radius + B if z0 - B <= z <= z0 + t.height + B else 0.0


def critical_altitudes(world: World, top: float, near: tuple[np.ndarray, np.ndarray] | None = None,
                       reach: float = math.inf) -> list[float]:
    """Altitudes (<= ``top``) where the sections' topology changes: the 3-D route classes.

    Above the saddle altitude of two overlapping threats (a dome's section shrinks with height,
    a cylinder's ends at its top) a gap opens between their sections; above a threat's top it is
    gone. Each such altitude, a little above it (a gap as wide as a twentieth of the smaller
    section), is a slice where the visibility graph sees a route the lower slices do not: through
    that saddle, over that cylinder. ``near`` = (start, goal) keeps only threats within ``reach``
    of the ground segment between them. The threats' own sizes set every altitude.
    """
    B = world.buffer
    ts = list(world.threats)
    if near is not None:
        a, b = (np.asarray(p, float)[:2] for p in near)
        ab = b - a
        L2 = float(ab @ ab) or 1.0

        def dist(t) -> float:
            c = np.asarray(t.center[:2])
            u = min(max(float((c - a) @ ab) / L2, 0.0), 1.0)
            return float(np.linalg.norm(a + u * ab - c)) - (t.radius + B)

        ts = [t for t in ts if dist(t) <= reach]
    out = []
    for t in ts:
        ztop = t.center[2] + (t.radius if isinstance(t, Radar) else t.height) + B
        if 0.0 < ztop < top:
            out.append(ztop * 1.001 + 1.0)
    for i in range(len(ts)):
        for j in range(i + 1, len(ts)):
            ti, tj = ts[i], ts[j]
            d = math.hypot(ti.center[0] - tj.center[0], ti.center[1] - tj.center[1])
            lo = max(ti.center[2], tj.center[2], 0.0)
            ri, rj = _section_radius(ti, B, lo), _section_radius(tj, B, lo)
            if ri + rj <= d or ri <= 0.0 or rj <= 0.0:
                continue                         # apart at their bases: no saddle between them
            hi = top
            # Gap of a twentieth of the smaller section (at the base) on the far side of the saddle.
            want = d - 0.05 * min(ri, rj)
            if _section_radius(ti, B, hi) + _section_radius(tj, B, hi) > want:
                continue                         # still joined at the highest useful altitude
            for _ in range(40):                  # the sum of the radii does not grow with height
                mid = 0.5 * (lo + hi)
                if _section_radius(ti, B, mid) + _section_radius(tj, B, mid) > want:
                    lo = mid
                else:
                    hi = mid
            out.append(hi)
    return sorted(set(round(z, 1) for z in out))


def disks_along(world: World, curve: np.ndarray) -> np.ndarray:
    """Each threat's disk at the altitude ``curve`` flies at its closest ground approach to it."""
    out = []
    B = world.buffer
    for t in world.threats:
        cx, cy, z0 = t.center
        k = int(np.hypot(curve[:, 0] - cx, curve[:, 1] - cy).argmin())
        z = float(curve[k, 2])
        if isinstance(t, Radar):
            R, h = t.radius + B, max(z - z0, 0.0)
            if h < R:
                out.append((cx, cy, math.sqrt(R * R - h * h)))
        elif isinstance(t, AAA):
            if z0 - B <= z <= z0 + t.height + B:
                out.append((cx, cy, t.radius + B))
    return np.array(out, dtype=float).reshape(-1, 3)


def _segments_clear(a: np.ndarray, b: np.ndarray, disks: np.ndarray) -> np.ndarray:
    """Which 2-D segments a->b ``(N, 2)`` miss every disk (a segment touching one is clear).

    Every (segment, disk) pair in one broadcast: the closest point of each segment to each
    centre, in chunks that keep the temporaries small."""
    n, K = len(a), len(disks)
    if not n or not K:
        return np.ones(n, dtype=bool)
    c, r2 = disks[:, :2], (disks[:, 2] * (1.0 - 1e-9)) ** 2
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    inv = 1.0 / np.where(L2 > 0, L2, 1.0)
    out = np.empty(n, dtype=bool)
    step = max(1, 65536 // K)
    for k in range(0, n, step):
        sl = slice(k, k + step)
        ux, uy = ab[sl, 0:1], ab[sl, 1:2]
        ex, ey = c[None, :, 0] - a[sl, 0:1], c[None, :, 1] - a[sl, 1:2]       # (n, K)
        t = np.clip((ex * ux + ey * uy) * inv[sl, None], 0.0, 1.0)
        dx, dy = ex - t * ux, ey - t * uy
        out[sl] = np.all(dx * dx + dy * dy >= r2, axis=1)
    return out


def shortest_track(start: np.ndarray, goal: np.ndarray, disks: np.ndarray, box: tuple[float, float],
                   sides: int = 40) -> np.ndarray | None:
    """Shortest ground polyline start->goal around ``disks`` (circumscribed ``sides``-gons), or None.

    Only *tangent* edges enter the graph (the reduced visibility graph): a shortest path round
    convex polygons bends only at vertices where both of its edges are supporting lines of the
    polygon, i.e. leave both of the vertex's polygon neighbours on one side. That exact filter is
    cheap (two cross products per pair) and leaves a small fraction of the pairs for the disk
    test, which dominates the cost. The disks, not the polygons, are the obstacles, so where
    overlapping polygons pinch a gap a path may need a non-tangent vertex: when the reduced graph
    has no path the full one is searched.
    """
    start, goal = np.asarray(start, float)[:2], np.asarray(goal, float)[:2]
    ang = (np.arange(sides) + 0.5) * (2.0 * math.pi / sides)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1) / math.cos(math.pi / sides)
    K = len(disks)
    V = np.vstack([start, goal] + [np.array([cx, cy]) + r * ring for cx, cy, r in disks])
    # Each polygon vertex's two ring neighbours (start and goal: themselves, i.e. no constraint).
    idx = np.arange(sides)
    prev = np.concatenate([[0, 1], (2 + np.arange(K)[:, None] * sides + (idx - 1) % sides).ravel()])
    nxt = np.concatenate([[0, 1], (2 + np.arange(K)[:, None] * sides + (idx + 1) % sides).ravel()])
    inside = np.zeros(len(V), dtype=bool)
    for cx, cy, r in disks:
        inside |= np.hypot(V[:, 0] - cx, V[:, 1] - cy) < r * (1.0 - 1e-9)
    inside |= (V[:, 0] < 0) | (V[:, 1] < 0) | (V[:, 0] > box[0]) | (V[:, 1] > box[1])
    inside[:2] = False
    keep = np.nonzero(~inside)[0]
    P, Q = V[prev[keep]], V[nxt[keep]]
    V = V[keep]
    n = len(V)
    i, j = np.triu_indices(n, 1)
    d = V[j] - V[i]

    def tangent(at: np.ndarray, toward: np.ndarray) -> np.ndarray:
        v = V[at]
        c1 = toward[:, 0] * (P[at, 1] - v[:, 1]) - toward[:, 1] * (P[at, 0] - v[:, 0])
        c2 = toward[:, 0] * (Q[at, 1] - v[:, 1]) - toward[:, 1] * (Q[at, 0] - v[:, 0])
        return c1 * c2 >= 0.0

    t = tangent(i, d) & tangent(j, -d)
    for sel in (t, ~t):
        ii, jj = i[sel], j[sel]
        ok = _segments_clear(V[ii], V[jj], disks)
        ii, jj = ii[ok], jj[ok]
        if sel is t:
            ei, ej = ii, jj
        else:
            ei, ej = np.concatenate([ei, ii]), np.concatenate([ej, jj])
        w = np.hypot(*(V[ej] - V[ei]).T)
        g = coo_matrix((np.concatenate([w, w]), (np.concatenate([ei, ej]), np.concatenate([ej, ei]))),
                       shape=(n, n)).tocsr()
        dist, pred = dijkstra(g, indices=0, return_predecessors=True)
        if np.isfinite(dist[1]):
            break
    else:
        return None
    chain = [1]
    while chain[-1] != 0:
        chain.append(int(pred[chain[-1]]))
    return V[chain[::-1]]


#: A flown curve is at least about this share of its ground track's length: fillets cut the
#: corners by R (2 tan(a/2) - a) each, a few metres on a route of kilometres (measured: flown
#: curves 0.05-0.2 % longer than their tracks). A bound, not a guarantee: it only orders the work.
_GROUND_BOUND = 0.999


def _lift(track: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    f = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track, axis=0).T))])
    f = f / f[-1] if f[-1] > 0 else f
    return np.column_stack([track, start[2] + f * (goal[2] - start[2])])


def best_track(world_vg: World, world_profile: World, start: np.ndarray, goal: np.ndarray,
               kappa_max: float, climb: float, sink: float, *, n_slices: int = 5, rounds: int = 3,
               sides: int = 24, deadline: float | None = None,
               hard_deadline: float | None = None, critical: bool = True,
               end: float | None = None,
               full: tuple[World, float, float] | None = None) -> SmoothResult | None:
    """The shortest flyable curve over visibility-graph tracks (None when none can be flown).

    Slices: the shortest track at ``n_slices`` altitudes from the ground to the highest the
    aircraft could reach half-way, and (``critical``) at the ``critical_altitudes`` of the threats
    near the start-goal line (saddles, tops: the 3-D route classes). Tracks are flown shortest
    first with the altitude profile (``smooth_decoupled`` against ``world_profile``, gradients
    ``climb``/``sink``); a track whose ground length alone exceeds the best flown curve cannot
    win (a curve is no shorter than its ground track, up to the fillets' cut corners, a fraction
    of a percent) and is skipped. Then, from the best, ``rounds`` of
    altitude consistency: every threat's disk is taken at the altitude the current curve passes
    it at, the track recomputed and kept while it gets shorter. ``world_vg`` must be inflated a
    little more than ``world_profile`` (the polygons' edges touch their disks). ``deadline``
    stops the slices (after the first flyable one), ``hard_deadline`` the rounds too; after ``end``
    (the caller's whole budget, perf_counter) nothing new starts but the first track and the first
    flyable curve (the caller may have no other), and the best so far is returned.

    ``full`` = (world, climb, sink): the margin and gradients the caller's final curve is held
    to, when ``climb``/``sink`` keep a slack below them. A track that cannot be flown with the
    slack is then flown at these; such a curve has ``full_only`` True (a flown track of the
    planning gradients has it False). The result's ``plan_curve`` is the shortest curve flown
    with the planning gradients (itself, unless it is ``full_only``; None when there is none).
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    box = (world_vg.size[0], world_vg.size[1])
    reach = 0.5 * float(np.hypot(*(goal - start)[:2])) * climb
    top = min(float(world_vg.size[2]), max(start[2], goal[2]) + reach)
    best: SmoothResult | None = None
    best_plan: SmoothResult | None = None      # the shortest flown at the planning gradients
    seen: list[np.ndarray] = []

    def fly(track: np.ndarray) -> SmoothResult | None:
        if any(len(o) == len(track) and np.allclose(o, track) for o in seen):
            return None
        seen.append(track)
        lifted = _lift(track, start, goal)
        sm = smooth_decoupled(lifted, world_profile, kappa_max, climb, sink)
        if sm is not None:
            sm.full_only = False
            return sm
        if full is None:
            return None
        # A route that needs the climb or sink beyond the planning stages' slack (a climb over a
        # cylinder's top just before the descent to a low goal) is still a route: flown at the
        # limits the final curve is checked at, it can only be returned as it is (no slide).
        sm = smooth_decoupled(lifted, full[0], kappa_max, full[1], full[2])
        if sm is not None:
            sm.full_only = True
        return sm

    def keep(sm: SmoothResult | None) -> None:
        nonlocal best, best_plan
        if sm is None:
            return
        if not sm.full_only and (best_plan is None or sm.length < best_plan.length):
            best_plan = sm
        if best is None or sm.length < best.length:
            best = sm

    cap = reachable_altitudes(world_vg, start, goal, climb, sink)
    zs = [float(z) for z in np.linspace(0.0, top, n_slices)]
    if critical:
        span = float(np.hypot(*(goal - start)[:2]))
        zs += [z for z in critical_altitudes(world_vg, top, (start, goal), 0.25 * span) if z not in zs]
    def over(t: float | None) -> bool:
        return t is not None and time.perf_counter() > t

    tracks = []
    for k, z in enumerate(zs):
        if over(end) and tracks:
            break
        # The regular slices always; the critical ones until the deadline.
        if k >= n_slices and deadline is not None and time.perf_counter() > deadline:
            break
        tr = shortest_track(start, goal, section_disks(world_vg, z, cap), box, sides)
        if tr is not None:
            tracks.append((float(np.hypot(*np.diff(tr, axis=0).T).sum()), k, tr))
    tracks.sort(key=lambda x: (x[0], x[1]))
    # Slices a few metres apart often give the same track up to rounding: fly one of each.
    tracks = [t for n, t in enumerate(tracks) if n == 0 or t[0] - tracks[n - 1][0] > 0.5]
    for L2d, _, tr in tracks:
        if over(end) and best is not None:
            break
        if best is not None and (L2d * _GROUND_BOUND > best.length or (
                deadline is not None and time.perf_counter() > deadline)):
            break
        keep(fly(tr))
    for _ in range(rounds if best is not None else 0):
        # The rounds decide the route (a route that ignores the altitude it flies at ends in
        # another local optimum of the slide), so only the hard deadline stops them.
        if over(hard_deadline) or over(end):
            break
        tr = shortest_track(start, goal, disks_along(world_vg, best.points), box, sides)
        sm = fly(tr) if tr is not None else None
        if sm is None or sm.length >= best.length - 0.5:
            break
        keep(sm)
    if best is not None:
        best.plan_curve = best_plan if best.full_only else best
    return best
