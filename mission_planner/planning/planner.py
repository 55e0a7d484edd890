"""``plan_path``: scenario in, ``Plan`` out, for the paper's three planners and our own.

The paper's planners (paper section 1; our readings of it are in the README), all
on one tree engine (``tree``) and all reporting the same three stages -- raw tree path, pruned
path, smoothed curve -- so that lengths compare like for like:

* ``rrt``      basic RRT: one step per iteration, a fixed 10 % goal bias, goal tried within a
               step; stops at its first path. No pruning; the smoothed stage is the same
               curvature-limited Bezier smoothing applied to the raw path.
* ``rrtstar``  the same tree plus choose-parent and rewiring in the RRT* radius (capped), goal tried
               from every new node within that radius; runs the whole budget, best raw path.
               Smoothed stage as for ``rrt``.
* ``improved`` the paper's improved RRT*, exactly: ``rrtstar`` + the paper's goal-bias rule
               (``PAPER_GOAL_BIAS``) + the paper's greedy pruning (from the current node walk
               forward to the first node k whose segment is blocked, keep k-1, repeat) + the
               cubic Bezier smoothing of the pruned waypoints (P1 = W_i + a (W_{i+1} - W_{i-1}),
               P2 = W_{i+1} + a (W_i - W_{i+2}); per segment a is lowered until the piece keeps
               curvature <= kappa_max and clearance, else the corner is kept). Nothing else.
               ``ablate`` switches the three improvements off one at a time.

Our planner:

* ``hybrid``   (default of ``plan`` and ``demo``) first a fast feasible path round every threat's
               footprint (``firstpath``: a 2-D visibility graph, milliseconds), then RRT* with
               a goal-bias policy, connect-style steps and a goal-visibility test, then the
               finishing stage (``_finish``): route
               candidates from the tree (greedy pruning + a coarse slide) and from a visibility
               graph of the threats' sections (``visgraph``), sliding waypoints along the threat
               surfaces, and the smoothing: a filleted ground track with the altitude profile
               fitted by an LP above the threats' floor (``track``), the per-corner Bezier only
               where that fails. A curve that is not flyable is never returned: no flyable route
               within the budget is a ``PlanningError``. The wall budget holds: every stage
               checks the clock before each step, and once it has passed the shortest verified
               flyable curve so far is returned (``_finish``).

Why a visibility graph in ``hybrid``: the tree's first paths go the wrong way round the threats
(1.5-2x the best length) and which side of each threat the path takes decides the length; the
tree found the best route in only some seeds at 1 s. The shortest ground track round the threats'
sections is a cheap, seed-independent candidate, and the slide then does the 3-D work. The
sections are taken at regular altitudes and at the threats' critical altitudes (``visgraph.
critical_altitudes``: where a saddle between two threats opens, above a threat's top), so the
3-D route classes -- over domes, through saddles, between cylinders -- are candidates too; each
is flown with the exact altitude profile (``track``) before it competes. docs/planners.md has the
measurements.

Planning world (every planner): the scenario's buffer (plus the formation's extent when
``formation_aware``) plus ``PLAN_MARGIN_M``; curves are checked against buffer + ``CURVE_EPS_M``
so the chord-vs-curve gap of their sampling is covered (see ``smooth``). Trees, pruning and the
finishing step use ``GRADIENT_SLACK`` times the climb/sink gradient, leaving room for the
smoothing, which is checked against the full limit: a Bezier's tangent at W_i points along
W_{i+1} - W_{i-1}, which climbs steeper than either edge when the path turns while climbing at
the limit, and a fillet's ground track is a little shorter than the corner it cuts.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from ..errors import PlanningError
from ..scenario import Scenario
from ..world import World
from .plan import Plan
from .prune import densify, greedy_prune, path_length, slide_along_threats
from .sampling import make_goal_bias
from .smooth import SmoothResult, chords_ok, sample_waypoints, smooth_path, smooth_with_relief
from .track import smooth_decoupled
from .visgraph import best_track
from .firstpath import footprint_disks, footprint_path
from .tree import EdgeCheck, TreeConfig, TreeResult, grow_tree, make_edge_check

__all__ = ["PLANNERS", "PAPER_PLANNERS", "DEFAULT_PLANNER", "IMPROVEMENTS", "DEFAULT_GOAL_BIAS",
           "PAPER_GOAL_BIAS", "DEFAULT_BUDGET_S", "plan_path", "tree_config", "PLAN_MARGIN_M",
           "CURVE_EPS_M", "GRADIENT_SLACK", "PAPER_ALPHA"]

PLANNERS = ("hybrid", "improved", "rrtstar", "rrt")
PAPER_PLANNERS = ("improved", "rrtstar", "rrt")
DEFAULT_PLANNER = "hybrid"
#: The paper's improvements to RRT*, each switchable off in ``improved`` (``ablate``).
IMPROVEMENTS = ("goal-bias", "prune", "smooth")
#: The hybrid's goal-bias policy, chosen by measurement (``mission-planner bench --goal-bias ...``).
DEFAULT_GOAL_BIAS = "adaptive"
#: The paper's rule for ``improved``: p0 ~ U(0, 1), goal sampled when p <= p0 (see ``sampling``).
PAPER_GOAL_BIAS = "uniform-per-iteration"
DEFAULT_BUDGET_S = 1.0
PLAN_MARGIN_M = 3.0
CURVE_EPS_M = 1.0
GRADIENT_SLACK = 0.9
#: The paper's smoothness parameter alpha is not given; 1/6 makes the tangent at W_i the
#: Catmull-Rom one (a third of the chord W_{i-1} W_{i+1} split over the two neighbours).
PAPER_ALPHA = 1.0 / 6.0
#: Share of a wall-time budget the paper planners' tree may use; pruning and smoothing follow.
PAPER_TREE_SHARE = 0.95
#: Share of the climb/sink gradient the decoupled altitude profile may use (chords of the curve
#: are a little shorter than its arcs).
PROFILE_SLACK = 0.97
#: Extra clearance (beyond CURVE_EPS_M) the decoupled curve is built with, covered by its samples.
PROFILE_MARGIN_M = 0.5
#: Longest segment handed to the hybrid's fallback Bezier smoothing (longer ones are split evenly).
SMOOTH_SPACING_M = 300.0
#: Shares of a wall-time budget (cumulative, from the start) for the hybrid planner's stages:
#: the tree, the visibility-graph route, the coarse slide of the tree's routes, the fine slide.
#: The tree's first path comes in milliseconds; the route choice decides the length.
TREE_SHARE = 0.1
VG_SHARE = 0.35
COARSE_SHARE = 0.5
FINISH_SHARE = 0.85
HARD_TREE_SHARE = 0.8
#: Tree routes (different sides of the threats) finished next to the visibility-graph route.
TREE_ROUTES = 3
#: The visibility graph's disks are this much wider than the profile's margin (edges touch them).
VG_EXTRA_M = 1.5
#: Baselines' fixed goal bias (also ``improved`` with its goal bias ablated). OMPL's default 5 %
#: left basic RRT a heavy tail on our layouts (first path after up to 23-30k iterations over 40
#: seeds, > 1 s; 10 % in 1 s runs of the bench); at 10 % the worst of 40 seeds took 2.8-8k.
BASELINE_GOAL_BIAS = 0.1


def tree_config(planner: str, scenario: Scenario) -> TreeConfig:
    """The engine configuration of a named planner; steps scale with the world, not a scenario."""
    diag = float(np.linalg.norm(scenario.world.size))
    step = diag / 25.0
    common = dict(step_m=step, radius_cap_m=2.5 * step)
    if planner == "rrt":
        return TreeConfig(stop_at_first=True, **common)
    if planner in ("rrtstar", "improved"):
        return TreeConfig(rewire=True, **common)
    if planner == "hybrid":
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


def _smooth(fine: np.ndarray, w_margin, edge_eps, ac, relief: bool = True) -> SmoothResult:
    """The flyable curve along a finished route; ``failed`` is non-empty when there is none.

    First the decoupled smoothing (filleted ground track + LP altitude profile, ``track``), checked
    exactly: every chord of its dense samples clear of buffer + eps with the full gradient, and
    its curvature bound within kappa_max. Where that fails, the per-corner Bezier with relief
    (``smooth``) gets its turn (with ``relief``: the budget may have no room for it); a result is
    accepted only with no failed segment.
    """
    sm = smooth_decoupled(fine, w_margin, ac.kappa_max, ac.climb_gradient * PROFILE_SLACK,
                          ac.sink_gradient * PROFILE_SLACK)
    if sm is not None and sm.max_curvature <= ac.kappa_max and chords_ok(
            [tuple(p) for p in sm.points.tolist()], edge_eps):
        return sm
    if relief:
        # Relief may cut a corner within the curve's own tolerance (full gradient, buffer + eps):
        # the gradient slack of the planning stages is what makes such corners cuttable.
        bz, _ = smooth_with_relief(densify(fine, SMOOTH_SPACING_M), edge_eps, edge_eps, ac.kappa_max,
                                   eps=CURVE_EPS_M)
        if not bz.failed and bz.max_curvature <= ac.kappa_max:
            return bz
        if sm is None:
            return bz
    base = sm if sm is not None else SmoothResult(fine, np.zeros(len(fine)), np.zeros(0), np.zeros(0),
                                                  [0], np.zeros((0, 4, 3)))
    return SmoothResult(base.points, base.point_kappa, base.kappa, base.alphas, [0], base.controls)


def _finish(scenario: Scenario, res: TreeResult, cfg: TreeConfig, start: np.ndarray, goal: np.ndarray,
            buffer: float, t0: float, budget_s: float | None, w_plan, w_margin, edge_plan, edge_eps
            ) -> tuple[np.ndarray, np.ndarray, SmoothResult, int]:
    """The hybrid planner's finishing stage: routes, sliding, smoothing (see the module doc).

    Route candidates: up to ``TREE_ROUTES`` tree paths along different routes (greedy pruning +
    a coarse slide) and the visibility-graph route (``visgraph.best_track``, flown with the
    planning stages' gradient and margin so that it is a feasible start for the slide). Shortest
    first, a route is slid at the fine levels until ``FINISH_SHARE`` of the budget and smoothed;
    the first one that smooths into a flyable curve wins, and is compared with the visibility-graph
    curve flown directly at the full limits. Returns raw (the tree path), pruned (the finished
    polyline), the curve, and how many routes were tried.

    The budget is a budget: every step checks the clock before it starts, and once the budget
    has passed the shortest *verified* flyable curve so far is the result (a step already under
    way finishes: the overrun is at most one step). Only while no curve is verified yet does
    the work go on past the budget.
    """
    ac = scenario.aircraft
    climb, sink = ac.climb_gradient * GRADIENT_SLACK, ac.sink_gradient * GRADIENT_SLACK
    finish_deadline = t0 + budget_s * FINISH_SHARE if budget_s is not None else None
    end = t0 + budget_s if budget_s is not None else None

    def share(f: float) -> float | None:
        return t0 + budget_s * f if budget_s is not None else None

    def over(t: float | None) -> bool:
        return t is not None and time.perf_counter() > t

    best = None                  # (raw, polyline, curve): the shortest verified flyable curve
    coarse = []
    vg = best_track(scenario.world.inflated(buffer + PLAN_MARGIN_M + VG_EXTRA_M),
                    scenario.world.inflated(buffer + PLAN_MARGIN_M + PROFILE_MARGIN_M),
                    start, goal, ac.kappa_max, climb * PROFILE_SLACK, sink * PROFILE_SLACK,
                    deadline=share(VG_SHARE), hard_deadline=share(COARSE_SHARE), end=end,
                    full=(w_margin, ac.climb_gradient * PROFILE_SLACK, ac.sink_gradient * PROFILE_SLACK))
    if vg is not None and over(end):
        # No time for the slide: the flown track itself (built with the planning stages' margin
        # and gradient, so normally within the full limits) if it passes the curve's checks.
        if vg.max_curvature <= ac.kappa_max and chords_ok([tuple(p) for p in vg.points.tolist()],
                                                          edge_eps):
            best = (res.path, vg.points, vg)
    elif vg is not None:
        vg_poly = vg.points
        # A curve that needs the full gradients is flown as it is; the shortest one of the
        # planning gradients is still a start for the slide.
        plan_curve = vg.plan_curve
        if plan_curve is not None and chords_ok([tuple(p) for p in plan_curve.points.tolist()], edge_plan):
            pc_poly = greedy_prune(plan_curve.points, edge_plan)
            coarse.append((path_length(pc_poly), -1, pc_poly, res.path))
            if plan_curve is vg:
                vg_poly = pc_poly
        vg_direct = smooth_decoupled(vg.points, w_margin, ac.kappa_max, ac.climb_gradient * PROFILE_SLACK,
                                     ac.sink_gradient * PROFILE_SLACK)
        if vg_direct is not None and vg_direct.max_curvature <= ac.kappa_max and chords_ok(
                [tuple(p) for p in vg_direct.points.tolist()], edge_eps):
            best = (res.path, vg_poly, vg_direct)
    cands = [] if best is not None and over(end) else \
        _candidates(res, scenario, goal, TREE_ROUTES, reach=buffer + cfg.step_m)
    for i, cand in enumerate(cands):
        if best is not None and over(end):
            break
        dl = None
        if budget_s is not None:
            now = time.perf_counter()
            dl = now + max(share(COARSE_SHARE) - now, 0.0) / (len(cands) - i)
        pr = slide_along_threats(greedy_prune(cand, edge_plan), edge_plan, w_plan,
                                 spacings=(1000.0,), deadline=dl)
        coarse.append((path_length(pr), i, pr, cand))
    coarse.sort(key=lambda c: (c[0], c[1]))
    failed = None                # a route whose curve failed: reported when none is flyable
    for _, _, pr, cand in coarse:
        # Past the budget only while no curve is verified, and then only the first route.
        if over(end) and (best is not None or failed is not None):
            break
        fine = slide_along_threats(pr, edge_plan, w_plan, spacings=(500.0, 250.0),
                                   deadline=finish_deadline)
        sm = _smooth(fine, w_margin, edge_eps, ac, relief=best is None or not over(end))
        if sm.failed:
            failed = failed or (cand, fine, sm)
            continue
        if best is None or sm.length < best[2].length:
            best = (cand, fine, sm)
        break
    chosen = best or failed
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
             curve_eps_m=CURVE_EPS_M, bezier_alphas=[0.0])
    m.update(first_source="straight", first_cpu_s=m["first_time_s"])
    m["time_s"] = time.perf_counter() - t0
    return Plan(planner, scenario.name, seed, line, line.copy(), smooth, line.copy(), m, buffer,
                goal_bias, formation_aware, budget_s, iterations)


@dataclass
class _Setup:
    """Worlds and edge tests of one planning run (see the module doc for the margins)."""

    buffer: float
    w_buf: World              # the "buffered threats" of the metrics
    w_plan: World
    w_margin: World
    edge_plan: EdgeCheck      # trees, pruning, sliding: planning world, slack gradient
    edge_eps: EdgeCheck       # curves: buffer + eps, full gradient
    edge_buf: EdgeCheck       # waypoints: buffer, full gradient
    start: np.ndarray
    goal: np.ndarray
    budget_text: str


def _setup(scenario: Scenario, formation_aware: bool, budget_s: float | None,
           iterations: int | None) -> _Setup:
    ac = scenario.aircraft
    buffer = scenario.planning_buffer + (scenario.formation_extent if formation_aware else 0.0)
    w_buf = scenario.world.inflated(buffer)
    w_plan = scenario.world.inflated(buffer + PLAN_MARGIN_M)
    w_eps = scenario.world.inflated(buffer + CURVE_EPS_M)
    w_margin = scenario.world.inflated(buffer + CURVE_EPS_M + PROFILE_MARGIN_M)
    climb, sink = ac.climb_gradient * GRADIENT_SLACK, ac.sink_gradient * GRADIENT_SLACK
    parts = ([f"{budget_s:g} s"] if budget_s is not None else []) + \
        ([f"{iterations} iterations"] if iterations is not None else [])
    return _Setup(buffer, w_buf, w_plan, w_margin, make_edge_check(w_plan, climb, sink),
                  make_edge_check(w_eps, ac.climb_gradient, ac.sink_gradient),
                  make_edge_check(w_buf, ac.climb_gradient, ac.sink_gradient),
                  np.asarray(scenario.start, float), np.asarray(scenario.goal, float),
                  " / ".join(parts))


def _check_ablate(planner: str, ablate: Iterable[str]) -> frozenset[str]:
    off = frozenset(ablate)
    bad = sorted(off - set(IMPROVEMENTS))
    if bad:
        raise ValueError(f"unknown improvement(s) {', '.join(bad)} (known: {', '.join(IMPROVEMENTS)})")
    if off and planner != "improved":
        raise ValueError(f"ablate applies to the improved planner only, not {planner!r}")
    return off


def _bias_name(planner: str, goal_bias: str | None, off: frozenset[str]) -> str:
    """The goal-bias policy a planner uses: the paper's rule, the hybrid's policy or a fixed 10 %."""
    if planner == "hybrid":
        return goal_bias or DEFAULT_GOAL_BIAS
    if planner == "improved" and "goal-bias" not in off:
        return goal_bias or PAPER_GOAL_BIAS
    return "fixed"


def _grow(scenario: Scenario, planner: str, s: _Setup, bias_name: str, seed: int, t0: float,
          budget_s: float | None, iterations: int | None,
          progress: Callable[[float], None] | None, first: np.ndarray | None = None) -> TreeResult:
    """Grow the planner's tree within its share of the budget; ``PlanningError`` without a path.

    ``first`` (hybrid): a feasible path found before the tree; then the tree keeps to its share
    of the budget, and where it finds no path, ``first`` is its path."""
    ac = scenario.aircraft
    rng = np.random.default_rng(seed)
    cfg = tree_config(planner, scenario)
    bias = make_goal_bias(bias_name, rng, BASELINE_GOAL_BIAS)
    share = TREE_SHARE if planner == "hybrid" else PAPER_TREE_SHARE
    deadline = t0 + budget_s * share if budget_s is not None else None
    tick = None
    if progress is not None:
        def tick(it: int) -> None:
            f = [] if budget_s is None else [(time.perf_counter() - t0) / budget_s]
            if iterations is not None:
                f.append(it / iterations)
            progress(min(1.0, max(f)))
    # The hybrid's tree stops early to leave time for the finishing stage, but not before its
    # first path (up to HARD_TREE_SHARE of the budget).
    hard = t0 + budget_s * HARD_TREE_SHARE if budget_s is not None and planner == "hybrid" \
        and first is None else None
    res = grow_tree(s.w_plan, s.start, s.goal, ac.climb_gradient * GRADIENT_SLACK,
                    ac.sink_gradient * GRADIENT_SLACK, cfg, bias, rng, max_iterations=iterations,
                    deadline=deadline, t0=t0, progress=tick, hard_deadline=hard)
    if res.path is None and first is not None:
        res.path, res.path_cost = first, path_length(first)
    if res.path is None and planner == "hybrid":
        # Round no footprint and no tree path: the visibility graph's slices go over the
        # threats (saddles, tops); its flown curve, if its chords pass the planning edge test,
        # is a feasible path for the finishing stage.
        vg = best_track(s.w_plan.inflated(s.w_plan.buffer + VG_EXTRA_M),
                        s.w_plan.inflated(s.w_plan.buffer + PROFILE_MARGIN_M), s.start, s.goal,
                        ac.kappa_max, ac.climb_gradient * GRADIENT_SLACK * PROFILE_SLACK,
                        ac.sink_gradient * GRADIENT_SLACK * PROFILE_SLACK, rounds=0)
        if vg is not None and chords_ok([tuple(p) for p in vg.points.tolist()], s.edge_plan):
            res.path = greedy_prune(vg.points, s.edge_plan)
            res.path_cost = path_length(res.path)
    if res.path is None:
        raise PlanningError(f"scenario {scenario.name}: no feasible path found by {planner} within "
                            f"{s.budget_text} (buffer {s.buffer:g} m, climb gradient "
                            f"{ac.climb_gradient:.3f})")
    return res


def _paper_stages(scenario: Scenario, planner: str, res: TreeResult, s: _Setup,
                  off: frozenset[str]) -> tuple[np.ndarray, np.ndarray, SmoothResult]:
    """Raw -> pruned (``improved`` only, the paper's first-blocked rule) -> Bezier smoothed.

    The smoothing is the paper's per-segment cubic on the pruned waypoints themselves, alpha
    only ever lowered from ``PAPER_ALPHA``; a segment that fails at every alpha keeps its corner
    (listed in ``SmoothResult.failed``; the piece is then the straight chord, alpha 0).
    """
    raw = res.path
    prune = planner == "improved" and "prune" not in off
    pruned = greedy_prune(raw, s.edge_plan, rule="first-blocked") if prune else raw
    if "smooth" in off:
        n = len(pruned) - 1
        return raw, pruned, SmoothResult(pruned.copy(), np.full(len(pruned), math.inf),
                                         np.full(n, math.inf), np.zeros(n), list(range(n)),
                                         np.zeros((0, 4, 3)))
    sm = smooth_path(pruned, s.edge_eps, scenario.aircraft.kappa_max, alpha=PAPER_ALPHA,
                     eps=CURVE_EPS_M, only_lower=True)
    return raw, pruned, sm


def _hybrid_stages(scenario: Scenario, res: TreeResult, s: _Setup, t0: float,
                   budget_s: float | None) -> tuple[np.ndarray, np.ndarray, SmoothResult]:
    ac = scenario.aircraft
    cfg = tree_config("hybrid", scenario)
    raw, pruned, sm, n_routes = _finish(scenario, res, cfg, s.start, s.goal, s.buffer, t0, budget_s,
                                        s.w_plan, s.w_margin, s.edge_plan, s.edge_eps)
    if sm.failed:
        raise PlanningError(f"scenario {scenario.name}: hybrid found {n_routes} route(s) within "
                            f"{s.budget_text} but none could be smoothed into a flyable curve "
                            f"(curvature <= {ac.kappa_max:.5f} 1/m, climb gradient "
                            f"{ac.climb_gradient:.3f}, clear of the {s.buffer:g} m buffer)")
    return raw, pruned, sm


def plan_path(scenario: Scenario, planner: str = DEFAULT_PLANNER, *, seed: int = 0,
              budget_s: float | None = None, iterations: int | None = None,
              formation_aware: bool = False, goal_bias: str | None = None,
              ablate: Iterable[str] = (),
              progress: Callable[[float], None] | None = None) -> Plan:
    """Plan the leader's path through ``scenario``'s threats with ``planner`` (see ``PLANNERS``).

    Bounded by ``iterations`` (deterministic for a seed) and/or ``budget_s`` wall-clock seconds
    (default ``DEFAULT_BUDGET_S`` when neither is given). ``goal_bias`` overrides the policy of
    ``improved`` and ``hybrid``; ``ablate`` (subset of ``IMPROVEMENTS``) switches the improved
    planner's improvements off. ``progress(fraction)`` is called now and then. A clear, climbable
    straight line is returned at once. Raises ``PlanningError`` (exit 3) naming the scenario and
    the budget when no feasible path is found.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    if planner not in PLANNERS:
        raise ValueError(f"unknown planner {planner!r} (known: {', '.join(PLANNERS)})")
    off = _check_ablate(planner, ablate)
    if budget_s is None and iterations is None:
        budget_s = DEFAULT_BUDGET_S
    s = _setup(scenario, formation_aware, budget_s, iterations)
    bias_name = _bias_name(planner, goal_bias, off)
    bias_label = bias_name if bias_name != "fixed" else f"fixed:{BASELINE_GOAL_BIAS:g}"
    for label, p in (("start", s.start), ("goal", s.goal)):
        if not s.w_plan.point_clear_one(*map(float, p)):
            raise PlanningError(f"scenario {scenario.name}: {label} {p.tolist()} lies within the "
                                f"planning buffer {s.buffer:g} m of a threat (formation-aware="
                                f"{formation_aware}); no path within {s.budget_text}")
    if s.edge_plan(*s.start, *s.goal):
        return _trivial(scenario, planner, seed, s.buffer, bias_label, formation_aware, budget_s,
                        iterations, t0, s.w_buf)

    first = None
    if planner == "hybrid":
        # The fast first feasible path (``firstpath``): round every footprint, in 2-D.
        ac = scenario.aircraft
        fp = footprint_path(s.w_plan, s.start, s.goal, ac.climb_gradient * GRADIENT_SLACK,
                            ac.sink_gradient * GRADIENT_SLACK, s.edge_plan)
        if fp is not None:
            first = (fp, time.perf_counter() - t0, time.process_time() - c0)
    res = _grow(scenario, planner, s, bias_name, seed, t0, budget_s, iterations, progress,
                first[0] if first is not None else None)
    if planner == "hybrid":
        raw, pruned, sm = _hybrid_stages(scenario, res, s, t0, budget_s)
    else:
        raw, pruned, sm = _paper_stages(scenario, planner, res, s, off)
    smooth = sm.points
    waypoints = sample_waypoints(smooth, sm.point_kappa, s.edge_buf)
    metrics = _metrics(scenario, res, s, raw, pruned, sm, waypoints)
    metrics.update(improvements=[i for i in IMPROVEMENTS if i not in off] if planner == "improved" else [])
    # first_cpu_s: process time to the first path where it is measured (the footprint path);
    # the tree's first path reports its wall time there (an upper bound of its CPU time).
    metrics.update(first_source="tree", first_cpu_s=metrics["first_time_s"])
    if first is not None and (res.first_time_s is None or first[1] <= res.first_time_s):
        # first_iterations stays the tree's (the paper's metric, of the tree's first path).
        metrics.update(first_source="footprint", first_time_s=first[1], first_cpu_s=first[2])
    metrics["time_s"] = time.perf_counter() - t0
    if progress is not None:
        progress(1.0)
    return Plan(planner, scenario.name, seed, raw, pruned, smooth, waypoints, metrics, s.buffer,
                bias_label, formation_aware, budget_s, iterations, res.points, res.parent)


def _min_clearance(world: World, pts: np.ndarray) -> float:
    """``world.segment_clearance`` of the polyline's chords, minimum; the same value, cheaper.

    A chord's clearance is at least its ground track's distance beyond the nearest buffered
    footprint disk (both threat solids lie over their footprints). So after the exact value of
    the chord with the smallest such bound, only chords whose bound is below it can hold the
    minimum, and only those are evaluated exactly.
    """
    a, b = pts[:-1], pts[1:]
    try:
        disks = footprint_disks(world)
    except TypeError:
        disks = np.zeros((0, 3))
    if not len(a) or not len(disks) or len(disks) != len(world.threats):
        return float(world.segment_clearance(a, b).min()) if len(a) else math.inf
    d = b - a
    L2 = np.einsum("ij,ij->i", d[:, :2], d[:, :2])
    L2 = np.where(L2 > 0, L2, 1.0)
    lb = np.full(len(a), np.inf)
    for cx, cy, r in disks:
        ex, ey = cx - a[:, 0], cy - a[:, 1]
        t = np.clip((ex * d[:, 0] + ey * d[:, 1]) / L2, 0.0, 1.0)
        lb = np.minimum(lb, np.hypot(ex - t * d[:, 0], ey - t * d[:, 1]) - r)
    k = int(lb.argmin())
    upper = float(world.segment_clearance(a[k:k + 1], b[k:k + 1])[0])
    near = np.flatnonzero(lb <= upper)
    return min(upper, float(world.segment_clearance(a[near], b[near]).min())) if len(near) else upper


def _metrics(scenario: Scenario, res: TreeResult, s: _Setup, raw: np.ndarray, pruned: np.ndarray,
             sm: SmoothResult, waypoints: np.ndarray) -> dict:
    """The stage-by-stage metrics every planner reports (``Plan`` lists the keys)."""
    smooth = sm.points
    clr = _min_clearance(s.w_buf, smooth)
    return dict(
        first_iterations=res.first_iterations, first_time_s=res.first_time_s,
        iterations=res.iterations, tree_time_s=res.time_s, tree_nodes=len(res.points),
        length_raw_m=path_length(raw), length_pruned_m=path_length(pruned),
        length_smooth_m=path_length(smooth), length_m=path_length(smooth),
        min_clearance_m=clr, max_curvature=math.inf if sm.failed else sm.max_curvature,
        kappa_max=scenario.aircraft.kappa_max, n_waypoints=len(waypoints),
        smoothing_failed_segments=len(sm.failed), straight_line=False, curve_eps_m=CURVE_EPS_M,
        bezier_alphas=[float(a) for a in sm.alphas],
    )
