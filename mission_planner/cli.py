"""`mission-planner` command line: one sub-command module per job.

Each module in ``COMMANDS`` exposes ``register(subparsers)`` which adds its parser and sets
``func`` (taking the parsed args, returning an exit code). User-facing errors are
``MissionPlannerError`` subclasses: printed as one line, exit code from the error, no traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import MissionPlannerError

COMMANDS = [
    "mission_planner.commands.scenario_cmd",
    "mission_planner.commands.plan_cmd",
    "mission_planner.commands.bench_cmd",
    "mission_planner.commands.mission_cmd",
    "mission_planner.commands.formation_cmd",
    "mission_planner.commands.follow_cmd",
    "mission_planner.commands.demo_cmd",
    "mission_planner.commands.campaign_cmd",
    "mission_planner.commands.lead_cmd",
    "mission_planner.commands.threat_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mission-planner", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser




#: options whose value is a comma-separated vector that may start with a minus sign
VECTOR_OPTIONS = ("--offset", "--center-m")


def attach_negative_values(argv: list[str], options: tuple[str, ...] = VECTOR_OPTIONS) -> list[str]:
    """``--offset -150,-150,-150`` -> ``--offset=-150,...``: argparse would read the value as an
    option (it only accepts a single negative number as a value)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in options and i + 1 < len(argv) and argv[i + 1][:1] == "-" and argv[i + 1][1:2].isdigit():
            out.append(f"{a}={argv[i + 1]}")
            i += 2
        else:
            out.append(a)
            i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(attach_negative_values(sys.argv[1:] if argv is None else list(argv)))
    try:
        return int(args.func(args) or 0)
    except MissionPlannerError as err:
        print(f"mission-planner {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"mission-planner {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
