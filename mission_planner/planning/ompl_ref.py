"""OMPL reference planners (RRTstar, InformedRRTstar, BITstar) on our scenarios, same constraints.

OMPL (PyPI ``ompl`` 2.x, the optional extra ``bench``) is imported lazily: nothing else needs it.
The problem handed to OMPL is ours exactly: R^3 box of the world, a state validity checker and a
*motion validator* that call the same directed edge test as our planners (exact clearance
against the buffered threats, the full climb/sink gradient), path length as the objective, and
a wall-time budget. The solution is then simplified by OMPL's ``PathSimplifier`` (``simplify``
with the remaining budget, at least 0.1 s) and every edge re-checked by our edge test.

ompl 2.x notes: states come from ``space.allocState()`` and index with ``s[i]``; a termination
condition that has returned True stays True, so each ``solve`` gets a new one; ``RNG.setSeed``
only works before any planner exists in the process (the benchmark runs one OMPL task per
worker process for that reason).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..scenario import Scenario
from .prune import path_length, slide_along_threats
from .tree import make_edge_check

__all__ = ["OMPL_PLANNERS", "ompl_available", "run_ompl"]

OMPL_PLANNERS = ("RRTstar", "InformedRRTstar", "BITstar")
_seeded = False


def ompl_available() -> bool:
    try:
        import ompl  # noqa: F401
    except ImportError:
        return False
    return True


def run_ompl(scenario: Scenario, planner: str, *, seed: int, budget_s: float,
             formation_aware: bool = False, polish: bool = False) -> dict:
    """One OMPL run: returns ok, length_m (simplified), length_raw_m, first_time_s, time_s,
    iterations (OMPL's iteration count when exposed, else None), min_clearance_m, path.

    ``polish`` (reference runs): the simplified path is then shortened locally by sliding its
    vertices along the threat surfaces (``prune.slide_along_threats``) with the same exact edge
    test at the full limits, until a pass gains < 5 cm (no deadline)."""
    global _seeded
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    if not _seeded:
        ou.RNG.setSeed(int(seed) + 1)      # OMPL refuses seed 0
        _seeded = True
    ac = scenario.aircraft
    buffer = scenario.planning_buffer + (scenario.formation_extent if formation_aware else 0.0)
    w = scenario.world.inflated(buffer)
    edge_ok = make_edge_check(w, ac.climb_gradient, ac.sink_gradient)
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i, v in enumerate(scenario.world.size):
        bounds.setLow(i, 0.0)
        bounds.setHigh(i, float(v))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    class Valid(ob.StateValidityChecker):
        def isValid(self, s) -> bool:
            return w.point_clear_one(s[0], s[1], s[2])

    class Motion(ob.MotionValidator):
        def checkMotion(self, s1, s2, *rest) -> bool:
            return edge_ok(s1[0], s1[1], s1[2], s2[0], s2[1], s2[2])

    valid, motion = Valid(si), Motion(si)
    si.setStateValidityChecker(valid)
    si.setMotionValidator(motion)
    si.setup()
    st, gl = space.allocState(), space.allocState()
    for i in range(3):
        st[i], gl[i] = float(scenario.start[i]), float(scenario.goal[i])
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(st, gl)
    pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    pl = getattr(og, planner)(si)
    pl.setProblemDefinition(pdef)
    pl.setup()
    # First-solution time: RRTstar-style planners hand their solution to the problem definition
    # only when solve() returns, so an exact-solution termination condition never fires mid-run
    # (the old bench's ~1 s "first path"), and ompl 2.x's Python binding takes no intermediate-
    # solution callback. A termination condition that polls the planner's own best cost stops the
    # first solve() at the first path; the second one keeps the same tree for the rest.
    def found() -> bool:
        return math.isfinite(pl.bestCost().value())

    first = None
    t0 = time.perf_counter()
    pl.solve(ob.plannerOrTerminationCondition(ob.timedPlannerTerminationCondition(budget_s),
                                              ob.PlannerTerminationCondition(found)))
    if found():
        first = time.perf_counter() - t0
        left = budget_s - first
        if left > 0:
            pl.solve(ob.timedPlannerTerminationCondition(left))
    t_solve = time.perf_counter() - t0
    if not pdef.hasExactSolution():
        return dict(ok=False, length_m=math.nan, length_raw_m=math.nan, first_time_s=None,
                    time_s=t_solve, iterations=None, min_clearance_m=math.nan, path=None,
                    error=f"no exact solution within {budget_s:g} s")
    path = pdef.getSolutionPath()
    raw = np.array([[path.getState(i)[k] for k in range(3)] for i in range(path.getStateCount())])
    ps = og.PathSimplifier(si)
    ps.simplify(path, max(budget_s - t_solve, 0.1))
    simp = np.array([[path.getState(i)[k] for k in range(3)] for i in range(path.getStateCount())])
    if polish:
        simp = slide_along_threats(simp, edge_ok, w, spacings=_polish_spacings(simp))
    t_all = time.perf_counter() - t0
    clr = float(w.segment_clearance(simp[:-1], simp[1:]).min())
    error = _first_bad_edge(simp, edge_ok, w, ac)
    return dict(ok=not error, length_m=path_length(simp), length_raw_m=path_length(raw),
                first_time_s=first, time_s=t_all, iterations=None, min_clearance_m=clr, path=simp,
                error=error)


def _polish_spacings(path: np.ndarray) -> tuple[float, ...]:
    """Coarse-to-fine vertex spacings scaled to the path (about 16 to 64 vertices)."""
    L = path_length(path)
    return tuple(L / n for n in (16, 32, 64))


def _first_bad_edge(path: np.ndarray, edge_ok, w, ac) -> str:
    """'' when every edge passes our exact directed test, else what the first bad edge breaks."""
    for i in range(len(path) - 1):
        a, b = path[i], path[i + 1]
        if edge_ok(*a, *b):
            continue
        d = b - a
        h = float(np.hypot(d[0], d[1]))
        c = float(w.segment_clearance(a[None], b[None])[0])
        grad = float(d[2]) / h if h > 0 else math.inf
        return (f"edge {i}: clearance {c:.3f} m, gradient {grad:+.4f} (limits +{ac.climb_gradient:.4f}"
                f" / -{ac.sink_gradient:.4f})")
    return ""
