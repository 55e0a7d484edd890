"""The output of a planning run: ``Plan`` (paths, flyable waypoints, metrics) and its JSON form.

Every array is ENU metres in the scenario's local frame (see ``frames``), start first, goal last.
Turning ``waypoints`` + the scenario's home into a MAVLink mission is the mission model's job.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["Plan", "PLAN_FORMAT"]

PLAN_FORMAT = "mission-planner/plan@1"

_ARRAYS = ("raw", "pruned", "smooth", "waypoints")


def _clean(v: Any) -> Any:
    """JSON-safe metrics: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


@dataclass
class Plan:
    """A planned leader path.

    ``raw`` is the tree's path (N, 3); ``pruned`` (M, 3) the path after greedy pruning (and, for
    ``hybrid``, the finishing step; ``rrt``/``rrtstar`` do not prune: ``pruned`` is ``raw``);
    ``smooth`` (K, 3) the dense samples of the smoothed curve (its chords stay within
    ``metrics['curve_eps_m']`` of the curve; for the paper's planners the per-segment cubic
    Bezier of ``pruned`` with ``metrics['bezier_alphas']``, a straight chord where a corner was
    kept); ``waypoints`` (W, 3) the flyable waypoints
    taken from the curve. ``metrics`` keys: first_iterations, first_time_s, time_s, iterations,
    length_raw_m, length_pruned_m, length_smooth_m, length_m (the planner's headline length),
    min_clearance_m (exact, of the smooth polyline to the buffered threats), max_curvature (inf
    where a corner was kept), smoothing_failed_segments (corners kept), bezier_alphas,
    improvements (``improved``: those not ablated), n_waypoints, and more. ``tree_points``/``tree_parent`` (for drawing) are not serialised.
    """

    planner: str
    scenario_name: str
    seed: int
    raw: np.ndarray
    pruned: np.ndarray
    smooth: np.ndarray
    waypoints: np.ndarray
    metrics: dict[str, Any]
    buffer_m: float
    goal_bias: str = ""
    formation_aware: bool = False
    budget_s: float | None = None
    iterations_limit: int | None = None
    tree_points: np.ndarray | None = field(default=None, repr=False, compare=False)
    tree_parent: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def start(self) -> np.ndarray:
        return self.waypoints[0]

    @property
    def goal(self) -> np.ndarray:
        return self.waypoints[-1]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "format": PLAN_FORMAT,
            "planner": self.planner, "scenario": self.scenario_name, "seed": self.seed,
            "buffer_m": self.buffer_m, "goal_bias": self.goal_bias,
            "formation_aware": self.formation_aware, "budget_s": self.budget_s,
            "iterations_limit": self.iterations_limit, "metrics": _clean(self.metrics),
        }
        for k in _ARRAYS:
            d[k] = np.round(np.asarray(getattr(self, k), dtype=float), 4).tolist()
        return d

    def to_json(self) -> str:
        """The Plan as JSON text (metrics with NaN/inf written as null)."""
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<memory>") -> "Plan":
        if not isinstance(d, dict) or d.get("format") != PLAN_FORMAT:
            raise InputError(f"not a plan file (expected format {PLAN_FORMAT!r})", file=source, field="format")
        arrays = {}
        for k in _ARRAYS:
            try:
                a = np.asarray(d[k], dtype=float).reshape(-1, 3)
            except (KeyError, TypeError, ValueError):
                raise InputError("missing or not a list of [x, y, z]", file=source, field=k) from None
            if len(a) < 2 or not np.all(np.isfinite(a)):
                raise InputError("needs at least 2 finite points", file=source, field=k)
            arrays[k] = a
        try:
            return cls(planner=str(d["planner"]), scenario_name=str(d["scenario"]), seed=int(d["seed"]),
                       metrics=dict(d.get("metrics") or {}), buffer_m=float(d["buffer_m"]),
                       goal_bias=str(d.get("goal_bias", "")), formation_aware=bool(d.get("formation_aware", False)),
                       budget_s=d.get("budget_s"), iterations_limit=d.get("iterations_limit"), **arrays)
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"bad or missing field {e}", file=source) from None

    @classmethod
    def from_json(cls, text: str, source: str = "<memory>") -> "Plan":
        """Parse ``to_json`` output; ``InputError`` naming ``source`` on anything else."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON: {e.msg}", file=source, line=e.lineno) from None
        return cls.from_dict(d, source)
