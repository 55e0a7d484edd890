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
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mission-planner", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser




def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
