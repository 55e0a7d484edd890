"""Greedy pruning of a tree path and the finishing step that slides waypoints along threat surfaces.

Both only ever accept an edge that the directed ``edge_ok`` test passes (exact clearance against
the planning world and the climb/sink gradient), so their output is flyable by construction.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..world import World
from .tree import EdgeCheck

__all__ = ["greedy_prune", "densify", "slide_along_threats", "path_length"]


def path_length(path: np.ndarray) -> float:
    """Length of a polyline ``(N, 3)`` in metres."""
    p = np.asarray(path, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def greedy_prune(path: np.ndarray, edge_ok: EdgeCheck, rule: str = "farthest") -> np.ndarray:
    """Drop redundant nodes: from the current node jump to the farthest later node it sees.

    ``rule="farthest"`` scans back from the goal (our reading, docs/paper.md); ``rule="first-blocked"`` is the
    paper's literal rule (walk forward to the first blocked node k, keep k-1). Start and goal stay.
    """
    pts = [tuple(map(float, p)) for p in np.asarray(path, dtype=float)]
    n = len(pts)
    if n <= 2:
        return np.array(pts)
    out = [pts[0]]
    i = 0
    while i < n - 1:
        nxt = i + 1
        if rule == "farthest":
            for j in range(n - 1, i + 1, -1):
                if edge_ok(*pts[i], *pts[j]):
                    nxt = j
                    break
        elif rule == "first-blocked":
            j = i + 2
            while j < n and edge_ok(*pts[i], *pts[j]):
                j += 1
            nxt = j - 1
        else:
            raise ValueError(f"unknown pruning rule {rule!r}")
        out.append(pts[nxt])
        i = nxt
    return np.array(out)


def densify(path: np.ndarray, spacing: float) -> np.ndarray:
    """Insert evenly spaced points so no segment is longer than ``spacing`` (same polyline)."""
    p = np.asarray(path, dtype=float)
    out = [p[0]]
    for a, b in zip(p[:-1], p[1:]):
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        out.extend(a + (b - a) * (np.arange(1, k + 1)[:, None] / k))
    return np.array(out)


def _remove_redundant(pts: list[list[float]], edge_ok: EdgeCheck) -> list[list[float]]:
    """One left-to-right sweep dropping every vertex whose neighbours see each other."""
    out = [pts[0]]
    for i in range(1, len(pts) - 1):
        if not edge_ok(*out[-1], *pts[i + 1]):
            out.append(pts[i])
    out.append(pts[-1])
    return out


def slide_along_threats(path: np.ndarray, edge_ok: EdgeCheck, world: World, *,
                        spacings: tuple[float, ...] = (1000.0, 500.0, 250.0), max_passes: int = 60,
                        tol_m: float = 0.05, deadline: float | None = None) -> np.ndarray:
    """Shorten a feasible path by moving its vertices, keeping every edge exactly clear.

    Shortcut-and-midpoint relaxation stalls 1-2 % above the optimum (measured): a vertex that rests
    against a threat cannot move toward its neighbours' chord, because that move points into the
    threat. Here each interior vertex first tries the chord move; when that is blocked it tries the
    descent direction of its two edges' length with the inward component along the nearest
    threat's outward normal removed, i.e. it *slides* along the threat surface. Every trial is
    halved until both of its edges pass ``edge_ok`` and the length drops. A pass ends with a sweep
    that drops vertices whose neighbours see each other. Coarse to fine: the path is relaxed with
    vertices every ``spacings[0]`` metres, then re-densified to each finer spacing (relaxation
    spreads along a chain in O(n^2) passes, so the coarse levels do the long-range work cheaply).
    A level stops when a pass gains less than ``tol_m`` metres or after ``max_passes``; everything
    stops at ``deadline`` (perf_counter). Start and goal stay.
    """
    pts = [list(map(float, p)) for p in np.asarray(path, dtype=float)]
    for spacing in spacings:
        pts = [list(map(float, p)) for p in densify(np.array(_remove_redundant(pts, edge_ok)), spacing)]
        if _relax(pts, edge_ok, world, spacing, max_passes, tol_m, deadline):
            break
    return np.array(_remove_redundant(pts, edge_ok))


def _relax(pts: list[list[float]], edge_ok: EdgeCheck, world: World, spacing: float,
           max_passes: int, tol_m: float, deadline: float | None) -> bool:
    """Gauss-Seidel passes over ``pts`` in place; True when the deadline stopped them."""
    sqrt = math.sqrt
    for it in range(max_passes):
        if len(pts) <= 2:
            break
        arr = np.array(pts)
        _, sd, normals = world.nearest_threat(arr)
        near = (sd < 2.0 * spacing).tolist()
        nl = normals.tolist()
        gain = 0.0
        for i in range(1, len(pts) - 1):
            if deadline is not None and (i & 7) == 0 and time.perf_counter() > deadline:
                return True
            a, p, b = pts[i - 1], pts[i], pts[i + 1]
            pa = [p[k] - a[k] for k in range(3)]
            pb = [p[k] - b[k] for k in range(3)]
            la = sqrt(pa[0] ** 2 + pa[1] ** 2 + pa[2] ** 2)
            lb = sqrt(pb[0] ** 2 + pb[1] ** 2 + pb[2] ** 2)
            if la < 1e-6 or lb < 1e-6:
                continue
            l0 = la + lb
            ab = [b[k] - a[k] for k in range(3)]
            ab2 = ab[0] ** 2 + ab[1] ** 2 + ab[2] ** 2
            s = ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1] + (p[2] - a[2]) * ab[2]) / ab2 if ab2 > 0 else 0.5
            s = min(max(s, 0.0), 1.0)
            chord = [a[k] + s * ab[k] - p[k] for k in range(3)]
            reach = sqrt(chord[0] ** 2 + chord[1] ** 2 + chord[2] ** 2)
            if reach < 1e-3:
                continue
            moves = [chord]
            if near[i]:
                g = [-(pa[k] / la + pb[k] / lb) for k in range(3)]
                n = nl[i]
                gn = g[0] * n[0] + g[1] * n[1] + g[2] * n[2]
                if gn < 0.0:
                    g = [g[k] - gn * n[k] for k in range(3)]
                gl = sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
                if gl > 1e-9:
                    moves.append([g[k] * reach / gl for k in range(3)])
            for mv in moves:
                lam = 1.0
                done = False
                for _ in range(8):
                    q = [p[k] + lam * mv[k] for k in range(3)]
                    l1 = sqrt(sum((q[k] - a[k]) ** 2 for k in range(3))) + sqrt(sum((q[k] - b[k]) ** 2 for k in range(3)))
                    if l1 < l0 - 1e-6 and q[2] >= 0.0 and edge_ok(*a, *q) and edge_ok(*q, *b):
                        pts[i] = q
                        gain += l0 - l1
                        done = True
                        break
                    lam *= 0.5
                if done:
                    break
        if gain < tol_m:
            break
    return False
