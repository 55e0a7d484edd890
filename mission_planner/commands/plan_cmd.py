"""`mission-planner plan SCENARIO -o OUT`: plan the leader's path; OUT's extension picks the format.

Writers live in ``WRITERS`` (extension -> function(plan, scenario, path)): ``.json`` and ``.png``
here, the mission formats from ``mission_files.PLAN_WRITERS``. Every writer writes atomically,
and nothing is written when planning fails (exit 3) or the input is bad (exit 2).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from ..atomic import write_text_atomic
from ..errors import InputError
from ..mission_files import PLAN_WRITERS
from ..scenario import Scenario, load_scenario

__all__ = ["register", "WRITERS", "write_plan"]

Writer = Callable[["object", Scenario, Path], None]


def _write_json(plan, scenario: Scenario, path: Path) -> None:
    write_text_atomic(path, plan.to_json() + "\n")


def _write_png(plan, scenario: Scenario, path: Path) -> None:
    from ..plot import Line, add_tree, draw_world, save_figure

    m = plan.metrics
    lines = [Line(plan.raw, f"raw {m['length_raw_m']:.0f} m", color="tab:orange", width=1.0, style="--")]
    if len(plan.smooth) != len(plan.raw) or not (plan.smooth == plan.raw).all():
        lines += [Line(plan.pruned, f"pruned {m['length_pruned_m']:.0f} m", color="tab:green", width=1.0),
                  Line(plan.smooth, f"smoothed {m['length_smooth_m']:.0f} m", color="tab:blue", width=2.0)]
    fig = draw_world(scenario.world.inflated(plan.buffer_m), lines,
                     points={"start": scenario.start, "goal": scenario.goal},
                     title=f"{scenario.name}: {plan.planner} seed {plan.seed} - {m['length_m']:.0f} m, "
                           f"min clearance {m['min_clearance_m']:.1f} m, {m['n_waypoints']} waypoints")
    if plan.tree_points is not None and plan.tree_parent is not None:
        add_tree(fig, plan.tree_points, plan.tree_parent)
    save_figure(fig, path)


WRITERS: dict[str, Writer] = {".json": _write_json, ".png": _write_png, **PLAN_WRITERS}


def write_plan(plan, scenario: Scenario, path: str | Path) -> None:
    """Write ``plan`` in the format ``path``'s extension names."""
    path = Path(path)
    WRITERS[path.suffix.lower()](plan, scenario, path)


def _run(args: argparse.Namespace) -> int:
    from ..planning import plan_path

    outs = [Path(o) for o in args.output]
    for o in outs:
        if o.suffix.lower() not in WRITERS:
            raise InputError(f"unknown output format {o.suffix or '(none)'!r} (known: "
                             f"{', '.join(sorted(WRITERS))})", file=str(o), field="-o")
        if not o.parent.is_dir():
            raise InputError("output directory does not exist", file=str(o), field="-o")
    if args.budget_s is not None and args.budget_s <= 0:
        raise InputError("must be > 0", field="--budget-s")
    if args.iterations is not None and args.iterations < 1:
        raise InputError("must be >= 1", field="--iterations")
    sc = load_scenario(args.scenario)
    progress = None
    if (args.budget_s or 0) >= 2.0 or (args.iterations or 0) >= 20000:
        def progress(f: float) -> None:
            sys.stderr.write(f"\rplanning {100 * f:5.1f} %")
            if f >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
    kw = {"goal_bias": args.goal_bias} if args.goal_bias else {}
    if args.ablate:
        from ..planning.planner import IMPROVEMENTS

        if args.planner != "improved":
            raise InputError("applies to --planner improved only", field="--ablate")
        kw["ablate"] = tuple(x.strip() for x in args.ablate.split(",") if x.strip())
        for x in kw["ablate"]:
            if x not in IMPROVEMENTS:
                raise InputError(f"unknown improvement {x!r} (known: {', '.join(IMPROVEMENTS)})",
                                 field="--ablate")
    plan = plan_path(sc, args.planner, seed=args.seed, budget_s=args.budget_s, iterations=args.iterations,
                     formation_aware=args.formation_aware, progress=progress, **kw)
    m = plan.metrics
    print(f"{sc.name}: {plan.planner} seed {plan.seed}: length {m['length_m']:.0f} m "
          f"(raw {m['length_raw_m']:.0f}, pruned {m['length_pruned_m']:.0f}, smooth {m['length_smooth_m']:.0f}), "
          f"first path after {m['first_iterations']} iterations / {1e3 * m['first_time_s']:.1f} ms, "
          f"{m['iterations']} iterations in {m['time_s']:.2f} s, min clearance {m['min_clearance_m']:.1f} m, "
          f"max curvature {m['max_curvature']:.5f} 1/m, {m['n_waypoints']} waypoints")
    for o in outs:
        write_plan(plan, sc, o)
        print(f"wrote {o}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from ..planning.planner import DEFAULT_PLANNER, PLANNERS
    from ..planning.sampling import GOAL_BIAS_POLICIES

    p = sub.add_parser("plan", help="plan the leader's path (hybrid; the paper's improved RRT*, RRT*, RRT)")
    p.add_argument("scenario", help="bundled scenario name (see `scenario list`) or TOML file")
    p.add_argument("--planner", choices=PLANNERS, default=DEFAULT_PLANNER,
                   help="hybrid (ours, default) or the paper's improved, rrtstar, rrt")
    p.add_argument("--seed", type=int, default=0)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--budget-s", type=float, default=None, help="wall-time budget (default 1 s)")
    g.add_argument("--iterations", type=int, default=None, help="iteration budget (deterministic)")
    p.add_argument("--goal-bias", choices=GOAL_BIAS_POLICIES, default=None)
    p.add_argument("--ablate", default=None,
                   help="improved only: comma list of the paper's improvements to switch off "
                        "(goal-bias, prune, smooth)")
    p.add_argument("--formation-aware", action="store_true",
                   help="widen the buffer by the formation's extent (largest follower offset)")
    p.add_argument("-o", "--output", action="append", required=True,
                   help="output file; extension picks the format (.json, .png, .waypoints, .plan); repeatable")
    p.set_defaults(func=_run)
