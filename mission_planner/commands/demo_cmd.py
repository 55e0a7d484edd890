"""`mission-planner demo`: SITL + planner + upload + leader + followers + report, in one command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..apf import THREAT_LAWS, ApfParams
from ..scenario import DEFAULT_SCENARIO

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from ..demo import DemoConfig, Timeline, format_timeline, run_demo, summary_table

    from ..errors import InputError

    if not args.realtime and (args.speedup is not None or args.budget_s is not None):
        raise InputError("--speedup and --budget-s pace the wall clock: they need --realtime",
                         field="--speedup" if args.speedup is not None else "--budget-s")
    cfg = DemoConfig(scenario=args.scenario, followers=args.followers,
                     speedup=20.0 if args.speedup is None else args.speedup, realtime=args.realtime,
                     iterations=args.iterations, budget_s=1.0 if args.budget_s is None else args.budget_s,
                     planner=args.planner, seed=args.seed, out=Path(args.out),
                     flavour=args.flavour, base_port=args.base_port,
                     formation_aware=not args.no_formation_aware, rate_hz=args.rate,
                     signing_key=Path(args.signing_key) if args.signing_key else None,
                     draw=not args.no_plots, form_up=args.form_up,
                     form_up_timeout_s=args.form_up_timeout, threat_law=args.threat_law,
                     fork=not args.no_fork)
    tl = Timeline()
    report = run_demo(cfg, timeline=tl)
    print(summary_table(report))
    pngs = "tracks.png, forces.png, " if cfg.draw else ""   # --no-plots draws none
    print(f"wrote {cfg.out}/report.json, {pngs}tracks.kml, mission.plan")
    if args.timeline:
        tl.mark("demo: report.json written, summary printed")
        print(format_timeline(tl.rows()), file=sys.stderr, flush=True)
    ok = report["mission_completed"] and report["threat_entries"] == 0
    return 0 if ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole loop on the bundled SITL and write a report",
                       description="Starts sitl-sim with 1 + N aircraft, plans the leader's path, "
                       "uploads and verifies the mission, flies the leader in AUTO with one "
                       "`follow` process per follower, and writes report.json, tracks.png, "
                       "forces.png, tracks.kml and mission.plan to --out.")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"bundled scenario name (see `scenario list`) or TOML file ({DEFAULT_SCENARIO})")
    p.add_argument("--followers", type=int, default=1)
    p.add_argument("--realtime", action="store_true",
                   help="pace the simulation by the wall clock at --speedup (to watch it in a ground "
                        "station); default: lock-step, as fast as the followers compute, same report every run")
    p.add_argument("--speedup", type=float, default=None,
                   help="with --realtime: sim seconds per wall second (20: 2 cores keep 3 followers at "
                        "10 Hz sim-time ticks with margin)")
    p.add_argument("--planner", choices=("hybrid", "improved", "rrtstar", "rrt"), default="hybrid")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--iterations", type=int, default=300,
                   help="planning budget in tree iterations (300; deterministic for a seed)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="with --realtime: planning budget in wall seconds instead (1)")
    p.add_argument("--out", default="demo-out", metavar="DIR")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4",
                   help="autopilot flavour of the SITL aircraft and the followers' output profile")
    p.add_argument("--base-port", type=int, default=14660, help="UDP port of the leader (14660)")
    p.add_argument("--rate", type=float, default=10.0, help="follower ticks per sim second (10)")
    p.add_argument("--no-formation-aware", action="store_true",
                   help="plan with the bare buffer (the paper's setting)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key for every link")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-fork", action="store_true",
                   help="start every child as a fresh interpreter (each imports its own modules) and plan in "
                        "this process, instead of forking them from it (the default where it is safe)")
    p.add_argument("--timeline", action="store_true",
                   help="print the run's wall-clock timeline at the end (stderr): every process's start, "
                        "imports, the plan, the launch, the flight, the stop (report.json has it as "
                        "timing.timeline)")
    fu = p.add_mutually_exclusive_group()
    fu.add_argument("--form-up", dest="form_up", action="store_true", default=True,
                    help="(the default) orbit outside every threat's influence shell before the defended "
                         "area until every follower holds its slot (or --form-up-timeout sim-s), then go on")
    fu.add_argument("--no-form-up", dest="form_up", action="store_false",
                    help="no form-up: the leader flies the path at once, the followers join on the way")
    p.add_argument("--form-up-timeout", type=float, default=600.0, metavar="S",
                   help="sim seconds in the form-up orbit before going on without the missing (600)")
    p.add_argument("--threat-law", choices=THREAT_LAWS, default=ApfParams().threat_law,
                   help="the followers' APF threat term (default %(default)s; 'paper': the paper's on/off shell)")
    p.set_defaults(func=_run)
