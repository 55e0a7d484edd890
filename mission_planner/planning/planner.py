"""``plan_path``: scenario in, ``Plan`` out, for the three planners of the RRT family.

* ``rrt``      basic RRT: one step per iteration, 10 % goal bias, goal tried within a step,
               returns its first path (raw, as the paper's baseline).
* ``rrtstar``  the same plus choose-parent and rewiring in the RRT* radius (capped), the goal tried
               from every new node within that radius; runs the whole budget and returns its best
               raw path.
* ``improved`` RRT* + goal-bias policy + connect-style steps + a goal-visibility test from every
               new node, then the finishing stage (``_finish``): route candidates from the tree
               (greedy pruning + a coarse slide) and from a visibility graph of the threats'
               sections (``visgraph``), the finishing step that slides waypoints along the threat
               surfaces, and the smoothing: a filleted ground track with the altitude profile
               fitted by an LP above the threats' floor (``track``), the per-corner Bezier of the
               paper only where that fails. A curve that is not flyable is never returned: no
               flyable route within the budget is a ``PlanningError``.

Why a visibility graph: the tree's first paths go the wrong way round the threats (1.5-2x the
best length) and which side of each threat the path takes decides the length; the tree found the
best route in only some seeds at 1 s. The shortest ground track round the threats' sections is a
cheap, seed-independent candidate, and the slide then does the 3-D work.

Planning world: the scenario's buffer (plus the formation's extent when ``formation_aware``) plus
``PLAN_MARGIN_M``; the curve is then checked against buffer + ``CURVE_EPS_M`` so the chord-vs-curve
gap of its sampling is covered (see ``smooth``). The tree, the pruning and the finishing step use
``GRADIENT_SLACK`` times the climb/sink gradient, leaving room for the smoothing, which is checked
against the full limit: a Bezier's tangent at W_i points along W_{i+1} - W_{i-1}, which climbs
steeper than either edge when the path turns while climbing at the limit, and a fillet's ground
track is a little shorter than the corner it cuts.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from ..errors import PlanningError
from ..scenario import Scenario
from .plan import Plan
from .prune import densify, greedy_prune, path_length, slide_along_threats
from .sampling import make_goal_bias
from .smooth import SmoothResult, chords_ok, sample_waypoints, smooth_with_relief
from .track import smooth_decoupled
from .visgraph import best_track
from .tree import TreeConfig, TreeResult, grow_tree, make_edge_check

__all__ = ["PLANNERS", "DEFAULT_GOAL_BIAS", "DEFAULT_BUDGET_S", "plan_path", "tree_config",
           "PLAN_MARGIN_M", "CURVE_EPS_M", "GRADIENT_SLACK"]

PLANNERS = ("improved", "rrtstar", "rrt")
#: Chosen by measurement (``mission-planner bench --goal-bias ...``, see the planning README).
DEFAULT_GOAL_BIAS = "adaptive"
DEFAULT_BUDGET_S = 1.0
PLAN_MARGIN_M = 3.0
CURVE_EPS_M = 1.0
GRADIENT_SLACK = 0.9
#: Share of the climb/sink gradient the decoupled altitude profile may use (chords of the curve
#: are a little shorter than its arcs).
PROFILE_SLACK = 0.97
#: Extra clearance (beyond CURVE_EPS_M) the decoupled curve is built with, covered by its samples.
PROFILE_MARGIN_M = 0.5
#: Longest segment handed to the Bezier smoothing (longer ones are split evenly).
SMOOTH_SPACING_M = 300.0
#: Shares of a wall-time budget (cumulative, from the start) for the improved planner's stages:
#: the tree, the visibility-graph route, the coarse slide of the tree's routes, the fine slide.
#: The tree's first path comes in milliseconds; the route choice decides the length (issue 3).
TREE_SHARE = 0.1
VG_SHARE = 0.35
COARSE_SHARE = 0.5
FINISH_SHARE = 0.85
HARD_TREE_SHARE = 0.8
#: Tree routes (different sides of the threats) finished next to the visibility-graph route.
TREE_ROUTES = 3
#: The visibility graph's disks are this much wider than the profile's margin (edges touch them).
VG_EXTRA_M = 1.5
#: Baselines' fixed goal bias. OMPL's default 5 % left basic RRT a heavy tail on our layouts
#: (first path after up to 23-30k iterations over 40 seeds, > 1 s; 10 % in 1 s runs of the
#: bench); at 10 % the worst of 40 seeds took 2.8-8k.
BASELINE_GOAL_BIAS = 0.1


def tree_config(planner: str, scenario: Scenario) -> TreeConfig:
    """The engine configuration of a named planner; steps scale with the world, not a scenario."""
    diag = float(np.linalg.norm(scenario.world.size))
    step = diag / 25.0
    common = dict(step_m=step, radius_cap_m=2.5 * step)
    if planner == "rrt":
        return TreeConfig(stop_at_first=True, **common)
    if planner == "rrtstar":
        return TreeConfig(rewire=True, **common)
    if planner == "improved":
        return TreeConfig(rewire=True, connect=True, goal_visibility=True, **common)
    raise ValueError(f"unknown planner {planner!r} (known: {', '.join(PLANNERS)})")


def _tree_path(res: TreeResult, node: int, goal: np.ndarray) -> np.ndarray:
    chain = []
    k = node
    while k >= 0:
        chain.append(res.points[k])
        k = int(res.parent[k])
    return np.vstack(chain[::-1] + [goal])


def _route_signature(path: np.ndarray, scenario: Scenario, reach: float) -> tuple:
    """Which side (left/right, or over) the path passes each nearby threat: a cheap route label."""
    sig = []
    dense = path
    for t in scenario.world.threats:
        c = np.asarray(t.center[:2])
        d = np.linalg.norm(dense[:, :2] - c, axis=1)
        j = int(d.argmin())
        if d[j] > t.radius + reach:
            sig.append(0)
            continue
        a = dense[max(j - 1, 0)]
        b = dense[min(j + 1, len(dense) - 1)]
        v = b[:2] - a[:2]
        w = c - dense[j, :2]
        sig.append(1 if v[0] * w[1] - v[1] * w[0] > 0 else -1)
    return tuple(sig)


def _candidates(res: TreeResult, scenario: Scenario, goal: np.ndarray, k: int, reach: float) -> list[np.ndarray]:
    """Up to ``k`` tree paths to the goal along different routes, cheapest first."""
    costs = res.cost[res.goal_nodes] + np.linalg.norm(res.points[res.goal_nodes] - goal, axis=1)
    out, seen = [], set()
    for idx in np.argsort(costs, kind="stable")[:200]:
        p = _tree_path(res, res.goal_nodes[int(idx)], goal)
        sig = _route_signature(p, scenario, reach)
        if sig in seen:
            continue
        seen.add(sig)
        out.append(p)
        if len(out) == k:
            break
    return out


def _smooth(fine: np.ndarray, w_margin, edge_eps, ac) -> SmoothResult:
    """The flyable curve along a finished route; ``failed`` is non-empty when there is none.

    First the decoupled smoothing (filleted ground track + LP altitude profile, ``track``), checked
    exactly: every chord of its dense samples clear of buffer + eps with the full gradient, and
    its curvature bound within kappa_max. Where that fails, the per-corner Bezier with relief
    (``smooth``) gets its turn; a result is accepted only with no failed segment.
    """
    sm = smooth_decoupled(fine, w_margin, ac.kappa_max, ac.climb_gradient * PROFILE_SLACK,
                          ac.sink_gradient * PROFILE_SLACK)
    if sm is not None and sm.max_curvature <= ac.kappa_max and chords_ok(
            [tuple(p) for p in sm.points.tolist()], edge_eps):
        return sm
    # Relief may cut a corner within the curve's own tolerance (full gradient, buffer + eps):
    # the gradient slack of the planning stages is what makes such corners cuttable.
    bz, _ = smooth_with_relief(densify(fine, SMOOTH_SPACING_M), edge_eps, edge_eps, ac.kappa_max,
                               eps=CURVE_EPS_M)
    if not bz.failed and bz.max_curvature <= ac.kappa_max:
        return bz
    return bz if sm is None else SmoothResult(sm.points, sm.point_kappa, sm.kappa, sm.alphas, [0],
                                              sm.controls)


def _finish(scenario: Scenario, res: TreeResult, cfg: TreeConfig, start: np.ndarray, goal: np.ndarray,
            buffer: float, t0: float, budget_s: float | None, w_plan, w_margin, edge_plan, edge_eps
            ) -> tuple[np.ndarray, np.ndarray, SmoothResult, int]:
    """The improved planner's finishing stage: routes, sliding, smoothing (see the module doc).

    Route candidates: up to ``TREE_ROUTES`` tree paths along different routes (greedy pruning +
    a coarse slide) and the visibility-graph route (``visgraph.best_track``, flown with the
    planning stages' gradient and margin so that it is a feasible start for the slide). Shortest
    first, a route is slid at the fine levels until ``FINISH_SHARE`` of the budget and smoothed;
    the first one that smooths into a flyable curve wins, and is compared with the visibility-graph
    curve flown directly at the full limits. Returns raw (the tree path), pruned (the finished
    polyline), the curve, and how many routes were tried.
    """
    ac = scenario.aircraft
    climb, sink = ac.climb_gradient * GRADIENT_SLACK, ac.sink_gradient * GRADIENT_SLACK
    finish_deadline = t0 + budget_s * FINISH_SHARE if budget_s is not None else None

    def share(f: float) -> float | None:
        return t0 + budget_s * f if budget_s is not None else None

    coarse = []
    vg = best_track(scenario.world.inflated(buffer + PLAN_MARGIN_M + VG_EXTRA_M),
                    scenario.world.inflated(buffer + PLAN_MARGIN_M + PROFILE_MARGIN_M),
                    start, goal, ac.kappa_max, climb * PROFILE_SLACK, sink * PROFILE_SLACK,
                    deadline=share(VG_SHARE), hard_deadline=share(COARSE_SHARE))
    vg_direct = vg_poly = None
    if vg is not None:
        vg_poly = vg.points
        if chords_ok([tuple(p) for p in vg.points.tolist()], edge_plan):
            vg_poly = greedy_prune(vg.points, edge_plan)
            coarse.append((path_length(vg_poly), -1, vg_poly, res.path))
        vg_direct = smooth_decoupled(vg.points, w_margin, ac.kappa_max, ac.climb_gradient * PROFILE_SLACK,
                                     ac.sink_gradient * PROFILE_SLACK)
        if vg_direct is not None and not (vg_direct.max_curvature <= ac.kappa_max and chords_ok(
                [tuple(p) for p in vg_direct.points.tolist()], edge_eps)):
            vg_direct = None
    cands = _candidates(res, scenario, goal, TREE_ROUTES, reach=buffer + cfg.step_m)
    for i, cand in enumerate(cands):
        dl = None
        if budget_s is not None:
            now = time.perf_counter()
            dl = now + max(share(COARSE_SHARE) - now, 0.0) / (len(cands) - i)
        pr = slide_along_threats(greedy_prune(cand, edge_plan), edge_plan, w_plan,
                                 spacings=(1000.0,), deadline=dl)
        coarse.append((path_length(pr), i, pr, cand))
    coarse.sort(key=lambda c: (c[0], c[1]))
    chosen = None
    for _, _, pr, cand in coarse:
        # Past the finishing deadline only a route that still has an unsmoothable corner
        # may try the next one, and only until the budget's end.
        if chosen is not None and budget_s is not None and time.perf_counter() > (
                t0 + budget_s if chosen[2].failed else finish_deadline):
            break
        fine = slide_along_threats(pr, edge_plan, w_plan, spacings=(500.0, 250.0),
                                   deadline=finish_deadline)
        sm = _smooth(fine, w_margin, edge_eps, ac)
        if chosen is None or (chosen[2].failed and not sm.failed):
            chosen = (cand, fine, sm)
        if not sm.failed:
            break
    if vg_direct is not None and (chosen is None or chosen[2].failed or vg_direct.length < chosen[2].length):
        chosen = (res.path, vg_poly, vg_direct)
    if chosen is None:           # no route at all (cannot happen with a tree path): report it
        chosen = (res.path, res.path, SmoothResult(res.path, np.zeros(len(res.path)), np.zeros(0),
                                                   np.zeros(0), [0], np.zeros((0, 4, 3))))
    return chosen[0], chosen[1], chosen[2], len(coarse)


def _trivial(scenario: Scenario, planner: str, seed: int, buffer: float, goal_bias: str,
             formation_aware: bool, budget_s: float | None, iterations: int | None, t0: float,
             clearance_world) -> Plan:
    line = np.vstack([scenario.start, scenario.goal])
    n = max(2, int(math.ceil(path_length(line) / 100.0)) + 1)
    smooth = scenario.start + (scenario.goal - scenario.start) * np.linspace(0, 1, n)[:, None]
    clr = float(clearance_world.segment_clearance(line[:1], line[1:]).min())
    m = dict(first_iterations=0, first_time_s=time.perf_counter() - t0, iterations=0,
             length_raw_m=path_length(line), length_pruned_m=path_length(line),
             length_smooth_m=path_length(line), length_m=path_length(line), min_clearance_m=clr,
             max_curvature=0.0, n_waypoints=2, straight_line=True, smoothing_failed_segments=0,
             curve_eps_m=CURVE_EPS_M)
    m["time_s"] = time.perf_counter() - t0
    return Plan(planner, scenario.name, seed, line, line.copy(), smooth, line.copy(), m, buffer,
                goal_bias, formation_aware, budget_s, iterations)


def plan_path(scenario: Scenario, planner: str = "improved", *, seed: int = 0,
              budget_s: float | None = None, iterations: int | None = None,
              formation_aware: bool = False, goal_bias: str = DEFAULT_GOAL_BIAS,
              progress: Callable[[float], None] | None = None) -> Plan:
    """Plan the leader's path through ``scenario``'s threats.

    Bounded by ``iterations`` (deterministic for a seed) and/or ``budget_s`` wall-clock seconds
    (default ``DEFAULT_BUDGET_S`` when neither is given). ``progress(fraction)`` is called now and
    then. A clear, climbable straight line is returned at once. Raises ``PlanningError`` (exit 3)
    naming the scenario and the budget when no feasible path is found.
    """
    t0 = time.perf_counter()
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r} (known: {', '.join(PLANNERS)})")
    if budget_s is None and iterations is None:
        budget_s = DEFAULT_BUDGET_S
    ac = scenario.aircraft
    buffer = scenario.planning_buffer + (scenario.formation_extent if formation_aware else 0.0)
    w_buf = scenario.world.inflated(buffer)                  # the "buffered threats" of the metrics
    w_plan = scenario.world.inflated(buffer + PLAN_MARGIN_M)
    w_eps = scenario.world.inflated(buffer + CURVE_EPS_M)
    w_margin = scenario.world.inflated(buffer + CURVE_EPS_M + PROFILE_MARGIN_M)
    climb, sink = ac.climb_gradient * GRADIENT_SLACK, ac.sink_gradient * GRADIENT_SLACK
    edge_plan = make_edge_check(w_plan, climb, sink)
    edge_eps = make_edge_check(w_eps, ac.climb_gradient, ac.sink_gradient)
    edge_buf = make_edge_check(w_buf, ac.climb_gradient, ac.sink_gradient)
    start, goal = np.asarray(scenario.start, float), np.asarray(scenario.goal, float)
    budget_text = (f"{budget_s:g} s" if budget_s is not None else "") + \
        (" / " if budget_s is not None and iterations is not None else "") + \
        (f"{iterations} iterations" if iterations is not None else "")

    for label, p in (("start", start), ("goal", goal)):
        if not w_plan.point_clear_one(*map(float, p)):
            raise PlanningError(f"scenario {scenario.name}: {label} {p.tolist()} lies within the "
                                f"planning buffer {buffer:g} m of a threat (formation-aware="
                                f"{formation_aware}); no path within {budget_text}")
    if edge_plan(*start, *goal):
        return _trivial(scenario, planner, seed, buffer, goal_bias, formation_aware, budget_s,
                        iterations, t0, w_buf)

    rng = np.random.default_rng(seed)
    cfg = tree_config(planner, scenario)
    bias = make_goal_bias(goal_bias if planner == "improved" else "fixed", rng, BASELINE_GOAL_BIAS)
    share = TREE_SHARE if planner == "improved" else 1.0
    deadline = t0 + budget_s * share if budget_s is not None else None
    tick = None
    if progress is not None:
        def tick(it: int) -> None:
            f = [] if budget_s is None else [(time.perf_counter() - t0) / budget_s]
            if iterations is not None:
                f.append(it / iterations)
            progress(min(1.0, max(f)))
    # The improved planner's tree stops early to leave time for the finishing stage, but not
    # before its first path (up to HARD_TREE_SHARE of the budget).
    hard = t0 + budget_s * HARD_TREE_SHARE if budget_s is not None and planner == "improved" else None
    res = grow_tree(w_plan, start, goal, climb, sink, cfg, bias, rng, max_iterations=iterations,
                    deadline=deadline, t0=t0, progress=tick, hard_deadline=hard)
    if res.path is None:
        raise PlanningError(f"scenario {scenario.name}: no feasible path found by {planner} within "
                            f"{budget_text} (buffer {buffer:g} m, climb gradient "
                            f"{ac.climb_gradient:.3f})")

    raw = res.path
    if planner == "improved":
        raw, pruned, sm, n_routes = _finish(scenario, res, cfg, start, goal, buffer, t0, budget_s,
                                            w_plan, w_margin, edge_plan, edge_eps)
        if sm.failed:
            raise PlanningError(f"scenario {scenario.name}: {planner} found {n_routes} route(s) "
                                f"within {budget_text} but none could be smoothed into a flyable "
                                f"curve (curvature <= {ac.kappa_max:.5f} 1/m, climb gradient "
                                f"{ac.climb_gradient:.3f}, clear of the {buffer:g} m buffer)")
        smooth, kap = sm.points, sm.point_kappa
        waypoints = sample_waypoints(smooth, kap, edge_buf)
        max_k, failed = sm.max_curvature, len(sm.failed)
    else:
        pruned = raw
        smooth, waypoints = raw, raw
        max_k, failed = math.inf, len(raw) - 2
    clr = float(w_buf.segment_clearance(smooth[:-1], smooth[1:]).min())
    metrics = dict(
        first_iterations=res.first_iterations, first_time_s=res.first_time_s,
        iterations=res.iterations, tree_time_s=res.time_s, tree_nodes=len(res.points),
        length_raw_m=path_length(raw), length_pruned_m=path_length(pruned),
        length_smooth_m=path_length(smooth),
        length_m=path_length(smooth) if planner == "improved" else path_length(raw),
        min_clearance_m=clr, max_curvature=max_k, kappa_max=ac.kappa_max,
        n_waypoints=len(waypoints), smoothing_failed_segments=failed, straight_line=False,
        curve_eps_m=CURVE_EPS_M,
    )
    metrics["time_s"] = time.perf_counter() - t0
    if progress is not None:
        progress(1.0)
    return Plan(planner, scenario.name, seed, raw, pruned, smooth, waypoints, metrics, buffer,
                goal_bias if planner == "improved" else f"fixed:{BASELINE_GOAL_BIAS:g}",
                formation_aware, budget_s, iterations, res.points, res.parent)
