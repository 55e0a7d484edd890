"""`mission-planner bench [SCENARIO ...]`: the planners' benchmark (paper Tables 1 and 4), optionally
side by side with OMPL's RRTstar, InformedRRTstar and BITstar (``--vs-ompl``)."""
from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor

from ..atomic import write_text_atomic
from ..errors import InputError
from ..scenario import bundled_scenarios, load_scenario, resolve_scenario

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from ..planning.bench import (ProgressBar, Task, format_failures, format_tables, records_json, run_bench,
                                  summarise)
    from ..planning.planner import PLANNERS
    from ..planning.sampling import GOAL_BIAS_POLICIES

    scen = [str(resolve_scenario(s)) for s in args.scenarios] or [str(p) for p in bundled_scenarios().values()]
    for s in scen:
        load_scenario(s)                                     # bad input fails before any run
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    for p in planners:
        if p not in PLANNERS:
            raise InputError(f"unknown planner {p!r} (known: {', '.join(PLANNERS)})", field="--planners")
    labels = []
    for p in planners:
        if p == "improved" and args.goal_bias:
            for pol in args.goal_bias.split(","):
                if pol not in GOAL_BIAS_POLICIES:
                    raise InputError(f"unknown goal-bias policy {pol!r} (known: "
                                     f"{', '.join(GOAL_BIAS_POLICIES)})", field="--goal-bias")
                labels.append(f"improved[{pol}]")
        else:
            labels.append(p)
    if args.runs < 1:
        raise InputError("must be >= 1", field="--runs")
    if args.budget_s is not None and args.budget_s <= 0:
        raise InputError("must be > 0", field="--budget-s")
    budget = args.budget_s if (args.budget_s is not None or args.iterations is not None) else 1.0
    tasks = [Task(str(s), lab, seed, budget, args.iterations, args.formation_aware)
             for s in scen for lab in labels for seed in range(args.runs)]
    mtpc = None
    if args.vs_ompl:
        from ..planning.ompl_ref import OMPL_PLANNERS, ompl_available

        if not ompl_available():
            raise InputError("OMPL is not installed: pip install 'formation-mission[bench]'", field="--vs-ompl")
        tasks += [Task(str(s), f"ompl:{p}", seed, budget or 1.0, None, args.formation_aware)
                  for s in scen for p in OMPL_PLANNERS for seed in range(args.runs)]
        mtpc = 1     # OMPL's RNG can only be seeded before its first planner in a process
    if args.reference_s:
        from ..planning.bench import reference_tasks
        from ..planning.ompl_ref import ompl_available

        use_ompl = ompl_available()
        tasks += reference_tasks([str(s) for s in scen], args.reference_s, args.reference_runs,
                                 args.formation_aware, ompl=use_ompl)
        mtpc = 1 if use_ompl else mtpc
    bar = ProgressBar(len(tasks))
    workers = args.workers or os.cpu_count() or 1
    with ProcessPoolExecutor(max_workers=workers, max_tasks_per_child=mtpc) as ex:
        results = run_bench(tasks, ex, progress=bar.update)
    recs = summarise(results)
    print(f"budget {budget} s" if budget else f"{args.iterations} iterations", f"| runs {args.runs} | workers {workers}")
    print(format_tables(recs))
    fails = format_failures(results)
    if fails:
        print(fails)
    if args.json:
        write_text_atomic(args.json, json.dumps(records_json(recs, results), indent=1))
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark the planners (paper Tables 1 and 4), optionally vs OMPL")
    p.add_argument("scenarios", nargs="*", help="bundled scenario names or TOML files (default: every bundled scenario)")
    p.add_argument("--runs", type=int, default=50, help="seeded runs per scenario and planner")
    p.add_argument("--planners", default="rrt,rrtstar,improved")
    p.add_argument("--budget-s", type=float, default=None, help="wall-time budget per run (default 1 s)")
    p.add_argument("--iterations", type=int, default=None, help="iteration budget per run instead")
    p.add_argument("--goal-bias", default=None,
                   help="comma list of goal-bias policies to compare for the improved planner")
    p.add_argument("--formation-aware", action="store_true")
    p.add_argument("--vs-ompl", action="store_true", help="also run OMPL RRTstar, InformedRRTstar, BITstar")
    p.add_argument("--reference-s", type=float, default=None,
                   help="also run long reference runs (OMPL with this budget, the improved planner "
                        "without deadlines) that set the 'best known' length per scenario")
    p.add_argument("--reference-runs", type=int, default=2, help="seeds per reference planner")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.set_defaults(func=_run)
