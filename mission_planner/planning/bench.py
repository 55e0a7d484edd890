"""The planners' benchmark: many seeded runs per (scenario, planner), in parallel, as tables + JSON.

Tables are shaped like the paper's Table 1 (mean path length per scenario, reduction vs RRT* and
vs RRT) and Table 4 (per planner: length, iterations and time to the first feasible path, success
rate, minimum threat distance). Runs go through an ``Executor`` passed in (a process pool by
default) so a cluster executor can replace it. JSON: one record per (scenario, planner) with the
contract keys ``scenario, planner, runs, success_rate, mean_length_m, std_length_m,
mean_first_iterations, mean_first_time_s, mean_time_s, min_clearance_m`` (plus medians).
"""
from __future__ import annotations

import math
import sys
from concurrent.futures import Executor, as_completed
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import numpy as np

__all__ = ["Task", "RunResult", "run_task", "run_bench", "summarise", "format_tables", "format_failures",
           "ProgressBar"]


@dataclass(frozen=True)
class Task:
    """One run: planner label ``improved``, ``improved[adaptive]``, ``rrtstar``, ``ompl:BITstar``..."""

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


#: Label prefix of the reference runs (long budgets) that only feed the "best known" lengths.
REF_PREFIX = "ref:"


def reference_tasks(scenarios: list[str], budget_s: float, runs: int, formation_aware: bool = False,
                    ompl: bool = True) -> list[Task]:
    """Long runs that set the best known length per scenario (same buffer, climb limit, check).

    ``ref:improved``: the improved planner bounded by iterations only, so its finishing stage
    (visibility-graph route, slides to convergence) has no deadline; ``ref:ompl:InformedRRTstar``
    and ``ref:ompl:BITstar`` with ``budget_s`` each (simplified polylines: no curvature limit, so
    they bound a flyable curve's length from below more than they compete with it).
    """
    out = [Task(s, f"{REF_PREFIX}improved", seed, None, REF_ITERATIONS, formation_aware)
           for s in scenarios for seed in range(runs)]
    if ompl:
        out += [Task(s, f"{REF_PREFIX}ompl:{p}", seed, budget_s, None, formation_aware)
                for s in scenarios for p in ("InformedRRTstar", "BITstar") for seed in range(runs)]
    return out


#: Tree iterations of the ``ref:improved`` runs.
REF_ITERATIONS = 5000


def _split(label: str) -> tuple[str, str | None]:
    if "[" in label and label.endswith("]"):
        name, pol = label[:-1].split("[", 1)
        return name, pol
    return label, None


def run_task(task: Task) -> RunResult:
    """Run one task (top level so a process pool can pickle it)."""
    from ..errors import PlanningError
    from ..scenario import load_scenario

    sc = load_scenario(task.scenario_path)
    label = task.planner[len(REF_PREFIX):] if task.planner.startswith(REF_PREFIX) else task.planner
    if label.startswith("ompl:"):
        from .ompl_ref import run_ompl

        r = run_ompl(sc, label[5:], seed=task.seed, budget_s=task.budget_s or 1.0,
                     formation_aware=task.formation_aware)
        return RunResult(sc.name, task.planner, task.seed, r["ok"], r["length_m"], None,
                         r["first_time_s"], r["time_s"], None, r["min_clearance_m"], None,
                         r.get("error", ""))
    from . import plan_path

    name, pol = _split(label)
    kw = {"goal_bias": pol} if pol else {}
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
    elif name == "improved" and m["smoothing_failed_segments"]:
        error = f"{m['smoothing_failed_segments']} unsmoothable segment(s)"
    elif name == "improved" and m["max_curvature"] > sc.aircraft.kappa_max:
        error = f"curvature {m['max_curvature']:.5f} above kappa_max"
    return RunResult(sc.name, task.planner, task.seed, not error, m["length_m"], m["first_iterations"],
                     m["first_time_s"], m["time_s"], m["iterations"], m["min_clearance_m"],
                     m["max_curvature"] if math.isfinite(m["max_curvature"]) else None, error)


class ProgressBar:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, label: str = "bench", stream=sys.stderr) -> None:
        self.total, self.label, self.stream, self.done = total, label, stream, 0

    def update(self, n: int = 1) -> None:
        self.done += n
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total}")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_bench(tasks: Iterable[Task], executor: Executor,
              progress: Callable[[], None] | None = None) -> list[RunResult]:
    """Run every task on ``executor``; results in task order."""
    tasks = list(tasks)
    futs = {executor.submit(run_task, t): i for i, t in enumerate(tasks)}
    out: list[RunResult | None] = [None] * len(tasks)
    for f in as_completed(futs):
        out[futs[f]] = f.result()
        if progress is not None:
            progress()
    return [r for r in out if r is not None]


def _mean(v: list[float]) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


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
            mean_first_iterations=_mean([r.first_iterations for r in ok]),
            median_first_iterations=float(np.median([r.first_iterations for r in ok if r.first_iterations is not None]))
            if any(r.first_iterations is not None for r in ok) else None,
            mean_first_time_s=_mean(ft), median_first_time_s=float(np.median(ft)) if ft else None,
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
    """Per scenario, the shortest successful run of any planner (reference runs included)."""
    out: dict[str, float] = {}
    for r in recs:
        if r["min_length_m"] is not None:
            out[r["scenario"]] = min(out.get(r["scenario"], math.inf), r["min_length_m"])
    return out


def format_tables(recs: list[dict]) -> str:
    """Table 1 (length per scenario, reductions) and Table 4 (per-run metrics) as text."""
    scens = list(dict.fromkeys(r["scenario"] for r in recs))
    best = best_known(recs)
    recs_all = recs
    recs = [r for r in recs if not r["planner"].startswith(REF_PREFIX)]
    pls = list(dict.fromkeys(r["planner"] for r in recs))
    pls_all = list(dict.fromkeys(r["planner"] for r in recs_all))
    by = {(r["scenario"], r["planner"]): r for r in recs_all}

    def avg_len(pl: str) -> float | None:
        v = [by[(s, pl)]["mean_length_m"] for s in scens if (s, pl) in by]
        return float(np.mean(v)) if v and all(x is not None for x in v) else None

    lines = ["Table 1 - mean path length (m) per scenario; reduction of the all-scenario mean (%)"]
    head = f"{'planner':32s}" + "".join(f"{s:>12s}" for s in scens) + f"{'mean':>10s}{'vs RRT*':>9s}{'vs RRT':>9s}"
    lines += [head, "-" * len(head)]
    ref_star, ref_rrt = avg_len("rrtstar"), avg_len("rrt")
    for pl in pls:
        m = avg_len(pl)
        cells = "".join(f"{_f(by.get((s, pl), {}).get('mean_length_m'), '12.0f')}" for s in scens)
        red_s = 100 * (ref_star - m) / ref_star if m and ref_star else None
        red_r = 100 * (ref_rrt - m) / ref_rrt if m and ref_rrt else None
        lines.append(f"{pl:32s}{cells}{_f(m, '10.0f')}{_f(red_s, '9.2f')}{_f(red_r, '9.2f')}")
    lines += ["", "Table 4 - per scenario and planner (successful runs)"]
    head = (f"{'scenario':10s} {'planner':32s}{'runs':>5s}{'ok %':>6s}{'length':>8s}{'std':>6s}{'best':>7s}"
            f"{'vs best':>8s}{'1st it':>8s}{'1st ms med':>11s}{'1st ms':>8s}{'time s':>7s}{'iters':>7s}"
            f"{'min clr':>8s}")
    lines += [head, "-" * len(head)]
    for s in scens:
        for pl in pls_all:
            r = by.get((s, pl))
            if r is None:
                continue
            ms = lambda v: None if v is None else 1e3 * v  # noqa: E731
            pct = lambda v, b: None if v is None or not b else 100.0 * (v - b) / b  # noqa: E731
            lines.append(
                f"{s:10s} {pl:32s}{r['runs']:5d}{100 * r['success_rate']:6.0f}{_f(r['mean_length_m'], '8.0f')}"
                f"{_f(r['std_length_m'], '6.0f')}{_f(r['min_length_m'], '7.0f')}"
                f"{_f(pct(r['mean_length_m'], best.get(s)), '7.2f')}%{_f(r['mean_first_iterations'], '8.0f')}"
                f"{_f(ms(r['median_first_time_s']), '11.2f')}{_f(ms(r['mean_first_time_s']), '8.2f')}"
                f"{_f(r['mean_time_s'], '7.2f')}{_f(r['mean_iterations'], '7.0f')}{_f(r['min_clearance_m'], '8.1f')}")
    refs = sorted({r["planner"] for r in recs_all if r["planner"].startswith(REF_PREFIX)})
    lines += ["", "best known (m): " + ", ".join(f"{sc} {_f(best.get(sc), '.0f')}" for sc in scens)
              + " - shortest successful run of any planner in this bench"
              + (f", reference runs included ({', '.join(refs)})" if refs else ""),
              "vs best: mean length above it (%). Lengths: improved = its smoothed curve (curvature "
              "<= kappa_max); rrt, rrtstar = raw tree paths; ompl:* = OMPL's simplified polyline (no "
              "curvature limit). Every planner: same buffered threats, same climb/sink gradient, same "
              "exact directed edge test (OMPL's motion validator is that test). OMPL 1st ms: first "
              "solution, stopped by a best-cost termination condition."]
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
