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

    # What the test is made of, for batched callers that screen out the plainly clear edges
    # (``smooth.chords_ok``) and ask it only about the rest.
    edge_ok.world, edge_ok.climb, edge_ok.sink = world, climb, sink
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


class _Tree:
    """The growing tree: flat per-node lists (positions, parent, cost, children), the index, the
    goal connections; its parts are the named steps of one iteration (see ``grow_tree``)."""

    def __init__(self, world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
                 config: TreeConfig, t0: float) -> None:
        self.edge_ok = make_edge_check(world, climb, sink)
        self.config, self.t0 = config, t0
        self.climb, self.sink = climb, sink
        self.span = np.asarray(world.size, dtype=float)
        self.goal_t = tuple(float(v) for v in goal)
        p0 = tuple(float(v) for v in start)
        self.P: list[tuple[float, float, float]] = [p0]
        self.parent: list[int] = [-1]
        self.cost: list[float] = [0.0]
        self.children: list[list[int]] = [[]]
        self.index = _Index()
        self.index.add(p0)
        self.goal_nodes: list[int] = []
        self.goal_dist: dict[int, float] = {}
        self.best_goal = math.inf
        # RRT* radius: gamma* = 2 (1 + 1/d)^(1/d) (mu(X)/zeta_d)^(1/d), d = 3 (Karaman & Frazzoli).
        volume = float(np.prod(self.span))
        self.gamma = config.rewire_factor * 2.0 * (4.0 / 3.0) ** (1.0 / 3.0) * \
            (volume / (4.0 / 3.0 * math.pi)) ** (1.0 / 3.0)
        self.goal_reach = config.step_m
        self.first_iter: int | None = None
        self.first_time: float | None = None
        self.first_cost: float | None = None
        self.it = 0

    def try_goal(self, k: int) -> None:
        """Connect node ``k`` to the goal if it lies in the goal region and the edge is clear."""
        gx, gy, gz = self.goal_t
        x, y, z = self.P[k]
        d = math.sqrt((gx - x) ** 2 + (gy - y) ** 2 + (gz - z) ** 2)
        # The goal region: within a step (RRT); within the current rewiring radius (RRT*, whose
        # near-neighbour set is that ball); everywhere with the visibility test.
        if not self.config.goal_visibility and d > self.goal_reach:
            return
        if self.edge_ok(x, y, z, gx, gy, gz):
            self.goal_nodes.append(k)
            self.goal_dist[k] = d
            c = self.cost[k] + d
            if c < self.best_goal:
                self.best_goal = c
            if self.first_iter is None:
                self.first_iter, self.first_time, self.first_cost = self.it, time.perf_counter() - self.t0, c

    def _choose_parent(self, near: int, p: tuple[float, float, float], c_new: float,
                       near_ids: np.ndarray, dists: np.ndarray) -> tuple[int, float]:
        """RRT*: the cheapest clear parent among the near nodes (``near`` reached ``p`` already)."""
        cost, P, edge_ok = self.cost, self.P, self.edge_ok
        cand = np.fromiter((cost[q] for q in near_ids.tolist()), float, len(near_ids)) + dists
        px, py, pz = p
        for j in np.argsort(cand, kind="stable").tolist():
            cj = float(cand[j])
            if cj >= c_new - 1e-9:
                break
            q = int(near_ids[j])
            if q == near:
                continue
            qx, qy, qz = P[q]
            if edge_ok(qx, qy, qz, px, py, pz):
                return q, cj
        return near, c_new

    def _rewire(self, k: int, near_ids: np.ndarray, dists: np.ndarray) -> None:
        """RRT*: re-parent every near node that gets cheaper through ``k``, with its subtree."""
        cost, P, parent, children = self.cost, self.P, self.parent, self.children
        px, py, pz = P[k]
        c_new, par = cost[k], parent[k]
        for j in range(len(near_ids)):
            q = int(near_ids[j])
            if q == par:
                continue
            delta = cost[q] - (c_new + float(dists[j]))
            if delta <= 1e-9:
                continue
            qx, qy, qz = P[q]
            if not self.edge_ok(px, py, pz, qx, qy, qz):
                continue
            children[parent[q]].remove(q)
            parent[q] = k
            children[k].append(q)
            stack = [q]
            while stack:           # the whole subtree gets cheaper by delta
                m = stack.pop()
                cost[m] -= delta
                stack.extend(children[m])

    def add_node(self, near: int, p: tuple[float, float, float], d_near: float) -> int:
        """Insert ``p`` reached from ``near`` (edge already checked); RRT* picks parent and rewires."""
        k = len(self.P)
        par, c_new = near, self.cost[near] + d_near
        near_ids = dists = None
        if self.config.rewire:
            n = len(self.P)
            r = min(self.gamma * (math.log(n + 1) / (n + 1)) ** (1.0 / 3.0), self.config.radius_cap_m)
            self.goal_reach = max(self.config.step_m, r)
            near_ids = self.index.within(p, r)
            if len(near_ids) > 1:
                diff = self.index.arr[near_ids] - p
                dists = np.sqrt(np.einsum("ij,ij->i", diff, diff))
                par, c_new = self._choose_parent(near, p, c_new, near_ids, dists)
        self.P.append(p)
        self.parent.append(par)
        self.cost.append(c_new)
        self.children.append([])
        self.children[par].append(k)
        self.index.add(p)
        if dists is not None:
            self._rewire(k, near_ids, dists)
        return k

    def extend(self, target: tuple[float, float, float]) -> bool:
        """Steer from the nearest node toward ``target`` (one step, or repeated steps with
        ``connect``), within the climb/sink cone; True when a step was blocked."""
        P, step, span2 = self.P, self.config.step_m, float(self.span[2])
        cur = self.index.nearest(target)
        while True:
            ax, ay, az = P[cur]
            dx, dy, dz = target[0] - ax, target[1] - ay, target[2] - az
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            if d < 1.0:
                return False
            s = min(1.0, step / d)
            h = math.hypot(dx, dy) * s
            nz = az + dz * s
            # Steering respects the climb/sink gradient: clamp the height change to the cone.
            nz = min(max(nz, az - h * self.sink), az + h * self.climb)
            nz = min(max(nz, 0.0), span2)
            p = (ax + dx * s, ay + dy * s, nz)
            dd = math.sqrt((p[0] - ax) ** 2 + (p[1] - ay) ** 2 + (nz - az) ** 2)
            if dd < 1.0 or not self.edge_ok(ax, ay, az, p[0], p[1], p[2]):
                return True
            cur = self.add_node(cur, p, dd)
            self.try_goal(cur)
            if s >= 1.0 or not self.config.connect:
                return False

    def best_path(self) -> tuple[np.ndarray | None, float]:
        """The cheapest start->goal path held (None, inf without one)."""
        if not self.goal_nodes:
            return None, math.inf
        cost, goal_dist = self.cost, self.goal_dist
        best_k = min(self.goal_nodes, key=lambda k: cost[k] + goal_dist[k])
        chain = []
        k = best_k
        while k >= 0:
            chain.append(self.P[k])
            k = self.parent[k]
        return np.array(chain[::-1] + [self.goal_t]), cost[best_k] + goal_dist[best_k]


class _Sampler:
    """Targets for the tree: the goal (by the bias policy), the informed ellipsoid, or uniform."""

    def __init__(self, start: np.ndarray, goal: np.ndarray, span: np.ndarray, informed: bool,
                 rng: np.random.Generator) -> None:
        self.rng, self.span, self.informed = rng, span, informed
        self.c_min = float(np.linalg.norm(goal - start))
        self.centre = (start + goal) / 2.0
        self.frame = _ellipsoid_frame(start, goal)
        self.block, self.bi = rng.random((512, 4)), 0

    def draws(self) -> tuple[float, float, float, float]:
        if self.bi == len(self.block):
            self.block, self.bi = self.rng.random((512, 4)), 0
        u = self.block[self.bi]
        self.bi += 1
        return float(u[0]), float(u[1]), float(u[2]), float(u[3])

    def target(self, u1: float, u2: float, u3: float, best: float) -> tuple[float, float, float] | None:
        """A non-goal target; None when an informed draw falls outside the box (skip the iteration)."""
        span = self.span
        if self.informed and best < math.inf:
            # Uniform in the prolate spheroid of paths no longer than the best (Gammell et al.).
            c = best
            r1, r2 = c / 2.0, math.sqrt(max(c * c - self.c_min * self.c_min, 0.0)) / 2.0
            v = self.rng.normal(size=3)
            v *= (u1 ** (1.0 / 3.0)) / np.linalg.norm(v)
            x = self.centre + self.frame @ (np.array([r1, r2, r2]) * v)
            if np.any(x < 0.0) or np.any(x > span):
                return None
            return (float(x[0]), float(x[1]), float(x[2]))
        return (float(u1 * span[0]), float(u2 * span[1]), float(u3 * span[2]))


def grow_tree(world: World, start: np.ndarray, goal: np.ndarray, climb: float, sink: float,
              config: TreeConfig, bias: GoalBias, rng: np.random.Generator, *,
              max_iterations: int | None = None, deadline: float | None = None,
              t0: float | None = None, progress: Callable[[float], None] | None = None,
              hard_deadline: float | None = None) -> TreeResult:
    """Grow one tree from ``start`` until ``max_iterations`` or the ``deadline`` (perf_counter).

    With a ``hard_deadline``, a tree that holds no path yet at ``deadline`` keeps growing until
    it finds one or that later deadline passes. One iteration: draw a target (goal by the bias
    policy, else uniform or informed), extend the tree toward it, tell the policy whether a
    goal-directed extension ran free.

    ``world`` is the planning world (buffer already included). Returns the best start->goal path.
    """
    t0 = time.perf_counter() if t0 is None else t0
    tree = _Tree(world, start, goal, climb, sink, config, t0)
    sampler = _Sampler(np.asarray(start, float), np.asarray(goal, float), tree.span, config.informed, rng)
    limit = max_iterations if max_iterations is not None else 1 << 62
    while tree.it < limit:
        tree.it += 1
        it = tree.it
        if deadline is not None and (it & 3) == 0 and time.perf_counter() > deadline and (
                tree.first_iter is not None or hard_deadline is None or time.perf_counter() > hard_deadline):
            tree.it -= 1
            break
        if progress is not None and (it & 255) == 0:
            progress(it)
        u0, u1, u2, u3 = sampler.draws()
        toward_goal = bias.want_goal(u0)
        target = tree.goal_t if toward_goal else sampler.target(u1, u2, u3, tree.best_goal)
        if target is None:
            continue
        blocked = tree.extend(target)
        if toward_goal:
            bias.feedback(not blocked)
        if config.stop_at_first and tree.first_iter is not None:
            break
    t_end = time.perf_counter() - t0
    path, path_cost = tree.best_path()
    return TreeResult(np.array(tree.P), np.asarray(tree.parent), np.asarray(tree.cost), path, path_cost,
                      tree.it, t_end, tree.first_iter, tree.first_time, tree.first_cost, tree.goal_nodes)
