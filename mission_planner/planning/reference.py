"""A reference solver for the benchmark, apart from the planners under test: roadmap + local polish.

The benchmark measures a planner by its gap to the shortest route known on a layout, so the
reference must find a path wherever one exists and land in the best route class. OMPL's
tree planners (``ompl_ref``) miss narrow passages under the climb limit within a few seconds;
this solver shares no code with the planners under test except the exact edge test and the
local polish:

1. **Roadmap** (a PRM over the box): a scrambled Halton set in the whole box plus points just
   outside every buffered threat surface (dome shells, cylinder walls and tops) -- the short
   routes run along those surfaces and through the gaps and saddles where they meet. Each node
   is joined to its ``k`` nearest neighbours; every candidate edge is checked with the exact
   batched clearance (``World.segment_clearance``) and the directed climb/sink gradient, so the
   graph is directed. Dijkstra gives the shortest roadmap route.
2. **Polish**: the route is shortened locally by sliding its vertices along the threat surfaces
   (``prune.slide_along_threats``, every move re-checked with the exact edge test at the full
   limits) until a pass gains < 5 cm.
3. Rounds double the roadmap (the Halton prefix is nested) for a share of the budget, each
   giving a few alternative routes (penalty method); the shortest of them after greedy pruning
   are polished, shortest first, while the budget lasts; the shortest polished route wins. Everything scales with the layout (box, threat radii, buffer); the
   result is a polyline without the curvature limit, a lower bound-like yardstick for a curve.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from scipy.stats import qmc

from ..scenario import Scenario
from ..world import AAA, Radar, World
from .prune import greedy_prune, path_length, slide_along_threats
from .tree import make_edge_check

__all__ = ["roadmap_route", "roadmap_routes", "run_reference", "REFERENCE_NAME"]

#: The label of this solver in the benchmark (``ref:roadmap``).
REFERENCE_NAME = "roadmap"
#: Roadmap size of the first round (doubled each round) and neighbours per node.
_N0 = 3000
_K = 14
#: Share of the nodes placed on the threat shells.
_SURFACE_SHARE = 0.5
#: Cost factor on edges at earlier routes' nodes when looking for alternatives.
_PENALTY = 3.0
#: Alternative routes per roadmap, and how many of the shortest (after pruning) get polished.
_ROUTES = 8
_POLISHED = 3
#: A pruned route longer than this times the best polished one is not polished.
_PROMISING = 1.03
#: Share of the budget (process time) for growing roadmaps; the rest polishes their routes.
_ROADMAP_SHARE = 0.5


def _surface_points(world: World, n: int, rng: np.random.Generator, gap: float) -> np.ndarray:
    """About ``n`` points ``gap`` metres outside the buffered threats' surfaces, by surface area."""
    B = world.buffer
    areas = []
    for t in world.threats:
        R = t.radius + B
        areas.append(2 * math.pi * R * R if isinstance(t, Radar) else
                     2 * math.pi * R * (t.height + 2 * B) + math.pi * R * R)
    share = np.asarray(areas) / max(sum(areas), 1e-9)
    out = []
    for t, f in zip(world.threats, share):
        m = max(8, int(round(n * f)))
        cx, cy, z0 = t.center
        R = t.radius + B + gap
        if isinstance(t, Radar):
            u = rng.normal(size=(m, 3))
            u[:, 2] = np.abs(u[:, 2])
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            out.append(np.array([cx, cy, z0]) + R * u)
        elif isinstance(t, AAA):
            side = int(m * 0.7)
            a = rng.uniform(0, 2 * math.pi, m)
            z = rng.uniform(z0, z0 + t.height + B, side)
            rr = R * np.sqrt(rng.uniform(0, 1, m - side))
            out.append(np.column_stack([cx + R * np.cos(a[:side]), cy + R * np.sin(a[:side]), z]))
            out.append(np.column_stack([cx + rr * np.cos(a[side:]), cy + rr * np.sin(a[side:]),
                                        np.full(m - side, z0 + t.height + B + gap)]))
    return np.vstack(out) if out else np.zeros((0, 3))


def roadmap_route(world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
                  n: int, seed: int = 0) -> np.ndarray | None:
    """Shortest route start->goal on a roadmap of about ``n`` nodes (None when disconnected)."""
    routes = roadmap_routes(world, start, goal, climb, sink, n, seed, 1)
    return routes[0] if routes else None


def roadmap_routes(world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
                   n: int, seed: int = 0, k_routes: int = 6) -> list[np.ndarray]:
    """Up to ``k_routes`` different routes start->goal on a roadmap of about ``n`` nodes.

    The first is the roadmap's shortest; each next one is the shortest after the edges at the
    previous routes' nodes cost ``_PENALTY`` times more (the penalty method for alternative
    routes), so they tend to pass the threats on other sides. Empty when disconnected.

    Uniform nodes fill the box up to the highest altitude a route could use (half the start-goal
    distance at the climb gradient above the higher end, at most the box's top). Neighbours are
    nearest in a metric that stretches altitude by 1/gradient, so a node's neighbours are the
    ones it can fly to rather than the ones above it.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    size = np.asarray(world.size, float)
    rng = np.random.default_rng(seed)
    top = min(size[2], max(start[2], goal[2]) + 0.5 * float(np.hypot(*(goal - start)[:2])) * climb)
    halton = qmc.Halton(d=3, scramble=True, seed=seed).random(int(n * (1 - _SURFACE_SHARE)))
    gap = 0.01 * max(world.buffer, 1.0) + 1.0
    shell = _surface_points(world, int(n * _SURFACE_SHARE), rng, gap)
    pts = np.vstack([start, goal, halton * np.array([size[0], size[1], top]), shell])
    on_shell = np.arange(len(pts)) >= len(pts) - len(shell)
    inside = np.all((pts >= 0) & (pts <= size), axis=1)
    inside[:2] = True
    free = inside.copy()
    free[inside] = world.clearance(pts[inside]) > 0
    free[:2] = True
    pts, on_shell = pts[free], on_shell[free]
    N = len(pts)
    stretch = np.array([1.0, 1.0, 1.0 / max(min(climb, sink), 1e-3)])
    tree = cKDTree(pts * stretch)
    k = min(_K + 1, N)
    dk, nb = tree.query(pts * stretch, k=k)
    i = np.repeat(np.arange(N), k - 1)
    j = nb[:, 1:].ravel()
    # Start and goal see further: every node within a few neighbour spacings.
    reach = 4.0 * float(np.median(dk[:, -1]))
    for end in (0, 1):
        extra = np.asarray(tree.query_ball_point(pts[end] * stretch, reach), dtype=int)
        i = np.concatenate([i, np.full(len(extra), end)])
        j = np.concatenate([j, extra])
    # And every shell node a *steep* straight edge reaches (at least half the gradient, away from
    # the start or into the goal, at any distance): the highest a route can be anywhere is on the
    # straight climb from the start (sink into the goal), and a chain of roadmap hops, each within
    # the gradient, climbs only as fast as its nodes happen to lie on that line. Routes over a
    # cylinder's top or a dome that the climb only just reaches are such straight climbs, to the
    # first threat surface they touch (a shortest route bends only where it touches a threat:
    # elsewhere its corner can be cut within the gradient, which is convex).
    for end, up, down in ((0, climb, sink), (1, sink, climb)):
        dv = pts - pts[end]
        hv = np.hypot(dv[:, 0], dv[:, 1])
        rise = dv[:, 2]                           # the node's height above this end
        steep = ((rise >= 0.5 * up * hv) & (rise <= up * hv)) | \
            ((-rise >= 0.5 * down * hv) & (-rise <= down * hv))
        extra = np.nonzero(steep & on_shell)[0]
        i = np.concatenate([i, np.full(len(extra), end)])
        j = np.concatenate([j, extra])
    a, b = np.minimum(i, j), np.maximum(i, j)
    keep = a != b
    pairs = np.unique(np.column_stack([a[keep], b[keep]]), axis=0)
    a, b = pairs[:, 0], pairs[:, 1]
    d = pts[b] - pts[a]
    h = np.hypot(d[:, 0], d[:, 1])
    fwd = (d[:, 2] <= h * climb + 1e-6) & (-d[:, 2] <= h * sink + 1e-6)      # a -> b flyable
    bwd = (-d[:, 2] <= h * climb + 1e-6) & (d[:, 2] <= h * sink + 1e-6)      # b -> a flyable
    sel = np.nonzero(fwd | bwd)[0]
    # The scalar exact test is the fast one per edge (the batched AAA minimum is a search).
    clear = world.segment_clear_one
    P = pts.tolist()
    ok = np.zeros(len(a), dtype=bool)
    for e in sel.tolist():
        ok[e] = clear(*P[a[e]], *P[b[e]])
    fwd &= ok
    bwd &= ok
    L = np.linalg.norm(d, axis=1)
    src = np.concatenate([a[fwd], b[bwd]])
    dst = np.concatenate([b[fwd], a[bwd]])
    w = np.concatenate([L[fwd], L[bwd]])
    routes = []
    used = np.zeros(N, dtype=bool)
    for _ in range(k_routes):
        wk = np.where(used[src] | used[dst], w * _PENALTY, w)
        g = coo_matrix((wk, (src, dst)), shape=(N, N)).tocsr()
        dist, pred = dijkstra(g, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            break
        chain = [1]
        while chain[-1] != 0:
            chain.append(int(pred[chain[-1]]))
        chain = chain[::-1]
        routes.append(pts[chain])
        used[chain[1:-1]] = True
    return routes


def run_reference(scenario: Scenario, *, seed: int, budget_s: float, formation_aware: bool = False) -> dict:
    """Roadmap rounds + polish within ``budget_s`` seconds of *process* time (the last round may
    overrun it by about its own cost).

    Process time, not wall time: the yardstick must not get shorter or longer with the machine's
    load (it competes with nothing; the planners under test keep their wall-time budgets).

    Returns the keys of ``ompl_ref.run_ompl``: ok, length_m, length_raw_m (the roadmap route),
    first_time_s, time_s, iterations (roadmap nodes of the best round), min_clearance_m, path,
    error."""
    from .ompl_ref import _first_bad_edge, _polish_spacings

    t0, c0 = time.perf_counter(), time.process_time()
    ac = scenario.aircraft
    buffer = scenario.planning_buffer + (scenario.formation_extent if formation_aware else 0.0)
    w = scenario.world.inflated(buffer)
    edge_ok = make_edge_check(w, ac.climb_gradient, ac.sink_gradient)
    start, goal = np.asarray(scenario.start, float), np.asarray(scenario.goal, float)
    best = None
    first = None
    n = _N0
    cands = []
    # Roadmaps first (cheap, and the route class is what a bigger roadmap finds), then the polish
    # of the shortest pruned routes of every round.
    while True:
        routes = roadmap_routes(w, start, goal, ac.climb_gradient, ac.sink_gradient, n, seed, _ROUTES)
        if routes and first is None:
            first = time.perf_counter() - t0
        for r in routes:
            cut = greedy_prune(r, edge_ok)
            cands.append((path_length(cut), len(cands), cut, r, n))
        n *= 2
        if time.process_time() - c0 > _ROADMAP_SHARE * budget_s:    # the next round costs twice this one
            break
    cands.sort(key=lambda x: x[:2])
    for Lc, _, cut, route, nodes in cands:
        if best is not None and (Lc > _PROMISING * best[0] or time.process_time() - c0 > budget_s):
            break                                # polishing gains a few percent, not more
        pol = slide_along_threats(cut, edge_ok, w, spacings=_polish_spacings(cut))
        if not _first_bad_edge(pol, edge_ok, w, ac) and (best is None or path_length(pol) < best[0]):
            best = (path_length(pol), pol, path_length(route), nodes)
    t_all = time.perf_counter() - t0
    if best is None:
        return dict(ok=False, length_m=math.nan, length_raw_m=math.nan, first_time_s=None,
                    time_s=t_all, iterations=None, min_clearance_m=math.nan, path=None,
                    error=f"roadmaps up to {n // 2} nodes found no route within {budget_s:g} s")
    L, pol, raw, nodes = best
    clr = float(w.segment_clearance(pol[:-1], pol[1:]).min())
    return dict(ok=True, length_m=L, length_raw_m=raw, first_time_s=first, time_s=t_all,
                iterations=nodes, min_clearance_m=clr, path=pol, error="")
