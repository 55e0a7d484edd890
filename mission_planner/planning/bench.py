"""The planners' benchmark: many seeded runs per (scenario, planner), in parallel, as tables + JSON.

Tables are shaped like the paper's Table 1 (mean path length per scenario, reduction vs RRT* and
vs RRT), once per stage -- raw tree path, pruned, smoothed -- so every column compares the same
stage of every planner, and Table 4 (per planner: length, iterations and time to the first feasible path, success
rate, minimum threat distance). ``run_task`` is one run; the campaign engine
(``mission_planner.campaign``, a ``plan`` run) executes them on a pool or a cluster. JSON: one record per (scenario, planner) with the
contract keys ``scenario, planner, runs, success_rate, mean_length_m, std_length_m,
mean_first_iterations, mean_first_time_s, mean_time_s, min_clearance_m`` (plus medians and the
per-stage means). "Best known" lengths come only from reference runs (``ref:`` labels), never from
the planners under test. On generated layouts (``layouts``) ``gap_records`` gives the gap
distribution to the reference per layout class.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Task", "RunResult", "run_task", "summarise", "format_tables", "format_failures",
           "reference_tasks", "split_label", "best_known", "gap_records", "format_gaps"]


@dataclass(frozen=True)
class Task:
    """One run. ``planner`` is a label: ``rrt``, ``rrtstar``, ``improved``, ``hybrid``, with options
    in brackets (``improved[adaptive]`` a goal-bias policy, ``improved[no-prune]`` an ablation,
    comma-separated), ``ompl:BITstar``; ``ref:`` prefixes a reference run."""

    scenario_path: str
    planner: str
    seed: int
    budget_s: float | None
    iterations: int | None
    formation_aware: bool = False


@dataclass
class RunResult:
    scenario: str
    planner: str
    seed: int
    ok: bool
    length_m: float
    first_iterations: float | None
    first_time_s: float | None
    time_s: float
    iterations: float | None
    min_clearance_m: float
    max_curvature: float | None
    error: str = ""
    length_raw_m: float = math.nan
    length_pruned_m: float = math.nan
    length_smooth_m: float = math.nan
    kept_corners: int | None = None
    first_cpu_s: float | None = None


#: Label prefix of the reference runs (long budgets) that only feed the "best known" lengths.
REF_PREFIX = "ref:"
#: OMPL planners of the reference runs.
REF_OMPL = ("InformedRRTstar", "BITstar")


def reference_tasks(scenarios: list[str], budget_s: float, runs: int,
                    formation_aware: bool = False, planners: tuple[str, ...] = REF_OMPL,
                    roadmap: bool = True) -> list[Task]:
    """Long runs that set the best known length per scenario, apart from the planners under test.

    With ``roadmap`` (default) also ``ref:roadmap`` runs (``reference.run_reference``: a roadmap
    over the box and the threat shells, Dijkstra, the same polish), which find the narrow
    passages that OMPL's trees miss within the budget.

    ``ref:ompl:InformedRRTstar`` and ``ref:ompl:BITstar`` with ``budget_s`` each, same buffered
    threats, same exact directed edge test (clearance and climb/sink gradient) as the motion
    validator; OMPL's simplified path is then shortened locally by sliding its vertices along the
    threat surfaces (``prune.slide_along_threats``, every edge re-checked exactly at the full
    limits). A polyline without the curvature limit: it bounds a flyable curve's length from
    below rather than competing with it.
    """
    tasks = [Task(s, f"{REF_PREFIX}ompl:{p}", seed, budget_s, None, formation_aware)
             for s in scenarios for p in planners for seed in range(runs)]
    if roadmap:
        from .reference import REFERENCE_NAME

        tasks += [Task(s, f"{REF_PREFIX}{REFERENCE_NAME}", seed, budget_s, None, formation_aware)
                  for s in scenarios for seed in range(runs)]
    return tasks


def split_label(label: str) -> tuple[str, dict]:
    """``improved[adaptive,no-prune]`` -> ("improved", {"goal_bias": "adaptive", "ablate": ("prune",)})."""
    from .planner import IMPROVEMENTS
    from .sampling import GOAL_BIAS_POLICIES

    if "[" not in label or not label.endswith("]"):
        return label, {}
    name, opts = label[:-1].split("[", 1)
    kw: dict = {}
    ablate = []
    for o in filter(None, (x.strip() for x in opts.split(","))):
        if o in GOAL_BIAS_POLICIES:
            kw["goal_bias"] = o
        elif o.startswith("no-") and o[3:] in IMPROVEMENTS:
            ablate.append(o[3:])
        else:
            raise ValueError(f"unknown planner option {o!r} in {label!r} (goal-bias policies "
                             f"{', '.join(GOAL_BIAS_POLICIES)}; no-{'/no-'.join(IMPROVEMENTS)})")
    if ablate:
        kw["ablate"] = tuple(ablate)
    return name, kw


def _run_ompl_task(task: Task, sc, label: str, reference: bool) -> RunResult:
    from .ompl_ref import run_ompl

    r = run_ompl(sc, label[5:], seed=task.seed, budget_s=task.budget_s or 1.0,
                 formation_aware=task.formation_aware, polish=reference)
    return RunResult(sc.name, task.planner, task.seed, r["ok"], r["length_m"], None,
                     r["first_time_s"], r["time_s"], None, r["min_clearance_m"], None,
                     r.get("error", ""), r["length_raw_m"], r["length_m"], r["length_m"])


def run_task(task: Task) -> RunResult:
    """Run one task (top level so a process pool can pickle it)."""
    from ..errors import PlanningError
    from ..scenario import load_scenario

    sc = load_scenario(task.scenario_path)
    reference = task.planner.startswith(REF_PREFIX)
    label = task.planner[len(REF_PREFIX):] if reference else task.planner
    if label.startswith("ompl:"):
        return _run_ompl_task(task, sc, label, reference)
    if reference:
        from .reference import REFERENCE_NAME, run_reference

        if label != REFERENCE_NAME:
            raise ValueError(f"unknown reference {label!r} (known: ompl:NAME, {REFERENCE_NAME})")
        r = run_reference(sc, seed=task.seed, budget_s=task.budget_s or 5.0,
                          formation_aware=task.formation_aware)
        return RunResult(sc.name, task.planner, task.seed, r["ok"], r["length_m"], None,
                         r["first_time_s"], r["time_s"], r["iterations"], r["min_clearance_m"], None,
                         r.get("error", ""), r["length_raw_m"], r["length_m"], r["length_m"])
    from . import plan_path

    name, kw = split_label(label)
    try:
        p = plan_path(sc, name, seed=task.seed, budget_s=task.budget_s, iterations=task.iterations,
                      formation_aware=task.formation_aware, **kw)
    except PlanningError as e:
        return RunResult(sc.name, task.planner, task.seed, False, math.nan, None, None,
                         task.budget_s or math.nan, None, math.nan, None, str(e))
    m = p.metrics
    error = ""
    if not m["min_clearance_m"] > 0:
        error = f"returned path not clear (min clearance {m['min_clearance_m']:.3f} m)"
    # The hybrid promises a flyable curve; the paper's planners keep a corner where the Bezier
    # fails (counted in kept_corners, not a failure).
    elif name == "hybrid" and m["smoothing_failed_segments"]:
        error = f"{m['smoothing_failed_segments']} unsmoothable segment(s)"
    elif name == "hybrid" and m["max_curvature"] > sc.aircraft.kappa_max:
        error = f"curvature {m['max_curvature']:.5f} above kappa_max"
    return RunResult(sc.name, task.planner, task.seed, not error, m["length_m"], m["first_iterations"],
                     m["first_time_s"], m["time_s"], m["iterations"], m["min_clearance_m"],
                     m["max_curvature"] if math.isfinite(m["max_curvature"]) else None, error,
                     m["length_raw_m"], m["length_pruned_m"], m["length_smooth_m"],
                     m["smoothing_failed_segments"], m.get("first_cpu_s"))


def _mean(v: list) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def _median(v: list) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else None


def _pct(v: list, q: float) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.percentile(v, q)) if v else None


def summarise(results: list[RunResult]) -> list[dict]:
    """One JSON record per (scenario, planner), in first-seen order."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.scenario, r.planner), []).append(r)
    recs = []
    for (scen, pl), rs in groups.items():
        ok = [r for r in rs if r.ok]
        L = [r.length_m for r in ok]
        ft = [r.first_time_s for r in ok if r.first_time_s is not None]
        recs.append(dict(
            scenario=scen, planner=pl, runs=len(rs), success_rate=len(ok) / len(rs),
            mean_length_m=_mean(L), std_length_m=float(np.std(L)) if L else None,
            min_length_m=float(min(L)) if L else None,
            mean_length_raw_m=_mean([r.length_raw_m for r in ok]),
            mean_length_pruned_m=_mean([r.length_pruned_m for r in ok]),
            mean_length_smooth_m=_mean([r.length_smooth_m for r in ok]),
            mean_kept_corners=_mean([r.kept_corners for r in ok]),
            mean_first_iterations=_mean([r.first_iterations for r in ok]),
            median_first_iterations=_median([r.first_iterations for r in ok]),
            mean_first_time_s=_mean(ft), median_first_time_s=float(np.median(ft)) if ft else None,
            p90_first_time_s=_pct(ft, 90),
            mean_time_s=_mean([r.time_s for r in rs]), mean_iterations=_mean([r.iterations for r in ok]),
            min_clearance_m=float(min(r.min_clearance_m for r in ok)) if ok else None,
            max_curvature=max((r.max_curvature for r in ok if r.max_curvature is not None), default=None),
        ))
    return recs


def _f(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = fmt.split(".")[0]
        return "-".rjust(int(width) if width.isdigit() else 1)
    return format(v, fmt)


def best_known(recs: list[dict]) -> dict[str, float]:
    """Per scenario, the shortest successful *reference* run (``ref:`` labels only): the planners
    under test never set the yardstick they are measured against."""
    out: dict[str, float] = {}
    for r in recs:
        if r["planner"].startswith(REF_PREFIX) and r["min_length_m"] is not None:
            out[r["scenario"]] = min(out.get(r["scenario"], math.inf), r["min_length_m"])
    return out


_STAGES = (("raw", "mean_length_raw_m", "raw path (tree path; OMPL: its unsimplified path)"),
           ("pruned", "mean_length_pruned_m", "after pruning (rrt, rrtstar: none; OMPL: simplified)"),
           ("smoothed", "mean_length_smooth_m", "smoothed curve, the returned path (OMPL: simplified "
                                                "polyline, no curvature limit)"))


def _table1(recs: list[dict], scens: list[str]) -> list[str]:
    """Table 1 stage by stage: every column compares the same stage of every planner."""
    pls = list(dict.fromkeys(r["planner"] for r in recs if not r["planner"].startswith(REF_PREFIX)))
    by = {(r["scenario"], r["planner"]): r for r in recs}
    lines = []
    for stage, key, what in _STAGES:
        def avg(pl: str) -> float | None:
            v = [by[(sc, pl)][key] for sc in scens if (sc, pl) in by]
            return float(np.mean(v)) if v and all(x is not None for x in v) else None

        lines += ["", f"Table 1 ({stage}) - mean length (m) of the {what}; reduction of the "
                      "all-scenario mean (%)"]
        head = f"{'planner':32s}" + "".join(f"{sc[:11]:>12s}" for sc in scens) + \
            f"{'mean':>10s}{'vs RRT*':>9s}{'vs RRT':>9s}"
        lines += [head, "-" * len(head)]
        ref_star, ref_rrt = avg("rrtstar"), avg("rrt")
        for pl in pls:
            m = avg(pl)
            cells = "".join(_f(by.get((sc, pl), {}).get(key), "12.0f") for sc in scens)
            red_s = 100 * (ref_star - m) / ref_star if m and ref_star else None
            red_r = 100 * (ref_rrt - m) / ref_rrt if m and ref_rrt else None
            lines.append(f"{pl:32s}{cells}{_f(m, '10.0f')}{_f(red_s, '9.2f')}{_f(red_r, '9.2f')}")
    return lines


def format_tables(recs: list[dict]) -> str:
    """Table 1 (length per scenario and stage, reductions) and Table 4 (per-run metrics) as text."""
    scens = list(dict.fromkeys(r["scenario"] for r in recs))
    best = best_known(recs)
    pls_all = list(dict.fromkeys(r["planner"] for r in recs))
    by = {(r["scenario"], r["planner"]): r for r in recs}
    lines = _table1(recs, scens)
    lines += ["", "Table 4 - per scenario and planner (successful runs; length = returned curve)"]
    head = (f"{'scenario':12s} {'planner':30s}{'runs':>5s}{'ok %':>6s}{'length':>8s}{'std':>6s}{'best':>7s}"
            f"{'vs best':>8s}{'1st it':>8s}{'1st ms med':>11s}{'1st ms':>8s}{'time s':>7s}{'iters':>7s}"
            f"{'min clr':>8s}{'corners':>8s}")
    lines += [head, "-" * len(head)]
    ms = lambda v: None if v is None else 1e3 * v  # noqa: E731
    pct = lambda v, b: None if v is None or not b else 100.0 * (v - b) / b  # noqa: E731
    for s in scens:
        for pl in pls_all:
            r = by.get((s, pl))
            if r is None:
                continue
            lines.append(
                f"{s[:12]:12s} {pl[:30]:30s}{r['runs']:5d}{100 * r['success_rate']:6.0f}"
                f"{_f(r['mean_length_m'], '8.0f')}{_f(r['std_length_m'], '6.0f')}{_f(r['min_length_m'], '7.0f')}"
                f"{_f(pct(r['mean_length_m'], best.get(s)), '7.2f')}%{_f(r['mean_first_iterations'], '8.0f')}"
                f"{_f(ms(r['median_first_time_s']), '11.2f')}{_f(ms(r['mean_first_time_s']), '8.2f')}"
                f"{_f(r['mean_time_s'], '7.2f')}{_f(r['mean_iterations'], '7.0f')}{_f(r['min_clearance_m'], '8.1f')}"
                f"{_f(r.get('mean_kept_corners'), '8.1f')}")
    refs = sorted({r["planner"] for r in recs if r["planner"].startswith(REF_PREFIX)})
    if refs:
        lines += ["", "best known (m): " + ", ".join(f"{sc} {_f(best.get(sc), '.0f')}" for sc in scens)
                  + f" - shortest reference run ({', '.join(refs)}; OMPL long runs, polished by "
                    "sliding, exact edge test; polylines without the curvature limit)"]
    else:
        lines += ["", "best known: no reference runs (--reference-s S adds them); 'vs best' left empty"]
    lines += ["vs best: mean length above it (%). corners: mean corners the paper's Bezier smoothing "
              "kept (curvature unbounded there; the hybrid keeps none). Every planner: same buffered "
              "threats, same climb/sink gradient, same exact directed edge test (OMPL's motion "
              "validator is that test). OMPL 1st ms: first solution, stopped by a best-cost "
              "termination condition."]
    return "\n".join(lines)


def _reason(error: str) -> str:
    """A failure message without its run-specific numbers and names, for counting."""
    import re

    e = re.sub(r"^scenario [^:]+: ", "", error or "failed without a message")
    return re.sub(r"-?\d+(\.\d+)?", "#", e)


def format_failures(results: list[RunResult]) -> str:
    """Every failed run, counted by reason per (scenario, planner); '' when none failed."""
    groups: dict[tuple[str, str, str], list[int]] = {}
    for r in results:
        if not r.ok:
            groups.setdefault((r.scenario, r.planner, _reason(r.error)), []).append(r.seed)
    if not groups:
        return ""
    lines = ["Failures (scenario, planner: count x reason [seeds])"]
    for (s, pl, why), seeds in groups.items():
        lines.append(f"  {s} {pl}: {len(seeds)} x {why} {seeds}")
    return "\n".join(lines)


def records_json(recs: list[dict], results: list[RunResult]) -> dict:
    return {"records": recs, "runs": [asdict(r) for r in results]}


def gap_records(results: list[RunResult], family_of: dict[str, str]) -> list[dict]:
    """Per (layout family, planner): the gap of each run to its layout's best reference length.

    ``family_of`` maps scenario name -> family. The gap of a run is (length - ref) / ref in %;
    runs on layouts where no reference run found a path are left out (success is counted only
    where the reference found one). First-path times are per run, over every layout of the class.
    """
    ref: dict[str, float] = {}
    for r in results:
        if r.planner.startswith(REF_PREFIX) and r.ok and math.isfinite(r.length_m):
            ref[r.scenario] = min(ref.get(r.scenario, math.inf), r.length_m)
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        if not r.planner.startswith(REF_PREFIX) and r.scenario in ref:
            groups.setdefault((family_of.get(r.scenario, "?"), r.planner), []).append(r)

    def row(fam: str, pl: str, rs: list[RunResult]) -> dict:
        ok = [r for r in rs if r.ok]
        gaps = [100.0 * (r.length_m - ref[r.scenario]) / ref[r.scenario] for r in ok]
        ft = [r.first_time_s for r in ok if r.first_time_s is not None]
        fc = [r.first_cpu_s for r in ok if r.first_cpu_s is not None]
        ms = lambda v, q: None if not v else 1e3 * float(np.percentile(v, q))  # noqa: E731
        return dict(family=fam, planner=pl, layouts=len({r.scenario for r in rs}), runs=len(rs),
                    success_rate=len(ok) / len(rs), median_gap_pct=_median(gaps),
                    p95_gap_pct=_pct(gaps, 95), max_gap_pct=max(gaps) if gaps else None,
                    median_first_ms=ms(ft, 50), p90_first_ms=ms(ft, 90),
                    median_first_cpu_ms=ms(fc, 50), p90_first_cpu_ms=ms(fc, 90))

    out = [row(fam, pl, rs) for (fam, pl), rs in sorted(groups.items())]
    by_pl: dict[str, list[RunResult]] = {}
    for (fam, pl), rs in groups.items():
        by_pl.setdefault(pl, []).extend(rs)
    out += [row("all", pl, rs) for pl, rs in by_pl.items()]
    n_lay = len(set(family_of)) if family_of else 0
    out.append(dict(family="(reference found a path)", planner="", layouts=len(ref), runs=n_lay,
                    success_rate=None, median_gap_pct=None, p95_gap_pct=None, max_gap_pct=None,
                    median_first_ms=None, p90_first_ms=None, median_first_cpu_ms=None,
                    p90_first_cpu_ms=None))
    return out


def format_gaps(recs: list[dict]) -> str:
    """The gap distribution per layout class and planner as a text table."""
    head = (f"{'class':10s} {'planner':28s}{'layouts':>8s}{'runs':>6s}{'ok %':>6s}{'gap med %':>10s}"
            f"{'p95 %':>8s}{'max %':>8s}{'1st ms med':>11s}{'1st ms p90':>11s}{'cpu med':>8s}{'cpu p90':>8s}")
    lines = ["Gap to the reference length per layout class (reference: the shortest of the OMPL long "
             "runs and the roadmap runs, polished by sliding, exact edge test, no curvature limit; "
             "1st ms: wall time to the first feasible path, cpu: its process time)", head,
             "-" * len(head)]
    for r in recs:
        if r["success_rate"] is None:
            lines.append(f"reference found a path on {r['layouts']} of {r['runs']} layouts")
            continue
        lines.append(f"{r['family']:10s} {r['planner'][:28]:28s}{r['layouts']:8d}{r['runs']:6d}"
                     f"{100 * r['success_rate']:6.0f}{_f(r['median_gap_pct'], '10.2f')}"
                     f"{_f(r['p95_gap_pct'], '8.2f')}{_f(r['max_gap_pct'], '8.2f')}"
                     f"{_f(r['median_first_ms'], '11.2f')}{_f(r['p90_first_ms'], '11.2f')}"
                     f"{_f(r.get('median_first_cpu_ms'), '8.2f')}{_f(r.get('p90_first_cpu_ms'), '8.2f')}")
    return "\n".join(lines)
