"""Leader path planning: RRT, RRT* and the improved RRT* on one tree engine (see ``planner``)."""
from __future__ import annotations

from ..errors import PlanningError
from .plan import Plan
from .planner import DEFAULT_GOAL_BIAS, PLANNERS, plan_path
from .sampling import GOAL_BIAS_POLICIES

__all__ = ["plan_path", "Plan", "PlanningError", "PLANNERS", "DEFAULT_GOAL_BIAS", "GOAL_BIAS_POLICIES"]
