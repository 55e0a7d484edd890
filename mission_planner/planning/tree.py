"""One tree engine for the RRT family: RRT, RRT* and the improved RRT* are configurations of it.

Hot-loop layout (measured on this machine, see the planning note in ``__init__``): the World's
scalar ``segment_clear_one`` costs 10-14 us per segment with Python floats, while one batched
``segment_clear`` call costs 1.7-4 ms (its AAA minimum is a vectorised golden search), so the
engine checks every edge -- extensions, choose-parent and rewiring alike -- with the scalar test
after cheap pre-filters (cost improvement, climb gradient). Node positions live twice: a list of
float tuples for scalar code and a numpy array for the nearest-neighbour index (a ``cKDTree``
rebuilt in batches plus a brute-force tail). No per-node Python objects; deterministic per seed
when the run is bounded by iterations.

Edges are *directed* (flight direction parent -> child) because the climb and the sink limits
may differ: ``|dz| <= horizontal length * gradient`` is checked in that direction everywhere.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..world import World
from .sampling import GoalBias

__all__ = ["TreeConfig", "TreeResult", "EdgeCheck", "make_edge_check", "grow_tree"]

EdgeCheck = Callable[[float, float, float, float, float, float], bool]

#: Slack on the gradient comparison (metres) so a steered point clamped onto the limit passes.
_GRAD_EPS = 1e-6


def make_edge_check(world: World, climb: float, sink: float) -> EdgeCheck:
    """Scalar directed edge test a->b: climb/sink gradient first (cheap), then the exact clearance."""
    clear = world.segment_clear_one
    hypot = math.hypot

    def edge_ok(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> bool:
        dz = bz - az
        h = hypot(bx - ax, by - ay)
        if dz > h * climb + _GRAD_EPS or -dz > h * sink + _GRAD_EPS:
            return False
        return clear(ax, ay, az, bx, by, bz)

    return edge_ok


@dataclass(frozen=True)
class TreeConfig:
    """What makes RRT, RRT* or the improved RRT* out of the same engine."""

    rewire: bool = False            # RRT*: choose-parent + rewire within the RRT* radius
    connect: bool = False           # repeat steps toward the sample until blocked or reached
    goal_visibility: bool = False   # try the edge to the goal from every new node (else: within a step)
    stop_at_first: bool = False     # basic RRT returns its first path
    informed: bool = False          # after a first path, sample the ellipsoid that can improve it
    step_m: float = 1000.0          # steering step (eta)
    radius_cap_m: float = 2500.0    # cap on the RRT* radius
    rewire_factor: float = 1.1      # times the RRT* gamma* lower bound


@dataclass
class TreeResult:
    """The grown tree and the best path it holds (``path`` is None when the goal was not reached)."""

    points: np.ndarray
    parent: np.ndarray
    cost: np.ndarray
    path: np.ndarray | None
    path_cost: float
    iterations: int
    time_s: float
    first_iterations: int | None
    first_time_s: float | None
    first_cost: float | None
    goal_nodes: list[int] = field(default_factory=list)


class _Index:
    """Nearest / radius queries: a cKDTree over the first ``built`` points plus a brute-force tail."""

    __slots__ = ("arr", "n", "built", "kd")

    def __init__(self, cap: int = 4096) -> None:
        self.arr = np.empty((cap, 3))
        self.n = 0
        self.built = 0
        self.kd: cKDTree | None = None

    def add(self, p: tuple[float, float, float]) -> None:
        if self.n == len(self.arr):
            self.arr = np.concatenate([self.arr, np.empty_like(self.arr)])
        self.arr[self.n] = p
        self.n += 1
        # Rebuild when the tail grows past an eighth of the tree: O(n log n) every ~n/8 inserts.
        if self.n - self.built >= max(64, self.built // 8):
            self.kd = cKDTree(self.arr[:self.n])
            self.built = self.n

    def nearest(self, q: tuple[float, float, float]) -> int:
        best_i, best_d = -1, math.inf
        if self.kd is not None:
            d, i = self.kd.query(q)
            best_i, best_d = int(i), float(d) ** 2
        if self.n > self.built:
            diff = self.arr[self.built:self.n] - q
            d2 = np.einsum("ij,ij->i", diff, diff)
            j = int(d2.argmin())
            if d2[j] < best_d:
                best_i = self.built + j
        return best_i

    def within(self, q: tuple[float, float, float], r: float) -> np.ndarray:
        parts = []
        if self.kd is not None:
            parts.append(np.asarray(self.kd.query_ball_point(q, r), dtype=np.intp))
        if self.n > self.built:
            diff = self.arr[self.built:self.n] - q
            d2 = np.einsum("ij,ij->i", diff, diff)
            parts.append(np.nonzero(d2 <= r * r)[0] + self.built)
        return np.concatenate(parts) if len(parts) > 1 else (parts[0] if parts else np.empty(0, np.intp))


def _ellipsoid_frame(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Rotation whose first column is the start->goal direction (for informed sampling)."""
    a = (goal - start) / np.linalg.norm(goal - start)
    m = np.outer(a, [1.0, 0.0, 0.0])
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u) * np.linalg.det(vt)]) @ vt


def grow_tree(world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
              config: TreeConfig, bias: GoalBias, rng: np.random.Generator, *,
              max_iterations: int | None = None, deadline: float | None = None,
              t0: float | None = None, progress: Callable[[float], None] | None = None,
              hard_deadline: float | None = None) -> TreeResult:
    """Grow one tree from ``start`` until ``max_iterations`` or the ``deadline`` (perf_counter).

    With a ``hard_deadline``, a tree that holds no path yet at ``deadline`` keeps growing until
    it finds one or that later deadline passes.

    ``world`` is the planning world (buffer already included). Returns the best start->goal path.
    """
    t0 = time.perf_counter() if t0 is None else t0
    edge_ok = make_edge_check(world, climb, sink)
    lo = np.zeros(3)
    span = np.asarray(world.size, dtype=float)
    sx, sy, sz = (float(v) for v in start)
    gx, gy, gz = (float(v) for v in goal)
    goal_t = (gx, gy, gz)
    step = config.step_m
    hypot, sqrt = math.hypot, math.sqrt

    P: list[tuple[float, float, float]] = [(sx, sy, sz)]
    parent: list[int] = [-1]
    cost: list[float] = [0.0]
    children: list[list[int]] = [[]]
    index = _Index()
    index.add(P[0])
    goal_nodes: list[int] = []
    goal_dist: dict[int, float] = {}
    best_goal = math.inf

    # RRT* radius: gamma* = 2 (1 + 1/d)^(1/d) (mu(X)/zeta_d)^(1/d), d = 3 (Karaman & Frazzoli).
    volume = float(np.prod(span))
    gamma = config.rewire_factor * 2.0 * (4.0 / 3.0) ** (1.0 / 3.0) * (volume / (4.0 / 3.0 * math.pi)) ** (1.0 / 3.0)
    c_min = float(np.linalg.norm(goal - start))
    centre = (start + goal) / 2.0
    frame = _ellipsoid_frame(start, goal)

    first_iter = first_time = first_cost = None
    goal_reach = [step]
    it = 0
    limit = max_iterations if max_iterations is not None else 1 << 62
    block = rng.random((512, 4))
    bi = 0

    def try_goal(k: int) -> None:
        nonlocal best_goal, first_iter, first_time, first_cost
        x, y, z = P[k]
        d = sqrt((gx - x) ** 2 + (gy - y) ** 2 + (gz - z) ** 2)
        # The goal region: within a step (RRT); within the current rewiring radius (RRT*, whose
        # near-neighbour set is that ball); everywhere with the visibility test.
        if not config.goal_visibility and d > goal_reach[0]:
            return
        if edge_ok(x, y, z, gx, gy, gz):
            goal_nodes.append(k)
            goal_dist[k] = d
            c = cost[k] + d
            if c < best_goal:
                best_goal = c
            if first_iter is None:
                first_iter, first_time, first_cost = it, time.perf_counter() - t0, c

    def add_node(near: int, p: tuple[float, float, float], d_near: float) -> int:
        """Insert ``p`` reached from ``near`` (edge already checked); RRT* picks parent and rewires."""
        k = len(P)
        par, c_new = near, cost[near] + d_near
        if config.rewire:
            n = len(P)
            r = min(gamma * (math.log(n + 1) / (n + 1)) ** (1.0 / 3.0), config.radius_cap_m)
            goal_reach[0] = max(step, r)
            near_ids = index.within(p, r)
            if len(near_ids) > 1:
                diff = index.arr[near_ids] - p
                dists = np.sqrt(np.einsum("ij,ij->i", diff, diff))
                cand = np.fromiter((cost[q] for q in near_ids.tolist()), float, len(near_ids)) + dists
                order = np.argsort(cand, kind="stable")
                px, py, pz = p
                for j in order.tolist():
                    cj = float(cand[j])
                    if cj >= c_new - 1e-9:
                        break
                    q = int(near_ids[j])
                    if q == near:
                        continue
                    qx, qy, qz = P[q]
                    if edge_ok(qx, qy, qz, px, py, pz):
                        par, c_new = q, cj
                        break
        P.append(p)
        parent.append(par)
        cost.append(c_new)
        children.append([])
        children[par].append(k)
        index.add(p)
        if config.rewire and len(near_ids) > 1:
            px, py, pz = p
            for j in range(len(near_ids)):
                q = int(near_ids[j])
                if q == par:
                    continue
                cq = c_new + float(dists[j])
                delta = cost[q] - cq
                if delta <= 1e-9:
                    continue
                qx, qy, qz = P[q]
                if not edge_ok(px, py, pz, qx, qy, qz):
                    continue
                children[parent[q]].remove(q)
                parent[q] = k
                children[k].append(q)
                stack = [q]
                while stack:           # the whole subtree gets cheaper by delta
                    m = stack.pop()
                    cost[m] -= delta
                    stack.extend(children[m])
        return k

    while it < limit:
        it += 1
        if deadline is not None and (it & 15) == 0 and time.perf_counter() > deadline and (
                first_iter is not None or hard_deadline is None or time.perf_counter() > hard_deadline):
            it -= 1
            break
        if progress is not None and (it & 255) == 0:
            progress(it)
        if bi == len(block):
            block, bi = rng.random((512, 4)), 0
        u0, u1, u2, u3 = block[bi]
        bi += 1
        toward_goal = bias.want_goal(float(u0))
        if toward_goal:
            target = goal_t
        elif config.informed and best_goal < math.inf:
            # Uniform in the prolate spheroid of paths no longer than the best (Gammell et al.).
            c = best_goal
            r1, r2 = c / 2.0, sqrt(max(c * c - c_min * c_min, 0.0)) / 2.0
            v = rng.normal(size=3)
            v *= (u1 ** (1.0 / 3.0)) / np.linalg.norm(v)
            x = centre + frame @ (np.array([r1, r2, r2]) * v)
            if np.any(x < lo) or np.any(x > span):
                continue
            target = (float(x[0]), float(x[1]), float(x[2]))
        else:
            target = (float(u1 * span[0]), float(u2 * span[1]), float(u3 * span[2]))
        cur = index.nearest(target)
        blocked = False
        while True:
            ax, ay, az = P[cur]
            dx, dy, dz = target[0] - ax, target[1] - ay, target[2] - az
            d = sqrt(dx * dx + dy * dy + dz * dz)
            if d < 1.0:
                break
            s = min(1.0, step / d)
            h = hypot(dx, dy) * s
            nz = az + dz * s
            # Steering respects the climb/sink gradient: clamp the height change to the cone.
            nz = min(max(nz, az - h * sink), az + h * climb)
            nz = min(max(nz, 0.0), float(span[2]))
            p = (ax + dx * s, ay + dy * s, nz)
            dd = sqrt((p[0] - ax) ** 2 + (p[1] - ay) ** 2 + (nz - az) ** 2)
            if dd < 1.0 or not edge_ok(ax, ay, az, p[0], p[1], p[2]):
                blocked = True
                break
            cur = add_node(cur, p, dd)
            try_goal(cur)
            if s >= 1.0 or not config.connect:
                break
        if toward_goal:
            bias.feedback(not blocked)
        if config.stop_at_first and first_iter is not None:
            break
    t_end = time.perf_counter() - t0

    cost_arr = np.asarray(cost)
    path, path_cost = None, math.inf
    if goal_nodes:
        best_k = min(goal_nodes, key=lambda k: cost[k] + goal_dist[k])
        path_cost = cost[best_k] + goal_dist[best_k]
        chain = []
        k = best_k
        while k >= 0:
            chain.append(P[k])
            k = parent[k]
        path = np.array(chain[::-1] + [goal_t])
    return TreeResult(np.array(P), np.asarray(parent), cost_arr, path, path_cost, it, t_end,
                      first_iter, first_time, first_cost, goal_nodes)
