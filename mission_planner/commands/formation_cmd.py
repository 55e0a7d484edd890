"""`mission-planner formation SCENARIO ...`: the offline formation study (paper Tables 3 and 4).

A front-end of the campaign engine (``mission_planner.campaign``): every (scenario, planner,
seed) is one formation run on its process pool. The leader flies planned paths (one per seed); the followers fly them as rigid offset copies
("APF off") and with the APF through sitl_sim's point-mass model ("APF on"). Prints Table 3
(and Table 4 with several planners), writes the records as JSON and draws the first seed's
tracks and forces.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from ..apf import THREAT_LAWS, ApfParams
from ..atomic import write_text_atomic
from ..errors import InputError, PlanningError
from ..scenario import load_scenario

__all__ = ["register"]


def _figure_paths(out: str, name: str, several: bool) -> tuple[Path, Path]:
    p = Path(out)
    stem = f"{p.stem}-{name}" if several else p.stem
    return p.with_name(f"{stem}{p.suffix or '.png'}"), p.with_name(f"{stem}-forces{p.suffix or '.png'}")


def _draw(run, sc, tracks_png: Path, forces_png: Path, params) -> None:
    from ..plot import ForceSeries, Line, draw_forces, draw_world, save_figure

    s = run.series
    lines = [Line(s["leader"], "leader", color="k", width=2.0)]
    colors = ["tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink"]
    for i in range(s["on"].shape[1]):
        c = colors[i % len(colors)]
        lines.append(Line(s["off"][:, i], f"follower {i + 1} APF off (rigid copy)", color=c,
                          width=1.0, style="--", alpha=0.8))
        lines.append(Line(s["on"][:, i], f"follower {i + 1} APF on", color=c, width=1.5))
    title = (f"{sc.name}: {run.planner} seed {run.seed} | min threat distance APF on "
             f"{run.on['min_threat_distance_m']:.0f} m, off {run.off['min_threat_distance_m']:.0f} m")
    save_figure(draw_world(sc.world, lines, points={"start": sc.start, "goal": sc.goal}, title=title),
                tracks_png)
    names = ("formation", "leader", "neighbours", "threat")
    series = [ForceSeries(f"follower {i + 1} (slot {np.round(s['offsets'][i]).astype(int).tolist()})",
                          s["t"], {f"F_{nm}": s["forces"][:, i, k] for k, nm in enumerate(names)},
                          s["near_on"][:, i], s["slot_error"][:, i])
              for i in range(s["on"].shape[1])]
    save_figure(draw_forces(series, shell_m=params.delta_r_m, floor_m=200.0,
                            title=f"{sc.name}: APF forces, {run.planner} seed {run.seed}"), forces_png)


def _apf_params(law: str, settings: list[str]):
    """ApfParams from ``--threat-law`` and ``--set name=value`` overrides (InputError on bad ones)."""
    from ..apf import ApfParams

    known = {f.name: f for f in fields(ApfParams)}
    values: dict = {"threat_law": law}
    for item in settings:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise InputError(f"expected NAME=VALUE with NAME one of {', '.join(known)}, got {item!r}",
                             field="--set")
        default = getattr(ApfParams(), name)
        try:
            if isinstance(default, bool):
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(raw)
                values[name] = raw.lower() in ("true", "1")
            elif isinstance(default, str):
                values[name] = raw
            elif isinstance(default, int):
                values[name] = int(raw)
            else:
                values[name] = None if raw.lower() == "none" else float(raw)
        except ValueError:
            raise InputError(f"{name}: not a valid value {raw!r}", field="--set") from None
    try:
        return ApfParams(**values)
    except ValueError as e:
        raise InputError(str(e), field="--set") from None


def _leader_defaults(args: argparse.Namespace) -> None:
    """The leader path's defaults: the default law flies the demo's (formation-aware, hybrid
    planner, buffer grown by every slot); the paper's law (its Table 3) the paper's own."""
    if args.formation_aware is None:
        args.formation_aware = args.threat_law != "paper"
    if args.planners is None:
        args.planners = "hybrid" if args.formation_aware else "improved"


def _run(args: argparse.Namespace) -> int:
    import tempfile

    from ..campaign import (Campaign, RunSpec, file_ref, formation_result, formation_run, local_executor,
                            run_campaign, scenario_of, scenario_ref)
    from ..formation import StudyConfig, random_layout, summarise, table3, table4
    from ..planning import PLANNERS

    scs = [load_scenario(s) for s in args.scenarios]          # bad input fails before any run
    _leader_defaults(args)
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    for p in planners:
        if p not in PLANNERS:
            raise InputError(f"unknown planner {p!r} (known: {', '.join(PLANNERS)})", field="--planners")
    if not planners:
        raise InputError("needs at least one planner", field="--planners")
    if args.runs < 1:
        raise InputError(f"must be >= 1, got {args.runs}", field="--runs")
    if args.followers is not None and args.followers < 1:
        raise InputError(f"must be >= 1, got {args.followers}", field="--followers")
    if args.random_layouts < 0:
        raise InputError(f"must be >= 0, got {args.random_layouts}", field="--random-layouts")
    if args.iterations is not None and args.iterations < 1:
        raise InputError(f"must be >= 1, got {args.iterations}", field="--iterations")
    if not args.timeout_s > 0:
        raise InputError(f"must be > 0, got {args.timeout_s}", field="--timeout-s")
    if args.budget_s is not None and not args.budget_s > 0:
        raise InputError(f"must be > 0, got {args.budget_s}", field="--budget-s")
    params = _apf_params(args.threat_law, args.set)
    config = StudyConfig(followers=args.followers or 0, formation_aware=args.formation_aware)
    # one run per (scenario, planner, seed) on the campaign engine
    refs = [file_ref(Path(s)) for s in args.scenarios]
    refs += [scenario_ref(random_layout(scs[0], 1000 + k), f"random_layout:{scs[0].name}:{1000 + k}")
             for k in range(args.random_layouts)]
    defaults = asdict(type(params)())
    apf = tuple(sorted((k, v) for k, v in asdict(params).items() if k != "threat_law" and v != defaults[k]))
    budget = args.budget_s if (args.budget_s is not None or args.iterations is not None) else 1.0
    specs = [RunSpec("formation", "formation", ref, pl, args.seed + i, budget_s=budget,
                     iterations=args.iterations, law=params.threat_law,
                     followers=args.followers or ref.slots, apf=apf, timeout_s=args.timeout_s,
                     formation_aware=args.formation_aware)
             for ref in refs for pl in planners for i in range(args.runs)]
    workers = args.workers or os.cpu_count() or 1
    ex = local_executor(workers)
    with tempfile.TemporaryDirectory(prefix="formation-") as tmp:
        try:
            res = run_campaign(Campaign("formation", "<formation>", specs), args.out or tmp, ex,
                               progress=sys.stderr, label="formation")
        finally:
            ex.shutdown()
    records, failed = [], 0
    for ref in refs:
        for pl in planners:
            rows = [r for r in res.rows if r["scenario"] == ref.name and r["planner"] == pl]
            ok = sorted((formation_result(r) for r in rows if r["status"] == "ok"), key=lambda r: r.seed)
            failed += len(rows) - len(ok)
            for r in rows:
                if r["status"] != "ok":
                    print(f"{ref.name} {pl} seed {r['seed']}: {r['status']}: {r['error']}", file=sys.stderr)
            if not ok:
                raise PlanningError(f"{ref.name}: no successful run of {pl} in {args.runs} run(s) (see above)")
            rec = summarise(ok)
            rec["followers"] = args.followers or ref.slots
            rec["failed_runs"] = len(rows) - len(ok)
            records.append(rec)
    changed = ", ".join(args.set)
    print(f"formation study | runs {args.runs} per scenario and planner | threat law {params.threat_law}"
          f"{' | formation-aware leader' if args.formation_aware else ''}"
          f"{' | ' + changed if changed else ''} | workers {workers}")
    print(table3(records))
    if len(planners) > 1:
        print()
        print(table4(records, planners))
    if failed:
        print(f"{failed} run(s) had no leader path (planning failed) and are not counted")
    if args.json:
        doc = {"records": records, "params": asdict(params),
               "config": {f.name: getattr(config, f.name) for f in fields(config)}}
        write_text_atomic(args.json, json.dumps(doc, indent=1))
        print(f"wrote {args.json}")
    if args.output:
        several = len(refs) > 1
        ok_ids = {r["run_id"] for r in res.rows if r["status"] == "ok"}
        for ref in refs:
            first = next((sp for sp in specs if sp.scenario.name == ref.name and sp.planner == planners[0]
                          and sp.run_id in ok_ids), None)
            if first is None:
                continue
            # the first seed flown again with its time series (the table keeps only metrics)
            run, _ = formation_run(first, record=True)
            tracks, forces = _figure_paths(args.output, ref.name, several)
            _draw(run, scenario_of(ref), tracks, forces, params)
            print(f"wrote {tracks} and {forces}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("formation", help="offline formation study: APF off vs on (paper Tables 3 and 4)")
    p.add_argument("scenarios", nargs="+", metavar="SCENARIO",
                   help="bundled scenario name(s) (see `scenario list`) or TOML file(s)")
    p.add_argument("--followers", type=int, default=None,
                   help="followers per formation (default: the scenario's offsets; extra slots are "
                        "mirrored/echeloned)")
    p.add_argument("--runs", type=int, default=20, help="leader paths (planner seeds) per scenario")
    p.add_argument("--planners", default=None,
                   help="comma list of planners (several: also print Table 4; default: hybrid for a "
                        "formation-aware leader, as the demo plans, else the paper's improved)")
    p.add_argument("--threat-law", choices=THREAT_LAWS, default=ApfParams().threat_law,
                   help="the threat term: 'cbf' safety filter, 'smooth' shell, 'paper' on/off shell "
                        "(Table 3 of the paper; default %(default)s)")
    p.add_argument("--formation-aware", action=argparse.BooleanOptionalAction, default=None,
                   help="plan the leader as the demo does: in the formation's envelope, with the "
                        "buffer grown by every flown slot (default: on, except with --threat-law "
                        "paper: the paper's leader paths, for its Table 3)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override an ApfParams field (repeatable), e.g. --set v_threat_mps=10")
    p.add_argument("--seed", type=int, default=0, help="first planner seed")
    p.add_argument("--random-layouts", type=int, default=0,
                   help="also fly K random threat layouts in the first scenario's box")
    p.add_argument("--budget-s", type=float, default=None, help="planner wall budget per run (default 1 s)")
    p.add_argument("--iterations", type=int, default=None,
                   help="planner iteration budget instead (a run's result then depends on its seed only)")
    p.add_argument("--timeout-s", type=float, default=3600.0,
                   help="wall-clock guard per run; a run past it is recorded as timed out (3600)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="keep the runs in DIR/runs.parquet (a re-run computes only the missing runs)")
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.add_argument("-o", "--output", default=None,
                   help="PNG of the first seed's tracks (and NAME-forces.png beside it)")
    p.set_defaults(func=_run)
