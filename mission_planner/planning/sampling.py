"""Goal-bias policies: how often the tree samples the goal instead of a uniform point.

The paper draws ``p0 ~ U(0, 1)`` and samples the goal when ``p <= p0``; read literally per
iteration that is a constant 50 % bias (docs/paper.md, "The RRT family"). Each reading is a named policy so the
benchmark can compare them (``mission-planner bench --goal-bias ...``):

* ``fixed``                 constant probability ``p`` (default 0.1);
* ``uniform-per-run``       ``p0 ~ U(0, 1)`` drawn once per run, then constant;
* ``uniform-per-iteration`` ``p0 ~ U(0, 1)`` drawn every iteration (a 50 % bias in effect);
* ``adaptive``              starts at ``p``; raised after a goal-directed extension that ran free,
                            lowered after one that hit a threat.
"""
from __future__ import annotations

import numpy as np

__all__ = ["GOAL_BIAS_POLICIES", "GoalBias", "make_goal_bias"]

GOAL_BIAS_POLICIES = ("fixed", "uniform-per-run", "uniform-per-iteration", "adaptive")


class GoalBias:
    """A policy: ``want_goal(u)`` decides from a uniform draw ``u``; ``feedback`` adapts it."""

    __slots__ = ("name", "p", "lo", "hi", "_rng", "_per_iter")

    def __init__(self, name: str, rng: np.random.Generator, p: float = 0.1,
                 lo: float = 0.02, hi: float = 0.8) -> None:
        self.name, self._rng, self.lo, self.hi = name, rng, lo, hi
        self._per_iter = name == "uniform-per-iteration"
        self.p = float(rng.random()) if name == "uniform-per-run" else (0.5 if name == "adaptive" else p)

    def want_goal(self, u: float) -> bool:
        """True when this iteration should steer toward the goal (``u`` is a U(0,1) draw)."""
        if self._per_iter:
            return u <= self._rng.random()
        return u <= self.p

    def feedback(self, free: bool) -> None:
        """Adapt after a goal-directed extension: ``free`` if it ran its full length unblocked."""
        if self.name != "adaptive":
            return
        # Multiplicative decrease, additive-toward-ceiling increase: collisions back off fast,
        # free runs return to greedy pursuit gradually.
        self.p = min(self.hi, self.p + 0.25 * (self.hi - self.p)) if free else max(self.lo, 0.5 * self.p)


def make_goal_bias(name: str, rng: np.random.Generator, p: float = 0.1) -> GoalBias:
    """Build a named policy; ``ValueError`` for an unknown name."""
    if name not in GOAL_BIAS_POLICIES:
        raise ValueError(f"unknown goal-bias policy {name!r} (known: {', '.join(GOAL_BIAS_POLICIES)})")
    return GoalBias(name, rng, p)
