"""Replanning in flight: a new path from the aircraft's current state around every known threat.

Pure (arrays and a ``Scenario`` in, a ``Replan`` out); the leader process (``lead``) feeds it
telemetry and uploads what it returns. The new path must be flyable from where the aircraft is
when the new mission takes over, so it does not start at the aircraft's position:

1. ``lead_time_s`` ahead along the current velocity (how far the aircraft flies while we plan
   and upload; 0 when the clock waits for us, as in lock-step);
2. a *lead-in* point straight ahead along the current heading, one turn radius on (shortened
   down to a quarter when that leg is not clear): the aircraft reaches the new path without a
   turn it cannot fly, and the planner's first corner is where the turn begins;
3. the planner from the lead-in point to the goal, with the threats known now.

The planner gets the scenario's planning buffer (widened by the formation's extent when
``formation_aware``). A pop-up threat announced late can leave the aircraft inside that margin:
then the buffer is relaxed step by step (formation margin off, half the buffer, none), and the
``Replan`` says which margin it kept. With no path even then -- the goal inside a threat, a wall
across the box -- it returns a *safe hold*: a loiter centre clear of every known threat by the
buffer plus the loiter radius, the nearest such point behind or beside the aircraft.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import PlanningError
from ..world import Threat, World

__all__ = ["Replan", "replan_from_state", "safe_hold_center", "known_scenario", "track_entry_m",
           "interim_target"]

_LEAD_IN_FRACTIONS = (1.0, 0.5, 0.25)


@dataclass
class Replan:
    """The outcome of one replan: a path (``waypoints``) or a hold (``hold_center``)."""

    ok: bool
    start: np.ndarray                     # where the new path begins (the predicted position)
    waypoints: np.ndarray | None = None   # (W, 3) ENU, lead-in point first, goal last
    hold_center: np.ndarray | None = None
    buffer_m: float | None = None         # the margin the path keeps (None: a hold)
    formation_aware: bool = False
    plan_ms: float = 0.0                  # wall time of the planning (every attempt)
    plan_cpu_ms: float = 0.0              # its CPU time (the figure a loaded machine does not inflate)
    reason: str = ""
    metrics: dict = field(default_factory=dict)


def known_scenario(sc, threats: tuple[Threat, ...]):
    """``sc`` with exactly ``threats`` (what is known now) and no pop-ups left to appear."""
    return replace(sc, world=replace(sc.world, threats=tuple(threats)), popups=())


def _unit_heading(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = float(np.hypot(h[0], h[1]))
    if n < 1.0:                   # (nearly) standing: head for the goal
        h = np.array([fallback[0], fallback[1], 0.0])
        n = float(np.hypot(h[0], h[1])) or 1.0
    return h / n


def _lead_in(world: World, p0: np.ndarray, heading: np.ndarray, length: float) -> np.ndarray | None:
    """The longest clear straight lead-in from ``p0`` along ``heading`` (None: none is clear)."""
    for f in _LEAD_IN_FRACTIONS:
        q = p0 + heading * (f * length)
        q[2] = p0[2]
        if world.in_box(q)[0] and world.segment_clear_one(*map(float, p0), *map(float, q)):
            return q
    return None


def safe_hold_center(world: World, p: np.ndarray, heading: np.ndarray, radius_m: float,
                     step_m: float = 250.0, rings: int = 40) -> np.ndarray | None:
    """A loiter centre clear of every threat of ``world`` (buffer included) by ``radius_m``,
    in the box, nearest ``p`` with a preference for behind the aircraft (where it came from,
    which it has just flown through); None when the whole searched area is covered."""
    p = np.asarray(p, float)
    margin = world.inflated(world.buffer + radius_m)
    size = np.asarray(world.size, float)
    back = -heading[:2] / max(float(np.hypot(*heading[:2])), 1e-9)
    for k in range(0, rings + 1):
        r = k * step_m
        n = 1 if k == 0 else max(8, int(2 * math.pi * r / step_m))
        ang0 = math.atan2(back[1], back[0])
        # behind first, then alternately either side of it
        order = sorted(range(n), key=lambda i: min(i, n - i))
        cand = np.array([[p[0] + r * math.cos(ang0 + 2 * math.pi * i / n),
                          p[1] + r * math.sin(ang0 + 2 * math.pi * i / n), p[2]] for i in order])
        inside = np.all((cand[:, :2] >= radius_m) & (cand[:, :2] <= size[:2] - radius_m), axis=1)
        cand = cand[inside]
        if not len(cand):
            continue
        clear = margin.clearance(cand) > 0.0 if margin.threats else np.ones(len(cand), bool)
        if clear.any():
            return cand[int(np.argmax(clear))]
    return None


def replan_from_state(sc, threats: tuple[Threat, ...], position: np.ndarray, velocity: np.ndarray, *,
                      planner: str = "improved", seed: int = 0, iterations: int | None = 300,
                      budget_s: float | None = None, formation_aware: bool = True,
                      lead_time_s: float = 0.0) -> Replan:
    """Plan from the aircraft's state (ENU ``position``, ``velocity``) to ``sc.goal`` around
    ``threats`` (every threat known now); see the module doc. Never raises for lack of a path:
    ``Replan.ok`` False carries the hold centre and the reason."""
    from .planner import plan_path

    t0, c0 = time.perf_counter(), time.process_time()
    a = sc.aircraft
    p = np.asarray(position, float).reshape(3)
    v = np.asarray(velocity, float).reshape(3)
    p0 = p + v * float(lead_time_s)
    heading = _unit_heading(v, np.asarray(sc.goal, float) - p0)
    turn_r = 1.0 / a.kappa_max
    base = known_scenario(sc, threats)
    tries = []
    if formation_aware and sc.formation_extent > 0:
        tries.append((True, sc.planning_buffer))
    tries += [(False, sc.planning_buffer), (False, 0.5 * sc.planning_buffer), (False, 0.0)]
    seen = set()
    reasons = []
    for aware, buf in tries:
        if (aware, buf) in seen:
            continue
        seen.add((aware, buf))
        sub = replace(base, world=base.world.inflated(buf))
        margin = buf + (sc.formation_extent if aware else 0.0)
        check = sub.world.inflated(margin)
        if check.threats and check.clearance(p0[None])[0] <= 0.0:
            reasons.append(f"aircraft within {margin:g} m")
            continue
        q = _lead_in(check, p0, heading, turn_r)
        if q is None:
            reasons.append(f"no clear lead-in at {margin:g} m")
            continue
        if check.threats and check.clearance(np.asarray(sc.goal, float)[None])[0] <= 0.0:
            reasons.append(f"goal within {margin:g} m of a threat")
            continue
        try:
            plan = plan_path(replace(sub, start=q), planner, seed=seed, iterations=iterations,
                             budget_s=budget_s, formation_aware=aware)
        except PlanningError as e:
            reasons.append(f"planner at {margin:g} m: {e}")
            continue
        # the mission starts at the lead-in point (plan.waypoints[0]), straight ahead of p0
        return Replan(True, p0, waypoints=np.asarray(plan.waypoints, float), buffer_m=buf, formation_aware=aware,
                      plan_ms=(time.perf_counter() - t0) * 1000.0,
                      plan_cpu_ms=(time.process_time() - c0) * 1000.0,
                      reason="; ".join(reasons), metrics=dict(plan.metrics))
    world = base.world
    hold = safe_hold_center(world, p0, heading, math.ceil(1.2 * turn_r))
    why = "; ".join(reasons) or "no path"
    return Replan(False, p0, hold_center=hold, plan_ms=(time.perf_counter() - t0) * 1000.0,
                  plan_cpu_ms=(time.process_time() - c0) * 1000.0,
                  reason=f"no safe path to the goal ({why})")


def track_entry_m(world: World, track: np.ndarray, length_m: float, step_m: float = 10.0) -> float | None:
    """How far along the polyline ``track`` ``(K, 3)`` (its first point: the aircraft now) it
    first enters a threat of ``world`` (buffered as ``world`` has it), looking ``length_m`` ahead;
    None when that stretch stays clear. Beyond the track's last point it goes straight on along
    the last leg (a track of one point: nowhere)."""
    track = np.atleast_2d(np.asarray(track, float))
    if length_m <= 0.0 or not world.threats or len(track) < 2:
        return None
    legs = np.diff(track, axis=0)
    lens = np.linalg.norm(legs, axis=1)
    keep = lens > 1e-6
    if not keep.any():
        return None
    legs, lens, starts = legs[keep], lens[keep], track[:-1][keep]
    total = float(lens.sum())
    if total < length_m:                      # straight on past the end
        lens = lens.copy()
        lens[-1] += length_m - total
    s = np.arange(0.0, length_m + step_m, step_m)
    s[-1] = min(s[-1], length_m)
    cum = np.concatenate(([0.0], np.cumsum(lens)))
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(lens) - 1)
    u = legs[k] / np.linalg.norm(legs[k], axis=1)[:, None]
    pts = starts[k] + u * (s - cum[k])[:, None]
    inside = world.clearance(pts) <= 0.0
    return float(s[int(np.argmax(inside))]) if inside.any() else None


def interim_target(world: World, position: np.ndarray, waypoints: np.ndarray, loiter_radius_m: float,
                   heading: np.ndarray | None = None) -> tuple[int | None, np.ndarray | None]:
    """Where to send the aircraft while its new mission is still being uploaded (a goto the
    autopilot loiters at if it gets there first): the new path's first corner after the lead-in
    (index 1) when the straight line there and a loiter circle around it are clear of every
    threat of ``world`` (buffered); else the lead-in point (index 0) on the same terms; else a
    hold centre clear of everything (index None, ``safe_hold_center``). (index, point); the point
    is None when there is none."""
    p = np.asarray(position, float)
    wps = np.asarray(waypoints, float)
    for i in (1, 0):
        if i >= len(wps):
            continue
        q = wps[i]
        ok_line = world.segment_clear_one(*map(float, p), *map(float, q)) if world.threats else True
        ok_circle = (not world.threats) or world.clearance(q[None])[0] > loiter_radius_m
        if ok_line and ok_circle:
            return i, q.copy()
    h = heading if heading is not None else (wps[0] - p if len(wps) else np.array([1.0, 0.0, 0.0]))
    hold = safe_hold_center(world, p, _unit_heading(np.asarray(h, float), np.array([1.0, 0.0, 0.0])),
                            loiter_radius_m)
    return None, hold
