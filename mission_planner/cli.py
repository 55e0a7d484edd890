"""`mission-planner` command line: one sub-command module per job.

Each module in ``COMMANDS`` exposes ``register(subparsers)`` which adds its parser and sets
``func`` (taking the parsed args, returning an exit code). User-facing errors are
``MissionPlannerError`` subclasses: printed as one line, exit code from the error, no traceback.
"""
from __future__ import annotations

import argparse
import importlib
import os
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


#: the module of each sub-command: running one imports that module alone (the planner with
#: scipy, registered by `plan` and `bench`, costs a process ~0.4 CPU-s it may not need)
COMMAND_MODULES = {
    "scenario": "mission_planner.commands.scenario_cmd", "plan": "mission_planner.commands.plan_cmd",
    "bench": "mission_planner.commands.bench_cmd", "upload": "mission_planner.commands.mission_cmd",
    "download": "mission_planner.commands.mission_cmd", "regen-missions": "mission_planner.commands.mission_cmd",
    "formation": "mission_planner.commands.formation_cmd", "follow": "mission_planner.commands.follow_cmd",
    "demo": "mission_planner.commands.demo_cmd", "campaign": "mission_planner.commands.campaign_cmd",
    "lead": "mission_planner.commands.lead_cmd", "threat": "mission_planner.commands.threat_cmd",
}


def build_parser(modules: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser with the sub-commands of ``modules`` (default: every one in ``COMMANDS``)."""
    parser = argparse.ArgumentParser(prog="mission-planner", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS if modules is None else modules:
        importlib.import_module(name).register(sub)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The sub-command's name: the first argument, if it is one (options come after it)."""
    return argv[0] if argv and argv[0] in COMMAND_MODULES else None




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


#: commands whose process leaves without tearing its interpreter down once they are done (as a
#: program, ``main()`` without arguments): the demo's teardown (numpy, pymavlink's dialects, the
#: simulator's and follower's modules it forked its children from, the tracks) cost ~0.1 CPU-s
#: after everything was written, files closed and children reaped
QUICK_EXIT_COMMANDS = ("demo",)


def main(argv: list[str] | None = None) -> int:
    program = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    # a known command: its own module's parser only (the full one for the top-level help and
    # for anything else, so that argparse's own errors and listings stay as they are)
    name = _command_of(argv)
    parser = build_parser(None if name is None else [COMMAND_MODULES[name]])
    args = parser.parse_args(attach_negative_values(argv))
    try:
        code = int(args.func(args) or 0)
    except MissionPlannerError as err:
        print(f"mission-planner {args.command}: error: {err}", file=sys.stderr)
        code = err.exit_code
    except KeyboardInterrupt:
        print(f"mission-planner {args.command}: interrupted", file=sys.stderr)
        code = 130
    if program and name in QUICK_EXIT_COMMANDS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
