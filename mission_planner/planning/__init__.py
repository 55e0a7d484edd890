"""Leader path planning: the paper's RRT, RRT* and improved RRT*, and our ``hybrid``, on one tree
engine (see ``planner``)."""
from __future__ import annotations

from ..errors import PlanningError
from .plan import Plan
from .planner import DEFAULT_GOAL_BIAS, DEFAULT_PLANNER, IMPROVEMENTS, PAPER_PLANNERS, PLANNERS, plan_path
from .sampling import GOAL_BIAS_POLICIES

__all__ = ["plan_path", "Plan", "PlanningError", "PLANNERS", "PAPER_PLANNERS", "DEFAULT_PLANNER", "IMPROVEMENTS",
           "DEFAULT_GOAL_BIAS", "GOAL_BIAS_POLICIES"]
