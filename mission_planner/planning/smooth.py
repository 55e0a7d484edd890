"""Cubic Bezier smoothing with the curvature limit, and flyable waypoints sampled from the curve.

Control points (paper 1.3, docs/paper.md): for segment W_i -> W_{i+1}, P0 = W_i, P3 = W_{i+1},
P1 = W_i + a (W_{i+1} - W_{i-1}), P2 = W_{i+1} + a (W_i - W_{i+2}), with the ends mirrored
(W_{-1} = 2 W_0 - W_1). The tangent direction at W_i does not depend on ``a``, so the curve is
G1 whatever ``a`` each segment gets. Per segment, ``a`` is lowered from ``alpha`` until the piece
passes three checks, else the segment is reported as failed:

* curvature ``|B' x B''| / |B'|^3 <= kappa_max`` on 64 samples per piece (times ``kappa_safety``,
  a 2 % margin for what lies between the samples);
* climb/sink gradient on every chord of the dense sampling (exact for that polyline);
* clearance, exact: the piece is sampled so densely that the curve never strays more than
  ``eps`` from its chord polyline -- for a cubic, B'' is linear in t, so with n chords the gap is
  at most max(|B''(0)|, |B''(1)|) / (8 n^2) -- and every chord must be clear of the threats
  inflated by the buffer plus ``eps`` (``World.segment_clear_one``, exact). Hence the curve itself
  is clear of the buffered threats.
"""
from __future__ import annotations

import math

import numpy as np

from .prune import path_length
from .tree import EdgeCheck

__all__ = ["bezier_controls", "bezier_points", "curvature", "smooth_path", "smooth_with_relief",
           "sample_waypoints", "SmoothResult", "chords_ok"]


def bezier_controls(w: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """Control points ``(M-1, 4, 3)`` for waypoints ``w`` ``(M, 3)`` and per-segment ``alphas``."""
    w = np.asarray(w, dtype=float)
    ext = np.vstack([2 * w[0] - w[1], w, 2 * w[-1] - w[-2]])
    a = np.asarray(alphas, dtype=float)[:, None]
    p0, p3 = ext[1:-2], ext[2:-1]
    p1 = p0 + a * (ext[2:-1] - ext[:-3])
    p2 = p3 + a * (ext[1:-2] - ext[3:])
    return np.stack([p0, p1, p2, p3], axis=1)


def bezier_points(c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points of one cubic with controls ``c`` ``(4, 3)`` at parameters ``t``."""
    t = np.asarray(t, dtype=float)[:, None]
    u = 1.0 - t
    return u ** 3 * c[0] + 3 * u * u * t * c[1] + 3 * u * t * t * c[2] + t ** 3 * c[3]


def curvature(c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Curvature ``|B' x B''| / |B'|^3`` of one cubic at parameters ``t``."""
    t = np.asarray(t, dtype=float)[:, None]
    u = 1.0 - t
    d1 = 3 * (u * u * (c[1] - c[0]) + 2 * u * t * (c[2] - c[1]) + t * t * (c[3] - c[2]))
    d2 = 6 * (u * (c[2] - 2 * c[1] + c[0]) + t * (c[3] - 2 * c[2] + c[1]))
    num = np.linalg.norm(np.cross(d1, d2), axis=1)
    den = np.linalg.norm(d1, axis=1) ** 3
    return np.where(den > 1e-12, num / np.maximum(den, 1e-12), np.inf)


def _n_chords(c: np.ndarray, eps: float) -> int:
    """Chords per piece so the curve stays within ``eps`` of its chord polyline (see module doc)."""
    m = max(np.linalg.norm(c[2] - 2 * c[1] + c[0]), np.linalg.norm(c[3] - 2 * c[2] + c[1])) * 6.0
    return max(4, int(math.ceil(math.sqrt(m / (8.0 * eps)))))


class SmoothResult:
    """The smoothed curve: dense samples, per-segment alpha, curvature and which segments failed."""

    def __init__(self, points: np.ndarray, point_kappa: np.ndarray, kappa: np.ndarray,
                 alphas: np.ndarray, failed: list[int], controls: np.ndarray) -> None:
        self.points, self.point_kappa, self.kappa = points, point_kappa, kappa
        self.alphas, self.failed, self.controls = alphas, failed, controls

    @property
    def max_curvature(self) -> float:
        return float(self.kappa.max()) if len(self.kappa) else 0.0

    @property
    def length(self) -> float:
        return path_length(self.points)


def chords_ok(pts: list[tuple[float, float, float]], edge_ok: EdgeCheck) -> bool:
    """Every chord between consecutive points passes the directed edge test (exact).

    With a test from ``tree.make_edge_check`` (it says its world and gradients), a chord that is
    plainly within the gradients (by more than a micrometre per metre) and whose ground track
    misses every threat's buffered footprint disk is passed without the scalar test: both
    threat solids lie over their footprints, so such a chord is clear at any altitude. Every
    other chord gets the scalar test; the answer is the scalar test's.
    """
    world = getattr(edge_ok, "world", None)
    if world is None or len(pts) < 8 or not world.threats:
        return all(edge_ok(*pts[j], *pts[j + 1]) for j in range(len(pts) - 1))
    from .firstpath import footprint_disks

    try:
        disks = footprint_disks(world)
    except TypeError:                            # a solid without a footprint: no screening
        return all(edge_ok(*pts[j], *pts[j + 1]) for j in range(len(pts) - 1))
    P = np.asarray(pts, dtype=float)
    a, d = P[:-1], np.diff(P, axis=0)
    h = np.hypot(d[:, 0], d[:, 1])
    plain = (d[:, 2] < h * edge_ok.climb - 1e-6 * h) & (-d[:, 2] < h * edge_ok.sink - 1e-6 * h)
    L2 = np.where(h > 0, h * h, 1.0)
    for cx, cy, r in disks:
        ex, ey = cx - a[:, 0], cy - a[:, 1]
        t = np.clip((ex * d[:, 0] + ey * d[:, 1]) / L2, 0.0, 1.0)
        plain &= (ex - t * d[:, 0]) ** 2 + (ey - t * d[:, 1]) ** 2 > (r + 1e-3) ** 2
    return all(edge_ok(*pts[j], *pts[j + 1]) for j in np.flatnonzero(~plain).tolist())


def smooth_path(w: np.ndarray, edge_ok_eps: EdgeCheck, kappa_max: float, *, alpha: float = 1.0 / 6.0,
                eps: float = 1.0, kappa_safety: float = 0.98, min_alpha: float = 0.02,
                only_lower: bool = False) -> SmoothResult:
    """Smooth waypoints ``w`` into a G1 chain of cubics that passes the module's three checks.

    ``edge_ok_eps`` is the directed edge test against the threats inflated by buffer + ``eps``
    with the aircraft's full gradient limit. A segment that fails at every alpha down to
    ``min_alpha`` keeps its corner (the straight chord, alpha 0) and is listed in ``failed``.
    ``only_lower`` is the paper's rule: start at ``alpha`` and only ever lower it (by default a
    rounder 1.5 and 2 times ``alpha`` are tried first, which helps tight corners).
    """
    w = np.asarray(w, dtype=float)
    n_seg = len(w) - 1
    alphas = np.zeros(n_seg)
    pieces: list[np.ndarray] = []
    pkappas: list[np.ndarray] = []
    kappas: list[np.ndarray] = []
    failed: list[int] = []
    tk = np.linspace(0.0, 1.0, 64)
    # The nominal alpha first, then rounder (helps at corners), then flatter (hugs the chord).
    trial = [alpha] if only_lower else [alpha, 1.5 * alpha, 2.0 * alpha]
    a = 0.7 * alpha
    while a >= min_alpha:
        trial.append(a)
        a *= 0.7
    for i in range(n_seg):
        chosen = None
        for a in trial:
            al = np.zeros(n_seg)
            al[i] = a
            c = bezier_controls(w, al)[i]
            k = curvature(c, tk)
            if not np.all(k <= kappa_max * kappa_safety):
                continue
            td = np.linspace(0.0, 1.0, _n_chords(c, eps) + 1)
            pts = bezier_points(c, td)
            if not chords_ok([tuple(p) for p in pts.tolist()], edge_ok_eps):
                continue
            chosen = (a, pts, k, curvature(c, td))
            break
        if chosen is None:
            # Straight chord: the corner stays (curvature unbounded there); reported as failed.
            failed.append(i)
            pts = np.array([w[i], w[i + 1]])
            chosen = (0.0, pts, np.array([math.inf]), np.array([math.inf, math.inf]))
        alphas[i] = chosen[0]
        first = 0 if i == 0 else 1
        pieces.append(chosen[1][first:])
        pkappas.append(chosen[3][first:])
        kappas.append(chosen[2])
    controls = bezier_controls(w, alphas) if n_seg else np.zeros((0, 4, 3))
    return SmoothResult(np.vstack(pieces), np.concatenate(pkappas),
                        np.concatenate(kappas) if kappas else np.zeros(0), alphas, failed, controls)


def sample_waypoints(curve: np.ndarray, kappa_at: np.ndarray, edge_ok: EdgeCheck, *,
                     tolerance_m: float = 10.0, acceptance_radius_m: float = 100.0,
                     max_spacing_m: float = 3000.0) -> np.ndarray:
    """Flyable waypoints taken from the dense ``curve`` (start first, goal last).

    Spacing rule: an L1-style follower flies (close to) the chords between waypoints, and a chord
    of length s on a curve of curvature k sits k s^2 / 8 inside it; so the spacing is
    ``s = sqrt(8 * tolerance_m / k)`` for the largest curvature between the two waypoints, never
    less than twice the SITL's acceptance radius (a closer waypoint would be "reached" before the
    turn toward it began) and never more than ``max_spacing_m``. Each chord must also pass
    ``edge_ok`` (exact clearance against the buffered threats, gradient); where it does not, the
    next waypoint is pulled back along the curve until it does.
    """
    curve = np.asarray(curve, dtype=float)
    if len(curve) <= 2:
        return curve.copy()
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = np.asarray(kappa_at, dtype=float)
    pts = [tuple(p) for p in curve.tolist()]
    out = [0]
    i = 0
    n = len(curve)
    while i < n - 1:
        j = i + 1
        kmax = 0.0
        while j < n - 1:
            kmax = max(kmax, k[j])
            allowed = math.sqrt(8.0 * tolerance_m / kmax) if kmax > 0 else math.inf
            allowed = min(max(allowed, 2.0 * acceptance_radius_m), max_spacing_m)
            if s[j + 1] - s[i] > allowed:
                break
            j += 1
        while j > i + 1 and not edge_ok(*pts[i], *pts[j]):
            j -= 1
        out.append(j)
        i = j
    return curve[out]


def smooth_with_relief(w: np.ndarray, edge_ok_eps: EdgeCheck, edge_ok_plan: EdgeCheck,
                       kappa_max: float, *, max_rounds: int = 12, **kw) -> tuple[SmoothResult, np.ndarray]:
    """``smooth_path``, and where a segment fails, give its corner room and try again.

    A corner whose neighbouring waypoints sit close gets a tight curve (the tangent scales with
    W_{i+1} - W_{i-1}). Each round drops, next to every failed segment, one interior waypoint whose
    neighbours see each other under ``edge_ok_plan`` -- on a straight run that leaves the polyline
    unchanged and only lengthens the corner's lever arms. Returns the result and the waypoints used.
    """
    w = np.asarray(w, dtype=float)
    sm = smooth_path(w, edge_ok_eps, kappa_max, **kw)
    for _ in range(max_rounds):
        if not sm.failed or len(w) <= 3:
            break
        drop: set[int] = set()
        for i in sm.failed:
            # Prefer the outer neighbours (i-1, i+2) over the corner's own ends (i, i+1).
            for j in (i - 1, i + 2, i, i + 1):
                if 0 < j < len(w) - 1 and j not in drop and (j - 1) not in drop and (j + 1) not in drop \
                        and edge_ok_plan(*w[j - 1], *w[j + 1]):
                    drop.add(j)
                    break
        if not drop:
            break
        w = np.delete(w, sorted(drop), axis=0)
        sm = smooth_path(w, edge_ok_eps, kappa_max, **kw)
    return sm, w
