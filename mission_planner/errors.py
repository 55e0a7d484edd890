"""Errors that reach the user: each carries the exit code the CLI returns.

Exit codes (documented in the README):
  2  bad input (file, field or argument)      -> InputError
  3  planning failed within the budget        -> PlanningError
  4  no vehicle / link timeout                -> LinkError
  5  the vehicle rejected or lost something   -> VehicleError
"""
from __future__ import annotations


class MissionPlannerError(Exception):
    """Base of all user-facing errors; ``str(err)`` is one line for the terminal."""

    exit_code = 1


class InputError(MissionPlannerError):
    """Bad input: names the file, the field (or line) and what is wrong."""

    exit_code = 2

    def __init__(self, message: str, file: str | None = None, field: str | None = None,
                 line: int | None = None) -> None:
        self.message, self.file, self.field, self.line = message, file, field, line
        where = []
        if file is not None:
            where.append(f"{file}:{line}" if line is not None else str(file))
        if field is not None:
            where.append(field)
        super().__init__(": ".join(where + [message]))


class PlanningError(MissionPlannerError):
    """No feasible path within the budget."""

    exit_code = 3


class LinkError(MissionPlannerError):
    """No vehicle answered, or the link timed out."""

    exit_code = 4


class VehicleError(MissionPlannerError):
    """The vehicle answered but refused (MISSION_ACK error, command denied, verify mismatch)."""

    exit_code = 5
