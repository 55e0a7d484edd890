"""`mission-planner bench [SCENARIO ...]`: the planners' benchmark (paper Tables 1 and 4, stage by
stage), optionally side by side with OMPL (``--vs-ompl``), with the paper's improvements switched
off one at a time (``--ablate``), and on generated layouts with the gap to a reference
(``--layouts dense:20,sparse:20``).

A front-end of the campaign engine (``mission_planner.campaign``): every (scenario, planner label,
seed) is one ``plan`` run on its process pool; the tables and JSON come from the runs' rows.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from ..atomic import write_text_atomic
from ..errors import InputError
from ..scenario import bundled_scenarios, load_scenario, resolve_scenario

__all__ = ["register"]

#: Reference budget per OMPL planner and layout when ``--layouts`` is given without ``--reference-s``.
_LAYOUT_REFERENCE_S = 5.0

def _labels(args: argparse.Namespace) -> list[str]:
    from ..planning.bench import split_label
    from ..planning.planner import IMPROVEMENTS, PLANNERS
    from ..planning.sampling import GOAL_BIAS_POLICIES

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    for p in planners:
        try:
            name, _ = split_label(p)
        except ValueError as e:
            raise InputError(str(e), field="--planners") from None
        if name not in PLANNERS:
            raise InputError(f"unknown planner {p!r} (known: {', '.join(PLANNERS)})", field="--planners")
    labels = []
    for p in planners:
        if p in ("improved", "hybrid") and args.goal_bias:
            for pol in args.goal_bias.split(","):
                if pol not in GOAL_BIAS_POLICIES:
                    raise InputError(f"unknown goal-bias policy {pol!r} (known: "
                                     f"{', '.join(GOAL_BIAS_POLICIES)})", field="--goal-bias")
                labels.append(f"{p}[{pol}]")
        else:
            labels.append(p)
    if args.ablate:
        for imp in (x.strip() for x in args.ablate.split(",")):
            if imp == "all":
                labels += [f"improved[no-{i}]" for i in IMPROVEMENTS]
            elif imp in IMPROVEMENTS:
                labels.append(f"improved[no-{imp}]")
            else:
                raise InputError(f"unknown improvement {imp!r} (known: {', '.join(IMPROVEMENTS)}, all)",
                                 field="--ablate")
    return list(dict.fromkeys(labels))


def _scenarios(args: argparse.Namespace, tmp: str) -> tuple[list[str], dict[str, str]]:
    """Scenario files to run and, for generated layouts, scenario name -> layout family."""
    if not args.layouts:
        scen = [str(resolve_scenario(s)) for s in args.scenarios] or [str(p) for p in bundled_scenarios().values()]
        for s in scen:
            load_scenario(s)                                 # bad input fails before any run
        return scen, {}
    from ..layouts import layout_dict, parse_layouts, write_layouts

    try:
        spec = parse_layouts(args.layouts)
    except ValueError as e:
        raise InputError(str(e), field="--layouts") from None
    out = Path(args.layouts_dir) if args.layouts_dir else Path(tmp)
    if not out.is_dir():
        raise InputError("directory does not exist", file=str(out), field="--layouts-dir")
    paths = write_layouts(spec, out, args.layout_seed)
    fam = {layout_dict(f, s)["name"]: f for f, n in spec for s in range(args.layout_seed, args.layout_seed + n)}
    return [str(p) for p in paths] + [str(s) for s in args.scenarios], fam


def _specs(tasks: list, refs: dict, timeout_s: float) -> list:
    """The benchmark's tasks as plan runs of the campaign engine (``refs``: path -> ScenarioRef)."""
    from ..campaign import RunSpec

    return [RunSpec("bench", "plan", refs[t.scenario_path], t.planner, t.seed, budget_s=t.budget_s,
                    iterations=t.iterations, formation_aware=t.formation_aware, timeout_s=timeout_s)
            for t in tasks]


def _run(args: argparse.Namespace) -> int:
    from ..campaign import Campaign, bench_result, file_ref, local_executor, run_campaign
    from ..planning.bench import (Task, format_failures, format_gaps, format_tables, gap_records,
                                  records_json, reference_tasks, summarise)

    labels = _labels(args)
    if args.runs < 1:
        raise InputError("must be >= 1", field="--runs")
    if args.budget_s is not None and args.budget_s <= 0:
        raise InputError("must be > 0", field="--budget-s")
    if not args.timeout_s > 0:
        raise InputError(f"must be > 0, got {args.timeout_s}", field="--timeout-s")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"must be >= 1, got {args.workers}", field="--workers")
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None and out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=str(out_dir), field="--out")
    budget = args.budget_s if (args.budget_s is not None or args.iterations is not None) else 1.0
    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        scen, family_of = _scenarios(args, tmp)
        tasks = [Task(s, lab, seed, budget, args.iterations, args.formation_aware)
                 for s in scen for lab in labels for seed in range(args.runs)]
        ref_s = args.reference_s if args.reference_s else (_LAYOUT_REFERENCE_S if family_of else None)
        if args.vs_ompl or ref_s:
            from ..planning.ompl_ref import OMPL_PLANNERS, ompl_available

            if not ompl_available():
                raise InputError("OMPL is not installed: pip install 'formation-mission[bench]'",
                                 field="--vs-ompl" if args.vs_ompl else "--reference-s")
        ompl_sel = None
        if args.ompl_planners:
            from ..planning.ompl_ref import OMPL_PLANNERS as _known

            ompl_sel = tuple(x.strip() for x in args.ompl_planners.split(",") if x.strip())
            for x in ompl_sel:
                if x not in _known:
                    raise InputError(f"unknown OMPL planner {x!r} (known: {', '.join(_known)})",
                                     field="--ompl-planners")
        if args.vs_ompl:
            tasks += [Task(s, f"ompl:{p}", seed, budget or 1.0, None, args.formation_aware)
                      for s in scen for p in (ompl_sel or OMPL_PLANNERS) for seed in range(args.runs)]
        if ref_s:
            tasks += reference_tasks(scen, ref_s, args.reference_runs, args.formation_aware,
                                     **({"planners": ompl_sel} if ompl_sel else {}))
        # every task is one plan run of the campaign engine (its runner gives an OMPL run a fresh
        # process: OMPL's RNG can only be seeded before its first planner in a process)
        refs = {s: file_ref(Path(s)) for s in dict.fromkeys(scen)}
        specs = _specs(tasks, refs, args.timeout_s)
        workers = args.workers or os.cpu_count() or 1
        ex = local_executor(workers)
        try:
            res = run_campaign(Campaign("bench", "<bench>", specs), out_dir or Path(tmp) / "runs", ex,
                               progress=sys.stderr, label="bench")
        finally:
            ex.shutdown()
    by_id = {r["run_id"]: r for r in res.rows}
    results = [bench_result(by_id[sp.run_id]) for sp in specs if sp.run_id in by_id]
    recs = summarise(results)
    print(f"budget {budget} s" if budget else f"{args.iterations} iterations",
          f"| runs {args.runs} | workers {workers}" + (f" | reference {ref_s:g} s x {args.reference_runs}"
                                                      if ref_s else ""))
    gaps = None
    if family_of:
        gaps = gap_records(results, family_of)
        print(format_gaps(gaps))
        if args.tables:
            print(format_tables(recs))
    else:
        print(format_tables(recs))
    fails = format_failures(results)
    if fails:
        print(fails)
    if args.json:
        d = records_json(recs, results)
        if gaps is not None:
            d["gaps"] = gaps
        write_text_atomic(args.json, json.dumps(d, indent=1))
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark the planners (paper Tables 1 and 4), optionally vs OMPL")
    p.add_argument("scenarios", nargs="*", help="bundled scenario names or TOML files (default: every bundled scenario)")
    p.add_argument("--runs", type=int, default=50, help="seeded runs per scenario and planner")
    p.add_argument("--planners", default="rrt,rrtstar,improved,hybrid",
                   help="comma list; options in brackets, e.g. improved[adaptive], improved[no-prune]")
    p.add_argument("--budget-s", type=float, default=None, help="wall-time budget per run (default 1 s)")
    p.add_argument("--iterations", type=int, default=None, help="iteration budget per run instead")
    p.add_argument("--goal-bias", default=None,
                   help="comma list of goal-bias policies to compare for the improved/hybrid planners")
    p.add_argument("--ablate", default=None,
                   help="also run the improved planner with each listed improvement switched off "
                        "(goal-bias, prune, smooth, or all)")
    p.add_argument("--formation-aware", action="store_true")
    p.add_argument("--vs-ompl", action="store_true", help="also run OMPL RRTstar, InformedRRTstar, BITstar")
    p.add_argument("--reference-s", type=float, default=None,
                   help="also run reference runs (OMPL long runs of this wall budget and the roadmap "
                        "reference of this process-time budget, each polished by sliding) that set the "
                        "'best known' length per scenario")
    p.add_argument("--ompl-planners", default=None,
                   help="comma list of OMPL planners for --vs-ompl and the reference runs "
                        "(default: RRTstar,InformedRRTstar,BITstar and InformedRRTstar,BITstar)")
    p.add_argument("--reference-runs", type=int, default=1, help="seeds per reference planner")
    p.add_argument("--layouts", default=None,
                   help="run on generated layouts instead, e.g. dense:20,sparse:20 (families: sparse, "
                        "dense, corridor, domes); prints the gap to the reference per class")
    p.add_argument("--layout-seed", type=int, default=0, help="first layout seed of each family")
    p.add_argument("--layouts-dir", default=None, help="keep the generated layout TOML files here")
    p.add_argument("--tables", action="store_true", help="with --layouts: also print Tables 1 and 4")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--timeout-s", type=float, default=3600.0,
                   help="wall-clock guard per run; a run past it is recorded as failed (timed out)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="keep the runs in DIR/runs.parquet (a re-run computes only the missing runs)")
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.set_defaults(func=_run)
