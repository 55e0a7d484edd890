"""The offline formation study (paper section 3.2, Tables 3 and 4).

For each scenario and leader path (one planner run per seed) the leader flies its planned curve
at the scenario's cruise speed, and every follower flies it twice:

* **APF off** -- the paper's baseline: a rigid copy of the leader's path at the body-frame
  offset, i.e. the follower sits exactly on ``P_ideal`` at every instant;
* **APF on** -- the follower runs ``apf.follower_command`` at ``control_hz`` and flies the
  commanded velocity through sitl_sim's point-mass model and its ``velocity_command`` guidance,
  i.e. with the same speed, bank, roll-rate, climb and acceleration limits as in the SITL.

The leader is kinematic: it moves along the planned curve at cruise speed with its attitude
taken from the curve's tangent (heading = ENU azimuth, pitch = flight-path angle); the planner
guarantees the curve's curvature and climb gradient are flyable.

Metrics (per run, then per scenario; distances are to the *bare* threat surfaces, as the
paper's tables, not to the planning buffer):

* ``min_threat_distance_m``: minimum over runs, followers and time of the signed distance to
  the nearest threat surface;
* ``std_nearest_threat_m``: standard deviation over runs of each run's minimum distance to the
  nearest threat (our reading of the paper's "std dev of the distance to the nearest threat":
  a spread of tens of metres, so it cannot be the spread along one flight, which is kilometres);
* ``formation_rms_m``: RMS of |P - P_ideal| over time, followers and runs;
* ``min_separation_m``: minimum distance between any two aircraft (leader included);
* ``shell_toggles_per_min``: entries into or exits from "some threat within delta_r", per
  follower per minute of flight; ``turn_reversals_per_min``: switches between a left and a
  right turn both above half the maximum turn rate, per follower per minute (chattering).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from .apf import (ApfParams, follower_command, heading_and_pitch, ideal_positions,
                  previewed_feedforward, previewed_slot_velocities, slot_velocities, smooth_turn_rate,
                  steady_turn_rate)
from .errors import PlanningError
from .frames import enu_to_ned, ned_to_enu
from .scenario import Scenario, load_scenario
from .world import AAA, Radar, World

__all__ = ["LeaderPath", "LeaderTrajectory", "RunResult", "StudyConfig", "formation_slots",
           "leader_trajectory", "fly_formation", "run_one", "run_study", "summarise",
           "random_layout", "table3", "table4", "METRIC_KEYS", "FormUp", "form_up_orbit", "circle_tangent", "arc_points",
           "planning_scenario"]

#: the form-up's way in keeps this much more than the shell from every threat surface: the
#: takeoff and the autopilot's tracking leave the planned straight by tens of metres (scenario 3,
#: with none: the leader 493 m from a surface, inside the 500 m shell, on its climb-out)
WAY_IN_MARGIN_M = 50.0

#: The JSON contract's per-mode metrics.
METRIC_KEYS = ("min_threat_distance_m", "std_nearest_threat_m", "formation_rms_m",
               "min_separation_m", "shell_toggles_per_min")


@dataclass
class LeaderPath:
    """A leader path to fly and what the planner said about it."""

    points: np.ndarray                   # (K, 3) ENU, the curve to fly
    length_m: float
    first_iterations: float | None = None
    planner: str = "given"
    seed: int | None = None


@dataclass
class LeaderTrajectory:
    """The leader sampled at the control rate: time, position, velocity, heading, pitch."""

    t: np.ndarray          # (T,)
    p: np.ndarray          # (T, 3)
    v: np.ndarray          # (T, 3)
    azimuth: np.ndarray    # (T,) ENU rad
    pitch: np.ndarray      # (T,) rad


@dataclass(frozen=True)
class StudyConfig:
    """Knobs of one study (the APF's own live in ``apf``)."""

    followers: int = 0                   # 0: the scenario's offsets
    control_hz: float = 10.0             # the follow process's default tick
    model_dt_s: float = 0.05             # aircraft model step
    min_slot_spacing_m: float = 120.0    # extra slots keep this from every slot and the leader
    reversal_frac: float = 0.5           # turn reversal: |rate| above this x max turn rate
    formation_aware: bool = False        # plan the leader in the formation's envelope (planning_scenario)


@dataclass
class RunResult:
    """Metrics of one leader path (and, if asked, its time series for figures)."""

    scenario: str
    planner: str
    seed: int | None
    path_length_m: float
    first_iterations: float | None
    duration_s: float
    off: dict
    on: dict
    series: dict | None = None


# ---------------------------------------------------------------------------- slots
def formation_slots(offsets: np.ndarray, n: int, min_spacing_m: float = 120.0) -> np.ndarray:
    """``n`` body-frame slots: the given offsets first, then mirrored and echeloned extras.

    Extras are tried in order -- the mirror image (x -> -x) of each slot, then echelons that
    repeat the first slot's step further back on both sides -- and kept when at least
    ``min_spacing_m`` from every slot so far and from the leader (the origin).
    """
    offsets = np.asarray(offsets, float).reshape(-1, 3)
    if len(offsets) == 0:
        offsets = np.array([[150.0, -150.0, -150.0]])   # the paper's slot
    slots = [o for o in offsets[:n]]
    base = offsets[0]
    step = np.array([abs(base[0]) or 150.0, min(base[1], -50.0), base[2]])
    cands = [o * np.array([-1.0, 1.0, 1.0]) for o in offsets]
    for k in range(2, 64):
        for side in (1.0, -1.0):
            cands.append(np.array([side * k * step[0], k * step[1], step[2]]))
    for c in cands:
        if len(slots) >= n:
            break
        pts = np.vstack(slots + [np.zeros(3)])
        if np.linalg.norm(pts - c, axis=1).min() >= min_spacing_m:
            slots.append(c)
    if len(slots) < n:
        raise ValueError(f"cannot place {n} slots {min_spacing_m} m apart")
    return np.array(slots[:n])


# ---------------------------------------------------------------------------- form-up
@dataclass(frozen=True)
class FormUp:
    """Where the formation forms up before the defended area, as flown by the leader:

    launch -> ``entry`` (straight, to the orbit's tangent point) -> orbit about ``centre``
    (``radius_m``, ``clockwise`` or not) until the followers hold their slots -> leave it at
    ``exit_point`` on the tangent -> ``exit_route`` (the straight's end, then an arc of
    ``radius_m`` tangent to the path) -> planned waypoint ``rejoin`` heading along the path;
    or, for an orbit tangent to the path, from ``exit_point`` (on a planned leg) straight on
    along it to waypoint ``rejoin`` (``exit_route`` empty). Every turn of the route is the
    orbit's or an arc of the same radius: no corner the formation cannot follow."""

    centre: np.ndarray        # (3,) ENU, at the altitude the orbit is flown
    radius_m: float
    rejoin: int               # index into the planned waypoints
    note: str
    exit_point: np.ndarray | None = None   # (3,) ENU: where the orbit's tangent leaves for the rejoin arc
    clockwise: bool = True
    entry: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))       # (K, 3) waypoints before the orbit
    exit_route: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) after it, before ``rejoin``
    detour_m: float = 0.0     # expected route (waits in the orbit included) minus the planned path it replaces


def _perp(t: np.ndarray) -> np.ndarray:
    """Left normals of unit vectors ``(..., 2)``."""
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def circle_tangent(c_a: np.ndarray, rho_a: float | np.ndarray, c_b: np.ndarray, rho_b: float | np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The common tangent flown from circle a to circle b (pure geometry, batched over rows).

    ``c_*`` ``(N, 2)`` centres; ``rho_*`` signed radii: positive = turning left
    (counter-clockwise), negative = right, 0 = a point. A point on a circle flown with unit
    velocity t is c - rho * perp(t) (the centre lies on the turn's side). Returns (t, p_a, p_b,
    L): the straight's direction, where it leaves a and meets b, and its length; rows with no
    such tangent (one circle inside the other's reach) have L = NaN.
    """
    c_a, c_b = np.atleast_2d(c_a)[:, :2], np.atleast_2d(c_b)[:, :2]
    d = c_b - c_a
    k = np.broadcast_to(np.asarray(rho_b, float) - np.asarray(rho_a, float), (len(d),))
    dd = np.einsum("ij,ij->i", d, d)
    with np.errstate(invalid="ignore"):
        L = np.sqrt(dd - k * k)                       # D = L t + k perp(t), |D|^2 = L^2 + k^2
    phi = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(k, L)
    t = np.column_stack([np.cos(phi), np.sin(phi)])
    ra = np.broadcast_to(np.asarray(rho_a, float), (len(d),))[:, None]
    rb = np.broadcast_to(np.asarray(rho_b, float), (len(d),))[:, None]
    return t, c_a - ra * _perp(t), c_b - rb * _perp(t), L


def arc_points(centre: np.ndarray, rho: float, a: np.ndarray, b: np.ndarray, step_deg: float = 10.0
               ) -> np.ndarray:
    """Points ``(K, 2)`` along the circle about ``centre`` flown with signed radius ``rho``
    (positive = counter-clockwise) from ``a`` to ``b`` (both on it), ``b`` included, ``a`` not;
    at most ``step_deg`` apart (an L1 follower flies the chords: sagitta r (1 - cos(step/2)))."""
    r = abs(rho)
    s = 1.0 if rho > 0 else -1.0
    a0 = math.atan2(a[1] - centre[1], a[0] - centre[0])
    b0 = math.atan2(b[1] - centre[1], b[0] - centre[0])
    sweep = (s * (b0 - a0)) % (2.0 * math.pi)
    n = max(1, int(math.ceil(math.degrees(sweep) / step_deg)))
    ang = a0 + s * sweep * np.arange(1, n + 1) / n
    return np.column_stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)])


#: a grid orbit: its cheapest this many ways out per rejoin waypoint and turn direction are
#: checked for clearance
GRID_TRIES = 8

#: a way in over a turning circle: the cheapest this many circles per orbit are checked for a
#: clear second straight
VIA_TRIES = 16


def _via_points(shell_w: World, src: np.ndarray, size: np.ndarray, z: float, spacing_m: float,
                turn_m: float, min_leg_m: float) -> np.ndarray:
    """Centres ``(V, 3)`` of the turning circles (radius ``turn_m``) a two-leg way in may turn
    on: on a ``2 spacing_m`` grid, every such circle inside the box and outside every shell
    (``shell_w``: the world inflated by the shell), at least ``min_leg_m + turn_m`` from
    ``src`` (the first straight must be long enough for the takeoff's climb)."""
    m = turn_m
    xs = np.arange(m, size[0] - m + 1e-9, 2.0 * spacing_m)
    ys = np.arange(m, size[1] - m + 1e-9, 2.0 * spacing_m)
    if not len(xs) or not len(ys):
        return np.zeros((0, 3))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
    low = np.column_stack([v[:, :2], np.full(len(v), float(src[2]))])      # see _ways_in
    return v[(shell_w.clearance(low) >= m) & (np.linalg.norm(v[:, :2] - src[:2], axis=1) >= min_leg_m + m)]


def _ways_in(shell_w: World, src: np.ndarray, grid: np.ndarray, rho: float, min_entry_m: float,
             vias: np.ndarray, turn_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, list]:
    """For every orbit centre of ``grid`` ``(N, 3)`` flown with signed radius ``rho``: whether a
    way in from ``src`` stays out of every shell, its length and its waypoints (``(K, 3)``, the
    orbit's tangent point last, at the orbit's height). The straight to the tangent point if it
    is clear and at least ``min_entry_m`` long (the takeoff runs straight toward the first
    point); else the shortest over the turning circles ``vias`` (``_via_points``, radius
    ``turn_m``, flown either way round) of: straight to the circle, arc on it, straight to the
    orbit -- no corner anywhere, every turn at least ``turn_m`` wide. The legs are checked at
    the launch's height: the leader climbs along them, and the takeoff climbs at less than the
    planned gradient (a radar's dome is nearer further down)."""
    n, z0 = len(grid), float(grid[0, 2]) if len(grid) else 0.0
    zc = float(src[2])
    _, _, p_in, L = circle_tangent(np.broadcast_to(src[:2], (n, 2)), 0.0, grid[:, :2], rho)
    ok = np.isfinite(L) & (L >= min_entry_m)
    tangent = np.column_stack([np.where(ok[:, None], p_in, src[:2]), np.full(n, z0)])
    ok &= shell_w.segment_clear(np.broadcast_to(src, (n, 3)), np.column_stack([tangent[:, :2], np.full(n, zc)]))
    entries: list = [tangent[i][None] for i in range(n)]
    L = np.where(ok, L, np.inf)
    todo = np.flatnonzero(~ok)
    for sv in (1.0, -1.0):
        if not len(todo) or not len(vias) or not turn_m > 0:
            break
        rv = sv * turn_m
        nv = len(vias)
        # the first straight: launch -> circle, per via
        _, _, q1, L1 = circle_tangent(np.broadcast_to(src[:2], (nv, 2)), 0.0, vias[:, :2], rv)
        good = np.isfinite(L1) & (L1 >= min_entry_m)
        if good.any():
            q1z = np.column_stack([q1[good], np.full(int(good.sum()), zc)])
            good[good] = shell_w.segment_clear(np.broadcast_to(src, q1z.shape), q1z)
        vi = np.flatnonzero(good)
        if not len(vi):
            continue
        # the second: circle -> orbit, every (via, orbit) pair at once
        nt = len(todo)
        cv = np.repeat(vias[vi, :2], nt, axis=0)
        _, q2, p_o, L2 = circle_tangent(cv, rv, np.tile(grid[todo, :2], (len(vi), 1)), rho)
        a1 = np.repeat(np.arctan2(q1[vi, 1] - vias[vi, 1], q1[vi, 0] - vias[vi, 0]), nt)
        a2 = np.arctan2(q2[:, 1] - cv[:, 1], q2[:, 0] - cv[:, 0])
        sweep = (sv * (a2 - a1)) % (2.0 * math.pi)
        cost = np.repeat(L1[vi], nt) + turn_m * sweep + np.where(np.isfinite(L2), L2, np.inf)
        cost = np.where(np.isfinite(cost) & (cost < np.tile(L[todo], len(vi))), cost, np.inf).reshape(len(vi), nt)
        # per orbit, the cheapest via whose second straight is clear: the clearance checks
        # (what costs time) only for each orbit's best few, not for every pair
        clear = np.zeros(cost.shape, bool)
        for _ in range(VIA_TRIES):
            k = cost.argmin(axis=0)
            cols = np.flatnonzero(np.isfinite(cost[k, np.arange(nt)]) & ~clear[k, np.arange(nt)])
            if not len(cols):
                break
            pair = k[cols] * nt + cols
            ok2 = shell_w.segment_clear(np.column_stack([q2[pair], np.full(len(pair), zc)]),
                                        np.column_stack([p_o[pair], np.full(len(pair), zc)]))
            clear[k[cols[ok2]], cols[ok2]] = True
            cost[k[cols[~ok2]], cols[~ok2]] = np.inf
        cost = np.where(clear, cost, np.inf)
        k = cost.argmin(axis=0)
        for col in np.flatnonzero(np.isfinite(cost[k, np.arange(nt)])):
            row, pair = todo[col], k[col] * nt + col
            c = vias[vi[k[col]]]
            arc = arc_points(c, rv, q1[vi[k[col]]], q2[pair])
            pts = np.vstack([q1[vi[k[col]]][None], arc, p_o[pair][None]])
            L[row] = cost[k[col], col]
            entries[row] = np.column_stack([pts, np.full(len(pts), z0)])
    ok = np.isfinite(L)
    return ok, np.where(ok, L, 0.0), entries


#: form-up: a metre of way in beyond the leader's flight until the followers are expected ready
#: weighs this much in the orbit's choice: the formation forms up as early as it can (a long way
#: in is flown unformed: an orbit at the path's end, after a straight way in along it, would
#: cost nothing and form up nothing)
LATE_ORBIT_WEIGHT = 10.0


def meets_a_shell(bare: World, wp: np.ndarray, reach_m: float) -> bool:
    """Whether a slot flown along the planned path ``wp`` comes within an influence shell: a leg
    within ``reach_m`` (the shell plus the slots' extent) of a bare threat surface."""
    wp = np.asarray(wp, float).reshape(-1, 3)
    return len(wp) > 1 and bool(np.any(bare.segment_clearance(wp[:-1], wp[1:]) <= reach_m))


def first_threat_leg(bare: World, wp: np.ndarray, reach_m: float) -> int:
    """The formation's first threat on a planned path: the first leg within ``reach_m`` (the
    shell plus the slots' extent) of a bare threat surface; the last leg when there is none."""
    seg = bare.segment_clearance(wp[:-1], wp[1:]) if len(wp) > 1 else np.zeros(0)
    defended = np.flatnonzero(seg <= reach_m)
    last = int(defended[0]) if len(defended) else len(wp) - 2
    return max(0, min(last, len(wp) - 2))


def _wait_laps(pre_m: np.ndarray, ready_m: np.ndarray, lap_m: float) -> np.ndarray:
    """Whole laps of the orbit the leader flies past its exit before every follower is expected
    ready: it reaches the exit first after ``pre_m`` (way in and the arc to the exit); the
    followers are ready after ``ready_m`` of its flight."""
    return np.ceil(np.maximum(0.0, np.asarray(ready_m, float) - pre_m) / lap_m)


def _arc_m(centre: np.ndarray, rho: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Length of the arcs flown about ``centre`` (rows, ``(N, 2)``) with signed radius ``rho``
    (positive = counter-clockwise) from ``a`` to ``b`` (``(N, 2)``, both on the circle)."""
    s = 1.0 if rho > 0 else -1.0
    a0 = np.arctan2(a[:, 1] - centre[:, 1], a[:, 0] - centre[:, 0])
    b0 = np.arctan2(b[:, 1] - centre[:, 1], b[:, 0] - centre[:, 0])
    return abs(rho) * ((s * (b0 - a0)) % (2.0 * math.pi))


def _tangent_orbits(wp: np.ndarray, last: int, rho: float, step_m: float) -> tuple[np.ndarray, ...]:
    """Orbits of signed radius ``rho`` tangent to the planned legs 0..``last``, flown along
    them: (leg index, tangent point ``(N, 3)`` on the leg at its planned height, centre
    ``(N, 3)`` at that height, distance of the tangent point along the path). The tangent
    points lie ``step_m`` apart and at least that much before the leg's end (the next item)."""
    legs, pts, s0 = [], [], 0.0
    s_of = []
    for j in range(last + 1):
        d = wp[j + 1] - wp[j]
        L = float(np.linalg.norm(d[:2]))
        if L >= step_m:
            ds = np.arange(0.0, L - step_m + 1e-9, step_m)
            legs.append(np.full(len(ds), j))
            pts.append(wp[j] + np.outer(ds / L, d))
            s_of.append(s0 + ds * float(np.linalg.norm(d)) / L)
        s0 += float(np.linalg.norm(d))
    if not legs:
        return np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    leg, p, s = np.concatenate(legs), np.vstack(pts), np.concatenate(s_of)
    u = np.diff(wp[:, :2], axis=0)[leg]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    c = np.column_stack([p[:, :2] + rho * _perp(u), p[:, 2]])    # a point on it: c - rho perp(u)
    return leg, p, c, s


def form_up_orbit(world: World, waypoints: np.ndarray, radius_m: float, extent_m: float,
                  shell_m: float, max_gradient: float, spacing_m: float = 250.0,
                  launch: np.ndarray | None = None, min_entry_m: float = 0.0,
                  turn_radius_m: float | None = None,
                  ready_m: float | Callable[[np.ndarray], np.ndarray] = 0.0,
                  tangent: bool = True, rejoin_anywhere: bool = True,
                  settle_m: float | None = None, way_in_m: float = math.inf,
                  orbit_margin_m: float = 0.0,
                  chase_m: tuple[float, float] | None = None) -> tuple[FormUp | None, str]:
    """Choose a form-up orbit and the route to and from it (pure geometry; ``world`` buffered).

    Every orbit, with every slot (``extent_m``) around it, stays ``keep = max(shell_m, buffer +
    extent_m)`` plus ``orbit_margin_m`` from every bare threat surface (the leader outside the
    APF's influence shell, every slot outside the planning buffer, and room for the followers
    still chasing their slots around it), the leader's circle inside the box; flown either way
    round. Two kinds:

    * tangent to a planned leg at or before the formation's first threat (the first planned leg
      within ``shell_m + extent_m`` of a surface: a slot in the shell), at the path's height
      there (``tangent``): the leader leaves it where it touches the path, along the path -- no
      way out at all -- at least ``settle_m`` (default 0.75 ``radius_m``) before the path's next
      point within ``shell_m + extent_m`` of a surface (the slots' lag in the orbit decays on
      that straight before a slot meets a shell);
    * centred on a ``spacing_m`` grid at the first waypoint's altitude, left on a tangent to an
      arc of the same radius that meets planned waypoint j (at or before that leg) heading along
      the path; the way out climbs within ``max_gradient`` and keeps its slots outside every
      shell if it can, else the leader outside them, else the slots outside the planning buffer.

    The leader comes from ``launch`` (default: the first waypoint at 100 m, where the takeoff
    ends) straight to the orbit's tangent point (at least ``min_entry_m`` away: the takeoff's
    straight climb must end before it) or, where no such straight stays out of the shells (a
    start boxed in by threats and the box's edge), by a straight, an arc of radius
    ``turn_radius_m`` (default the orbit's; the formation's turn radius at least, so that every
    slot can follow it) and a straight (``_ways_in``); the way in stays ``shell_m +
    WAY_IN_MARGIN_M`` out (the leader must not enter the shell before its followers have formed
    up).

    The cheapest wins: the distance the leader flies until it is back on the path, minus the
    planned path's up to there -- way in, the orbit's arc to the exit, as many more laps as it
    takes until every follower is expected ready (``ready_m``: the leader's flight from the
    launch by then, a number or a function of the orbit's height) and the way out; a metre of
    way in beyond that ready distance or ``way_in_m``, whichever is shorter, weighs
    LATE_ORBIT_WEIGHT more (the way in is flown unformed, the followers chasing behind), and so
    does a metre of way in between ``chase_m`` = (near, catch): the followers either climb
    beneath an orbit near their launch (way in <= near) or catch the leader up on the way
    (>= catch); in between they reach the orbit kilometres behind it and chase their slots round
    it. Returns
    (None, why) when no candidate exists.
    """
    wp = np.asarray(waypoints, float).reshape(-1, 3)
    bare = world.inflated(0.0)
    keep = max(shell_m, world.buffer + extent_m)
    need = radius_m + keep + orbit_margin_m
    lap = 2.0 * math.pi * radius_m
    ready = ready_m if callable(ready_m) else (lambda z: np.full(np.shape(z), float(ready_m)))
    first_leg = first_threat_leg(bare, wp, shell_m + extent_m)
    last = len(wp) - 2 if rejoin_anywhere else first_leg
    catch_m = chase_m[1] if chase_m is not None else 0.0

    def may_skip(j: np.ndarray | int, L_in: np.ndarray) -> np.ndarray:
        """Back on the path at leg/waypoint j past its first threat only after a way in the
        followers catch the leader up on (``chase_m``): a formation that forms up beneath an
        orbit by its launch comes back before the path's first threat, as the path would."""
        return (np.asarray(j) <= first_leg) | (L_in >= catch_m)
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    size = np.asarray(world.size, float)
    settle = 0.75 * radius_m if settle_m is None else float(settle_m)
    # the path sampled every 50 m: where a slot may be within a shell
    s_dense = np.arange(0.0, s_path[-1] + 50.0, 50.0)
    p_dense = np.column_stack([np.interp(s_dense, s_path, wp[:, k]) for k in range(3)]) if len(wp) > 1 else wp
    near = np.flatnonzero(bare.clearance(p_dense) <= shell_m + extent_m) if len(wp) > 1 else np.zeros(0, int)

    # the form-up serves the defended part: the leader back on the path before the last point
    # where a slot meets a shell (past it, an orbit -- the cheapest by the route's end, with a
    # long straight way in -- forms a formation that meets no threat formed)
    # (none: no restriction; the demo forms up only where a slot meets a shell, `meets_a_shell`)
    s_last_near = float(s_dense[near[-1]]) if len(near) else np.inf

    def _threat_after(s0: np.ndarray) -> np.ndarray:
        """Distance along the path of the first such point at or after ``s0`` (inf: none)."""
        if not len(near):
            return np.full(len(s0), np.inf)
        i = np.searchsorted(s_dense[near], s0)
        return np.where(i < len(near), s_dense[near][np.minimum(i, len(near) - 1)], np.inf)

    src = np.array([wp[0, 0], wp[0, 1], min(100.0, wp[0, 2])]) if launch is None else np.asarray(launch, float)

    def low_clear(c: np.ndarray) -> np.ndarray:
        """Clearance of orbit centres at the orbit's height and at the launch's: the followers
        climb to the orbit below it, chasing their slots around it (a radar's dome is wider
        further down)."""
        return np.minimum(bare.clearance(c), bare.clearance(np.column_stack([c[:, :2], np.full(len(c), src[2])])))

    def late_m(L_in: np.ndarray, r_m: np.ndarray) -> np.ndarray:
        """The way in's penalty: beyond the ready distance (or ``way_in_m``), and between
        ``chase_m``'s two lengths (too long for the followers to climb beneath the orbit, too
        short for them to catch up on the way)."""
        pen = np.maximum(0.0, L_in - np.minimum(r_m, way_in_m))
        if chase_m is not None:
            near, catch = chase_m
            pen = pen + np.clip(np.minimum(L_in - near, catch - L_in), 0.0, None)
        return LATE_ORBIT_WEIGHT * pen

    def in_box(c: np.ndarray) -> np.ndarray:
        return np.all((c[:, :2] >= radius_m) & (c[:, :2] <= size[:2] - radius_m), axis=1)

    if len(wp) < 2 or np.any(size[:2] < 2.0 * radius_m):
        return None, f"no orbit of radius {radius_m:.0f} m (+ {extent_m:.0f} m of slots) fits in the box"
    margin = radius_m + extent_m             # the grid's orbits keep their slots inside the box too
    xs = np.arange(margin, size[0] - margin + 1e-9, spacing_m)
    ys = np.arange(margin, size[1] - margin + 1e-9, spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    z0 = wp[0, 2]
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0)])
    grid = grid[low_clear(grid) >= need]
    in_w = bare.inflated(shell_m + WAY_IN_MARGIN_M)
    turn = radius_m if turn_radius_m is None else float(turn_radius_m)
    vias: list = []
    cache: dict = {}             # the grid's ways in do not depend on the way out

    def ways_in(centres: np.ndarray, rho: float, via: bool, key=None) -> tuple[np.ndarray, np.ndarray, list]:
        if key is not None and key in cache:
            return cache[key]
        if via and not vias:
            # the leader inside the box (its slots may be outside: the box bounds the plan, not the air)
            vias.append(_via_points(in_w, src, size, z0, spacing_m, turn, min_entry_m))
        ok, L, entries = _ways_in(in_w, src, centres, rho, min_entry_m, vias[0] if via else np.zeros((0, 3)), turn)
        for k in np.flatnonzero(ok):            # the way in at the orbit's own height
            entries[k] = np.column_stack([entries[k][:, :2], np.full(len(entries[k]), centres[k, 2])])
        if key is not None:
            cache[key] = ok, L, entries
        return ok, L, entries

    def entry_xy(entries: list, ok: np.ndarray) -> np.ndarray:
        return np.array([e[-1, :2] if o else [np.nan, np.nan] for e, o in zip(entries, ok)]).reshape(-1, 2)

    best = None                 # (cost, FormUp kwargs, label)
    # ---- tangent to the path: the way out is the planned path itself
    for via in ((False, True) if tangent else ()):
        for cw in (True, False):
            rho = -radius_m if cw else radius_m
            leg, p_t, c, s_t = _tangent_orbits(wp, last, rho, spacing_m / 2.0)
            fit = in_box(c) & (low_clear(c) >= need) if len(c) else np.zeros(0, bool)
            if not fit.any():
                continue
            leg, p_t, c, s_t = leg[fit], p_t[fit], c[fit], s_t[fit]
            fit = (_threat_after(s_t) - s_t >= settle) & (s_t < s_last_near)
            if not fit.any():
                continue
            leg, p_t, c, s_t = leg[fit], p_t[fit], c[fit], s_t[fit]
            ok, L_in, entries = ways_in(c, rho, via)
            ok = ok & may_skip(leg, L_in)
            if not ok.any():
                continue
            pre = L_in + _arc_m(c[:, :2], rho, entry_xy(entries, ok), p_t[:, :2])
            r_m = ready(c[:, 2])
            cost = pre + lap * _wait_laps(pre, r_m, lap) - s_t
            score = np.where(ok, cost + late_m(L_in, r_m), np.inf)
            k = int(np.argmin(score))
            if best is None or score[k] < best[0]:
                best = (float(score[k]), float(cost[k]), dict(centre=c[k].copy(), rejoin=int(leg[k]) + 1, exit_point=p_t[k].copy(),
                                             clockwise=cw, entry=entries[k], exit_route=np.zeros((0, 3))),
                        "left along the path")
        if best is not None:
            break
    # ---- on the grid, a way out onto the path
    routes: dict = {}

    def grid_routes(via: bool) -> list:
        """The grid's candidates with a way in (``via`` or not), cheapest first, each with its
        way out: (score, cost, cw, grid index, j, entry, exit route points)."""
        if via in routes:
            return routes[via]
        cands = []
        n = len(grid)
        for cw in (True, False):
            rho1 = -radius_m if cw else radius_m
            ok_in, L_in, entries = ways_in(grid, rho1, via, key=(cw, via))
            if not ok_in.any():
                continue
            e_xy = entry_xy(entries, ok_in)
            with np.errstate(invalid="ignore"):
                r_m = ready(grid[:, 2])
                late = late_m(L_in, r_m)
            for j in range(0, last + 1):
                u = wp[j + 1, :2] - wp[j, :2]
                if np.linalg.norm(u) < 1e-6:
                    continue
                u = u / np.linalg.norm(u)
                for rho2 in (radius_m, -radius_m):
                    c2 = wp[j, :2] + rho2 * _perp(u)      # wp_j = c2 - rho2 perp(u)
                    t_o, p_ex, p_arc, L_o = circle_tangent(grid[:, :2], rho1, np.broadcast_to(c2, (n, 2)), rho2)
                    L_o = np.where(np.isfinite(L_o), L_o, -1.0)
                    # arc from p_arc to wp_j, swept in rho2's direction
                    s2 = 1.0 if rho2 > 0 else -1.0
                    a0 = np.arctan2(p_arc[:, 1] - c2[1], p_arc[:, 0] - c2[0])
                    bj = math.atan2(wp[j, 1] - c2[1], wp[j, 0] - c2[0])
                    sweep = (s2 * (bj - a0)) % (2.0 * math.pi)
                    horiz = L_o + radius_m * sweep
                    ok = ok_in & np.isfinite(L_o) & (L_o > 0.75 * radius_m)   # a straight to settle on
                    ok &= may_skip(j, L_in) & (s_path[j] < s_last_near)
                    # as for a tangent orbit, the slots should settle before the path's next
                    # threat: a metre short of that straight weighs as a metre of detour (a
                    # penalty, not a bound: a path whose start is defended has no such waypoint,
                    # and a form-up there still beats none)
                    short = max(0.0, settle - (_threat_after(s_path[j:j + 1])[0] - s_path[j]))
                    ok &= np.abs(wp[j, 2] - z0) <= max_gradient * horiz + 1.0
                    if not ok.any():
                        continue
                    with np.errstate(invalid="ignore"):
                        pre = L_in + _arc_m(grid[:, :2], rho1, e_xy, p_ex)
                        cost = pre + lap * _wait_laps(pre, r_m, lap) + horiz - s_path[j]
                    score = np.where(ok, cost + late + short, np.inf)
                    for k in np.argsort(score)[:GRID_TRIES]:
                        if not np.isfinite(score[k]):
                            break
                        arc = arc_points(c2, rho2, p_arc[k], wp[j, :2])
                        route_xy = np.vstack([p_arc[k][None], arc[:-1]]) if len(arc) > 1 else p_arc[k][None]
                        # altitude: linear in horizontal distance from the exit to wp_j
                        pts_xy = np.vstack([p_ex[k][None], route_xy, wp[j, :2][None]])
                        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts_xy, axis=0), axis=1))])
                        zz = z0 + (wp[j, 2] - z0) * dist / max(dist[-1], 1e-9)
                        cands.append((float(score[k]), float(cost[k]), cw, int(k), j, entries[k],
                                      np.column_stack([pts_xy, zz])))
        routes[via] = sorted(cands, key=lambda c: c[0])
        return routes[via]

    def first_clear(cands: list, out_w: World):
        """The first of ``cands`` whose way out is clear in ``out_w`` (checked in batches: the
        clearance checks are what costs time)."""
        for i0 in range(0, len(cands), 64):
            batch = cands[i0:i0 + 64]
            a = np.vstack([c[6][:-1] for c in batch])
            b = np.vstack([c[6][1:] for c in batch])
            ok = out_w.segment_clear(a, b)
            ends = np.cumsum([len(c[6]) - 1 for c in batch])
            for c, seg_ok in zip(batch, np.split(ok, ends[:-1])):
                if seg_ok.all():
                    return c
        return None

    dubins = None
    # the way out keeps what the planned path keeps (the leader outside every shell, the slots
    # outside the buffer), else the slots outside the buffer only; the cheapest such wins
    for label, out_keep in (("the leader outside every influence shell", keep),
                            ("the slots outside the planning buffer", world.buffer + extent_m)):
        if not len(grid):
            break
        out_w = bare.inflated(out_keep)
        # a straight way in first; a turning point only where none gives a route with this label
        for via in (False, True):
            c = first_clear(grid_routes(via), out_w)
            if c is not None:
                score, cost, cw, k, j, entry, pts = c
                if bare.inflated(shell_m + extent_m).segment_clear(pts[:-1], pts[1:]).all():
                    label = "outside every influence shell, slots too"
                dubins = (score, cost, dict(centre=grid[k].copy(), rejoin=j, exit_point=pts[0].copy(),
                                            clockwise=cw, entry=entry, exit_route=pts[1:-1].copy()),
                          f"ways in and out {label}")
                break
        if dubins is not None:
            break
    if dubins is not None and (best is None or dubins[0] < best[0]):
        best = dubins
    if best is None:
        if not len(grid) and not tangent:
            return None, (f"no orbit of radius {radius_m:.0f} m with its slots stays {keep:.0f} m "
                          f"from every threat surface")
        return None, "no way to a form-up orbit and back onto the path keeps clear of the threats"
    _, detour, kw, label = best
    c, e = kw["centre"], kw["entry"]
    note = (f"form-up orbit r={radius_m:.0f} m {'clockwise' if kw['clockwise'] else 'counter-clockwise'} at "
            f"({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}) m, "
            + ("tangent to the path, " if label == "left along the path" else "")
            + f"{label}, "
            + (f"way in turning on a {turn:.0f} m arc from ({e[0][0]:.0f}, {e[0][1]:.0f}) m, " if len(e) > 1 else "")
            + f"back on the path before waypoint {kw['rejoin']}, detour {detour:.0f} m (waits included)")
    return FormUp(kw["centre"], float(radius_m), kw["rejoin"], note, kw["exit_point"], kw["clockwise"],
                  kw["entry"], kw["exit_route"], detour), ""


# ---------------------------------------------------------------------------- leader
def leader_trajectory(points: np.ndarray, speed_mps: float, dt_s: float) -> LeaderTrajectory:
    """Sample a polyline at constant speed every ``dt_s``; attitude from the local tangent."""
    pts = np.asarray(points, float).reshape(-1, 3)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
    pts = pts[keep]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = s[-1]
    n = int(math.floor(length / (speed_mps * dt_s))) + 1
    t = np.arange(n) * dt_s
    st = np.minimum(t * speed_mps, length)

    def at(q: np.ndarray) -> np.ndarray:
        return np.column_stack([np.interp(q, s, pts[:, i]) for i in range(3)])

    p = at(st)
    # Central differences over one tick: the tangent of the curve, at the leader's speed.
    h = 0.5 * speed_mps * dt_s
    v = (at(np.clip(st + h, 0, length)) - at(np.clip(st - h, 0, length)))
    nv = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(nv > 1e-9, v / np.maximum(nv, 1e-9), 0.0) * speed_mps
    az, pitch = heading_and_pitch(v)
    return LeaderTrajectory(t, p, v, az, pitch)


# ---------------------------------------------------------------------------- flight
def _aircraft(limits):
    from sitl_sim.model import AircraftParams
    return AircraftParams.from_mapping(limits.as_dict())


def _commands(p, v, leader: "LeaderTrajectory", k: int, offsets: np.ndarray, world0: World,
              limits: list, params: ApfParams, turn_rate: float = 0.0, slot_v: np.ndarray | None = None):
    """One APF tick for every follower, each with its own limits: one call while they share an
    airframe; else one per follower with the others as neighbours (the same neighbour set).
    ``slot_v`` ``(F, 3)``: the previewed slot velocities (``_previewed``), or None."""
    if all(lim == limits[0] for lim in limits):
        return follower_command(p, v, leader.p[k], leader.v[k], leader.azimuth[k], leader.pitch[k],
                                offsets, world0, limits[0], params, lead_turn_rate=turn_rate,
                                slot_velocity=slot_v)
    cmds = []
    for i in range(len(p)):
        rest = np.arange(len(p)) != i
        cmds.append(follower_command(p[i:i + 1], v[i:i + 1], leader.p[k], leader.v[k],
                                     leader.azimuth[k], leader.pitch[k], offsets[i:i + 1], world0,
                                     limits[i], params, p[rest], v[rest], lead_turn_rate=turn_rate,
                                     slot_velocity=None if slot_v is None else slot_v[i:i + 1]))
    return _stack(cmds)


def _previewed(leader: "LeaderTrajectory", k: int, offsets: np.ndarray, params: ApfParams,
               steady: float) -> np.ndarray | None:
    """The slot feed-forward ``(F, 3)`` a follower that knows the leader's plan uses at tick
    ``k`` (``apf.previewed_feedforward`` from ``slot_preview_past_s`` back to ``slot_preview_s`` ahead, as the follow process
    computes it; the offline leader flies its plan exactly, so the sample ahead is the plan's);
    None with the preview off."""
    if params.slot_preview_s <= 0.0 or not params.slot_feedforward or len(leader.t) < 2:
        return None
    dt = float(leader.t[1] - leader.t[0])
    n = max(1, int(round(params.slot_preview_s / dt)))
    a, b = min(k + n, len(leader.t) - 1), max(k - int(round(params.slot_preview_past_s / dt)), 0)
    if a == b:
        return None
    span = float(leader.t[a] - leader.t[b])
    prev = previewed_slot_velocities(leader.p[b], leader.azimuth[b], leader.p[a], leader.azimuth[a],
                                     span, offsets, leader.v[k], params.rotation)
    if steady != 0.0:
        ideal = ideal_positions(leader.p[k], leader.azimuth[k], leader.pitch[k], offsets, params.rotation)
        base = slot_velocities(leader.v[k], ideal, leader.p[k], steady)
    else:
        base = np.repeat(leader.v[k][None, :], len(offsets), axis=0)
    rate = float((leader.azimuth[a] - leader.azimuth[b] + math.pi) % (2.0 * math.pi) - math.pi) / span
    return previewed_feedforward(prev, base, float(leader.azimuth[k]), rate, params.slot_course_lead_s)


def _stack(cmds: list):
    """Per-follower ``ApfCommand`` results as one (rows in follower order)."""
    from .apf import ApfCommand, ApfForces
    f0 = cmds[0].forces
    forces = ApfForces(**{name: np.concatenate([getattr(c.forces, name) for c in cmds])
                          for name in f0.__dataclass_fields__})
    return ApfCommand(*(np.concatenate([getattr(c, name) for c in cmds])
                        for name in ("velocity", "desired")), forces,
                      *(np.concatenate([getattr(c, name) for c in cmds])
                        for name in ("separation_override", "escape_override", "min_barrier_slack")))


def _reversals(rate: np.ndarray, thresh: float) -> int:
    """Switches between turns above ``thresh`` in opposite directions (samples between ignored)."""
    s = np.sign(rate) * (np.abs(rate) >= thresh)
    s = s[s != 0]
    return int(np.count_nonzero(s[1:] != s[:-1])) if len(s) > 1 else 0


def fly_formation(sc: Scenario, leader: LeaderTrajectory, offsets: np.ndarray,
                  params: ApfParams = ApfParams(), config: StudyConfig = StudyConfig(),
                  record: bool = False, start_p: np.ndarray | None = None
                  ) -> tuple[dict, dict, dict | None]:
    """Fly the followers with the APF on and as rigid copies; return (off, on, series) metrics.

    The APF followers start in their slots (or at ``start_p`` (F, 3)) at the leader's velocity.
    """
    from sitl_sim.guidance import velocity_command
    from sitl_sim.model import AircraftState, step

    world0 = sc.world.inflated(0.0)
    offsets = np.asarray(offsets, float).reshape(-1, 3)
    nf = len(offsets)
    each = [sc.aircraft_of(i) for i in range(nf)]           # every follower its own airframe
    aps = [_aircraft(lim) for lim in each]
    limits = sc.aircraft
    dt = 1.0 / config.control_hz
    n_sub = max(1, int(round(dt / config.model_dt_s)))
    h = dt / n_sub

    p0 = (ideal_positions(leader.p[0], leader.azimuth[0], leader.pitch[0], offsets, params.rotation)
          if start_p is None else np.asarray(start_p, float).reshape(nf, 3))
    states = []
    for i in range(nf):
        n, e, d = enu_to_ned(p0[i])
        vn, ve, vd = enu_to_ned(leader.v[0])
        states.append(AircraftState(n=n, e=e, d=d, airspeed=float(np.linalg.norm(leader.v[0])),
                                    heading=math.atan2(ve, vn), climb=-vd))
    T = len(leader.t)
    # the leader's azimuth rate (what a follower reads from ATTITUDE): the slots' feed-forward
    turn_rates = np.gradient(np.unwrap(leader.azimuth), leader.t) if T > 1 else np.zeros(T)
    ff = 0.0
    for k in range(T):                      # the steady part, as the follow process reads it
        ff = smooth_turn_rate(ff, float(turn_rates[k]), dt, params.slot_feedforward_tau_s)
        turn_rates[k] = steady_turn_rate(float(turn_rates[k]), ff)
    pos = np.zeros((T, nf, 3))
    ideal = np.zeros((T, nf, 3))
    near_on = np.zeros((T, nf))
    shell_on = np.zeros((T, nf), bool)
    rate = np.zeros((T, nf))
    override = np.zeros((T, nf), bool)
    comps = np.zeros((T, nf, 4)) if record else None
    vcmd = np.zeros((T, nf, 3)) if record else None
    for k in range(T):
        p = ned_to_enu(np.array([s.position_ned for s in states]))
        v = ned_to_enu(np.array([s.velocity_ned for s in states]))
        cmd = _commands(p, v, leader, k, offsets, world0, each, params, float(turn_rates[k]),
                        _previewed(leader, k, offsets, params, float(turn_rates[k])))
        f = cmd.forces
        pos[k], ideal[k] = p, f.ideal
        near_on[k], shell_on[k] = f.nearest_threat_m, f.shell_active
        rate[k] = [s.turn_rate for s in states]
        override[k] = cmd.separation_override
        if record:
            comps[k] = np.stack([np.linalg.norm(x, axis=1) for x in
                                 (f.formation, f.leader, f.neighbours, f.threat)], axis=1)
            vcmd[k] = cmd.velocity
        v_ned = enu_to_ned(cmd.velocity)
        for i in range(nf):
            s = states[i]
            for _ in range(n_sub):
                s = step(s, aps[i], velocity_command(s, aps[i], v_ned[i]), h)
            states[i] = s

    minutes = max(leader.t[-1], dt) / 60.0
    omega_max = 9.80665 * math.tan(math.radians(limits.max_bank_deg)) / limits.cruise_mps
    d_off = world0.threat_distances(ideal.reshape(-1, 3)).reshape(T, nf, -1)
    near_off = d_off.min(axis=2) if d_off.shape[2] else np.full((T, nf), np.inf)
    shell_off = near_off <= params.delta_r_m
    def metrics(track: np.ndarray, near: np.ndarray, shell: np.ndarray, rates: np.ndarray | None) -> dict:
        allp = np.concatenate([leader.p[:, None, :], track], axis=1)           # (T, 1+F, 3)
        dd = np.linalg.norm(allp[:, :, None, :] - allp[:, None, :, :], axis=-1)
        iu = np.triu_indices(1 + nf, 1)
        err = np.linalg.norm(track - ideal, axis=2)
        return {
            "min_threat_distance_m": float(near.min()),
            "formation_rms_m": float(np.sqrt(np.mean(err ** 2))),
            "max_formation_error_m": float(err.max()),
            "min_separation_m": float(dd[:, iu[0], iu[1]].min()),
            "shell_toggles_per_min": float(np.count_nonzero(shell[1:] != shell[:-1]) / nf / minutes),
            # a rigid copy is not flown: it has no turn rate of its own
            "turn_reversals_per_min": None if rates is None else float(sum(
                _reversals(rates[:, i], config.reversal_frac * omega_max) for i in range(nf)) / nf / minutes),
            "threat_entries": int(np.count_nonzero((near[1:] < 0) & (near[:-1] >= 0))
                                  + np.count_nonzero(near[0] < 0)),
            "time_in_shell_frac": float(shell.mean()),
        }

    on = metrics(pos, near_on, shell_on, rate)
    on["separation_override_frac"] = float(override.mean())
    off = metrics(ideal, near_off, shell_off, None)
    series = None
    if record:
        series = {"t": leader.t, "leader": leader.p, "on": pos, "off": ideal, "near_on": near_on,
                  "near_off": near_off, "shell_on": shell_on, "forces": comps, "v_cmd": vcmd,
                  "slot_error": np.linalg.norm(pos - ideal, axis=2)}
    return off, on, series


# ---------------------------------------------------------------------------- leader paths
def plan_leader(sc: Scenario, planner: str, seed: int) -> LeaderPath:
    """One planner run with its default options (climb-limited, not formation-aware)."""
    from .planning import plan_path

    plan = plan_path(sc, planner, seed=seed)
    pts = np.asarray(plan.smooth, float)
    m = plan.metrics
    length = m.get("length_m")
    if length is None:
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    first = m.get("first_iterations")
    return LeaderPath(pts, float(length), None if first is None else float(first), planner, seed)


def planning_scenario(sc: Scenario, n_followers: int, slots: np.ndarray | None = None,
                      grow_by_slots: bool = False) -> Scenario:
    """The scenario a formation-aware leader path is planned in (the demo's and the study's
    ``--formation-aware``): the formation's envelope (``scenario.formation_envelope``: speed,
    turn radius that every slot ``slots`` can follow, climb); the buffer then grows by the
    scenario's own offsets (``Scenario.formation_extent``), or with ``grow_by_slots`` by every
    flown slot -- the demo's and the study's choice (``run_one``): a slot the buffer does not
    cover comes within the safety filter's keep distance of a threat and leaves its slot there.
    With the paper's planner the larger buffer left corners its smoother could not fillet
    (docs/formation.md); the hybrid planner (the default of a formation-aware study) fillets
    them."""
    from .scenario import formation_envelope

    if n_followers < 1:
        return sc
    slots = formation_slots(sc.offsets, n_followers) if slots is None else np.asarray(slots, float)
    env = formation_envelope(sc, n_followers, slots)
    # the planners grow the buffer by Scenario.formation_extent, the largest of these offsets
    return replace(sc, aircraft=env, offsets=slots) if grow_by_slots else replace(sc, aircraft=env)


def run_one(scenario: Scenario | str, planner: str, seed: int, params: ApfParams = ApfParams(),
            config: StudyConfig = StudyConfig(), record: bool = False,
            leader_source: Callable[[Scenario, str, int], LeaderPath] | None = None) -> RunResult:
    """Plan one leader path and fly the formation along it (the unit of work of the pool)."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    n = config.followers or max(len(sc.offsets), 1)
    offsets = formation_slots(sc.offsets, n, config.min_slot_spacing_m)
    # as the demo plans: every flown slot inside the grown buffer (docs/formation.md)
    psc = planning_scenario(sc, n, offsets, grow_by_slots=True) if config.formation_aware else sc
    lp = (leader_source or plan_leader)(psc, planner, seed)
    traj = leader_trajectory(lp.points, sc.formation_speed(n).speed_mps, 1.0 / config.control_hz)
    off, on, series = fly_formation(sc, traj, offsets, params, config, record)
    if series is not None:
        series["offsets"] = offsets
    return RunResult(sc.name, planner, seed, lp.length_m, lp.first_iterations, float(traj.t[-1]),
                     off, on, series)


# ---------------------------------------------------------------------------- study
def summarise(runs: Sequence[RunResult]) -> dict:
    """Aggregate runs of one (scenario, planner): the JSON record (contract keys first)."""
    def agg(mode: str) -> dict:
        rs = [getattr(r, mode) for r in runs]
        mins = np.array([r["min_threat_distance_m"] for r in rs])
        return {
            "min_threat_distance_m": float(mins.min()),
            "std_nearest_threat_m": float(mins.std()),
            "formation_rms_m": float(np.sqrt(np.mean([r["formation_rms_m"] ** 2 for r in rs]))),
            "min_separation_m": float(min(r["min_separation_m"] for r in rs)),
            "shell_toggles_per_min": float(np.mean([r["shell_toggles_per_min"] for r in rs])),
            "mean_min_threat_distance_m": float(mins.mean()),
            "max_shell_toggles_per_min": float(max(r["shell_toggles_per_min"] for r in rs)),
            "turn_reversals_per_min": (None if rs[0]["turn_reversals_per_min"] is None else
                                       float(np.mean([r["turn_reversals_per_min"] for r in rs]))),
            "max_formation_error_m": float(max(r["max_formation_error_m"] for r in rs)),
            "threat_entries": int(sum(r["threat_entries"] for r in rs)),
            "runs_below_200m": int(np.count_nonzero(mins < 200.0)),
        }
    first = [r.first_iterations for r in runs if r.first_iterations is not None]
    return {
        "scenario": runs[0].scenario, "planner": runs[0].planner,
        "followers": None, "runs": len(runs),
        "apf_off": agg("off"), "apf_on": agg("on"),
        "mean_path_length_m": float(np.mean([r.path_length_m for r in runs])),
        "mean_first_iterations": float(np.mean(first)) if first else None,
        "seeds": [r.seed for r in runs],
    }


def _job(args: tuple) -> RunResult | tuple[str, str, int, str]:
    """One pool task; a leader path that cannot be planned is reported, not raised."""
    try:
        return run_one(*args)
    except PlanningError as e:
        sc = args[0]
        return (sc.name if isinstance(sc, Scenario) else str(sc), args[1], args[2], str(e))


def run_study(scenarios: Sequence[str | Scenario], planners: Sequence[str] = ("improved",),
              runs: int = 20, params: ApfParams = ApfParams(), config: StudyConfig = StudyConfig(),
              seed0: int = 0, executor: Executor | None = None, record_first: bool = True,
              progress: Callable[[str], None] | None = None,
              leader_source: Callable[[Scenario, str, int], LeaderPath] | None = None,
              ) -> tuple[list[dict], dict[tuple[str, str], RunResult]]:
    """Run every (scenario, planner, seed) in ``executor`` (default: a process pool over the cores).

    Returns the per-(scenario, planner) records and, per (scenario, planner), the first seed's
    run with its time series (for the figures).
    """
    scs = [load_scenario(s) if isinstance(s, str) else s for s in scenarios]
    jobs = [(sc, pl, seed0 + i, params, config, record_first and i == 0, leader_source)
            for sc in scs for pl in planners for i in range(runs)]
    own = executor is None
    ex = executor or ProcessPoolExecutor(max_workers=max(1, min(len(jobs), os.cpu_count() or 1)))
    results: dict[tuple[str, str], list[RunResult]] = {}
    failed: dict[tuple[str, str], int] = {}
    try:
        futs = {ex.submit(_job, j): j for j in jobs}
        for done, fut in enumerate(as_completed(futs), 1):
            r = fut.result()
            if isinstance(r, tuple):
                failed[(r[0], r[1])] = failed.get((r[0], r[1]), 0) + 1
                msg = f"formation: {done}/{len(jobs)} runs  ({r[0]} {r[1]} seed {r[2]}: no path: {r[3]})"
            else:
                results.setdefault((r.scenario, r.planner), []).append(r)
                msg = (f"formation: {done}/{len(jobs)} runs  ({r.scenario} {r.planner} seed {r.seed}: "
                       f"APF on min {r.on['min_threat_distance_m']:.0f} m, off "
                       f"{r.off['min_threat_distance_m']:.0f} m)")
            if progress:
                progress(msg)
    finally:
        if own:
            ex.shutdown(cancel_futures=True)
    records, firsts = [], {}
    for sc in scs:
        for pl in planners:
            rs = sorted(results.get((sc.name, pl), []), key=lambda r: r.seed)
            if not rs:
                raise PlanningError(f"{sc.name}: no leader path planned by {pl} in {runs} run(s)")
            rec = summarise(rs)
            rec["followers"] = config.followers or max(len(sc.offsets), 1)
            rec["failed_runs"] = failed.get((sc.name, pl), 0)
            records.append(rec)
            firsts[(sc.name, pl)] = next((r for r in rs if r.series is not None), rs[0])
    return records, firsts


# ---------------------------------------------------------------------------- tables
def table3(records: Sequence[dict]) -> str:
    """The paper's Table 3 shape, one row per record, plus the APF-on chattering (shell toggles
    and turn reversals per minute), formation RMS and minimum separation. Improvement is the
    paper's (on - off) / off, or the difference in metres when the copy comes within 10 m of a
    threat (a ratio to a near-zero distance says nothing)."""
    ws = max([14] + [len(r["scenario"]) + 2 for r in records])
    head = (f"{'Scenario':<{ws}}{'Planner':<10}{'Min dist APF off':>17}{'Min dist APF on':>16}"
            f"{'Improvement':>13}{'Std off':>9}{'Std on':>8}{'Toggles/min':>12}{'Rev/min':>8}"
            f"{'RMS on':>8}{'Min sep on':>11}")
    lines = [head, "-" * len(head)]
    for r in records:
        off, on = r["apf_off"], r["apf_on"]
        a, b = off["min_threat_distance_m"], on["min_threat_distance_m"]
        # the paper's (on - off) / off; meaningless once the copy touches or enters a threat
        imp = f"{(b - a) / a * 100:.1f} %" if a >= 10.0 else f"{b - a:+.0f} m"
        lines.append(f"{r['scenario']:<{ws}}{r['planner']:<10}{a:>15.0f} m{b:>14.0f} m{imp:>13}"
                     f"{off['std_nearest_threat_m']:>7.1f} m{on['std_nearest_threat_m']:>6.1f} m"
                     f"{on['shell_toggles_per_min']:>12.1f}{on['turn_reversals_per_min']:>8.1f}"
                     f"{on['formation_rms_m']:>6.0f} m"
                     f"{on['min_separation_m']:>9.0f} m")
    return "\n".join(lines)


def table4(records: Sequence[dict], planners: Sequence[str]) -> str:
    """The paper's Table 4 shape: per planner, over the scenarios given."""
    cols = [p for p in planners if any(r["planner"] == p for r in records)]
    rows = {p: [r for r in records if r["planner"] == p] for p in cols}

    def fmt(vals: list[float | None], spec: str) -> list[str]:
        return [format(v, spec) if v is not None else "n/a" for v in vals]

    def mean_of(key: str, sub: str | None = None) -> list[float | None]:
        out = []
        for p in cols:
            vs = [(r[sub][key] if sub else r[key]) for r in rows[p]]
            vs = [v for v in vs if v is not None]
            out.append(float(np.mean(vs)) if vs else None)
        return out

    def min_of(key: str) -> list[float]:
        return [min(r["apf_on"][key] for r in rows[p]) for p in cols]

    # std over every run of the planner, pooled across scenarios
    stds = []
    for p in cols:
        stds.append(float(np.sqrt(np.mean([r["apf_on"]["std_nearest_threat_m"] ** 2 for r in rows[p]]))))
    body = [
        ("Avg. Path Length (m)", fmt(mean_of("mean_path_length_m"), ".0f")),
        ("Avg. Iterations to Goal", fmt(mean_of("mean_first_iterations"), ".0f")),
        ("Min. Threat Distance (m)", fmt(min_of("min_threat_distance_m"), ".0f")),
        ("Threat Distance Std. Dev. (m)", fmt(stds, ".2f")),
    ]
    w = 32
    lines = [f"{'Performance Metric':<{w}}" + "".join(f"{p + ' + APF':>18}" for p in cols)]
    lines.append("-" * len(lines[0]))
    lines += [f"{name:<{w}}" + "".join(f"{v:>18}" for v in vals) for name, vals in body]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- random layouts
def random_layout(base: Scenario, seed: int, n_threats: int | None = None) -> Scenario:
    """A random threat layout in ``base``'s box, mission and aircraft (for judging settings).

    4-8 threats (radars and AAA, radii 800-2000 m; they may overlap into clusters), about half
    of them near the straight start-goal line so that it is blocked, the rest anywhere in the
    box; any threat within 1.5 km (plus the planning buffer) of the start or the goal is
    rejected, so the mission stays valid.
    """
    rng = np.random.default_rng(seed)
    w = base.world
    n = n_threats or int(rng.integers(4, 9))
    threats: list = []
    tries = 0
    while len(threats) < n and tries < 10000:
        tries += 1
        r = float(rng.uniform(800, 2000))
        if rng.uniform() < 0.5:
            c = base.start + rng.uniform(0.15, 0.85) * (base.goal - base.start)
            c = c[:2] + rng.normal(0, 1200, 2)
        else:
            c = rng.uniform([0, 0], w.size[:2])
        kind = "radar" if rng.uniform() < 0.55 else "aaa"
        t = (Radar(f"R{len(threats) + 1}", (float(c[0]), float(c[1]), 0.0), r) if kind == "radar"
             else AAA(f"A{len(threats) + 1}", (float(c[0]), float(c[1]), 0.0), r,
                      float(rng.uniform(3000, 4500))))
        tw = World(w.size, (t,), w.home, 0.0)
        if tw.clearance(np.vstack([base.start, base.goal])).min() < w.buffer + 1500.0:
            continue
        if threats:
            others = World(w.size, tuple(threats), w.home, 0.0)
            # clusters yes, but no threat centred deep (> r/4) inside another
            if others.clearance(np.array([[c[0], c[1], 0.0]]))[0] < -0.25 * r:
                continue
        threats.append(t)
    world = replace(w, threats=tuple(threats))
    return replace(base, name=f"{base.name}-random{seed}", world=world,
                   description=f"random layout {seed} ({len(threats)} threats)")

