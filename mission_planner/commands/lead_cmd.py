"""`mission-planner lead`: the leader's companion process (mission, announcements, replans)."""
from __future__ import annotations

import argparse

__all__ = ["register"]

# see follow_cmd.LOCKSTEP_WAIT_SPEEDUP: waits on a held lock-step clock end after sim_s / 20 wall s
LOCKSTEP_WAIT_SPEEDUP = 20.0


def _run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..lead import LeadConfig, run_lead
    from ..mavlink.signing import read_signing_key
    from ..planning import PLANNERS
    from ..scenario import load_scenario

    sc = load_scenario(args.scenario)
    if args.planner not in PLANNERS:
        raise InputError(f"unknown planner {args.planner!r} (known: {', '.join(PLANNERS)})", field="--planner")
    if args.iterations is not None and args.iterations < 1:
        raise InputError(f"must be >= 1, got {args.iterations}", field="--iterations")
    if args.lead_time_s < 0:
        raise InputError(f"must be >= 0, got {args.lead_time_s}", field="--lead-time-s")
    speedup = args.speedup if args.speedup is not None else (LOCKSTEP_WAIT_SPEEDUP if args.lockstep else 1.0)
    if speedup <= 0:
        raise InputError(f"must be > 0, got {speedup}", field="--speedup")
    iterations = args.iterations if args.iterations is not None else (300 if args.budget_s is None else None)
    cfg = LeadConfig(planner=args.planner, iterations=iterations, budget_s=args.budget_s, seed=args.seed,
                     formation_aware=not args.no_formation_aware,
                     lead_time_s=0.0 if args.lockstep else args.lead_time_s)
    key = read_signing_key(args.signing_key) if args.signing_key else None
    return run_lead(args.connect, sc, sysid=args.sysid, cfg=cfg, lockstep=args.lockstep, speedup=speedup,
                    signing_key=key, max_sim_s=args.max_sim_s)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lead", help="the leader's companion: fly the mission, replan on threat announcements",
                       description="Plans the scenario, uploads and verifies the leader's mission, arms "
                       "and starts it, then listens for threat announcements (docs/threat-announce.md) "
                       "and on each replans from the aircraft's current state and replaces the rest "
                       "of the mission in flight; holds clear of every threat when no path is left. "
                       "Prints a JSON line with the replans at the end; exit 0 when the mission "
                       "completed, 1 when it ended in a hold or --max-sim-s ran out.")
    p.add_argument("--connect", required=True, metavar="URL", help="the leader vehicle (e.g. udpout://127.0.0.1:14550)")
    p.add_argument("--scenario", required=True, metavar="SCENARIO", help="bundled name or TOML file")
    p.add_argument("--sysid", type=int, default=1, help="the leader's system id (1)")
    p.add_argument("--planner", default="improved", help="replanner (improved: fast, deterministic by iterations)")
    p.add_argument("--iterations", type=int, default=None, help="planner budget in tree iterations (300)")
    p.add_argument("--budget-s", type=float, default=None, help="planner budget in wall seconds instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lead-time-s", type=float, default=2.0,
                   help="paced runs: start the new path this many sim-s ahead of the aircraft (2)")
    p.add_argument("--no-formation-aware", action="store_true", help="plain planning buffer for the leader")
    p.add_argument("--lockstep", action="store_true", help="answer sitl-sim --lockstep on the leader's link")
    p.add_argument("--speedup", type=float, default=None, help="sim speed-up, scales wall-clock guards")
    p.add_argument("--max-sim-s", type=float, default=None, help="stop after this many sim-s of mission")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key")
    p.set_defaults(func=_run)
