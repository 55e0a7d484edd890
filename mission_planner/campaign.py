"""Campaigns: a grid of planning, formation and closed-loop runs, on a process pool or a Dask cluster.

A campaign file (TOML, see ``docs/campaigns.md``) names the grid; every combination is one run
(``RunSpec``). The engine submits each pending run as one task to a ``concurrent.futures``
executor -- a local ``ProcessPoolExecutor`` or a Dask cluster's executor, the same code path --
and appends every finished run as a row to ``DIR/runs.parquet`` (a folder of Parquet part files,
each written under a temporary name and renamed into place, so a killed campaign leaves only whole
parts). A run's identity is a hash of its parameters (the scenario's content included, the
timeout not): a re-run skips every run already in the table and computes only the missing ones.

Inside a task the run executes in a private runner process (one per pool worker / Dask thread,
reused across runs) so that a hanging run can be killed at its timeout and recorded ``timeout``
while the campaign goes on; a run that raises is recorded ``failed`` with the error text.

Kinds: ``plan`` (one planner run, the benchmark's unit of work), ``formation`` (one leader path
flown by the followers with the APF off and on, the formation study's unit of work) and ``demo``
(the whole closed loop: SITL, upload, follower processes; its own UDP ports per run).
"""
from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections import deque
from concurrent.futures import Executor, Future, ProcessPoolExecutor, wait, FIRST_COMPLETED
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Sequence

import numpy as np

from .atomic import atomic_path, write_text_atomic
from .errors import InputError, MissionPlannerError
from .procs import free_udp_port_block
from .scenario import Scenario, load_scenario, scenario_from_dict

__all__ = ["KINDS", "ScenarioRef", "formation_run", "formation_result", "bench_result", "file_ref", "scenario_ref",
           "scenario_of", "RunSpec", "Campaign", "load_campaign", "campaign_from_dict",
           "generated_scenarios", "scenario_to_toml", "execute", "compute_run", "ResultStore",
           "run_campaign", "local_executor", "dask_executor", "summarise", "format_summary",
           "draw_plots", "TIMING_COLUMNS", "SCHEMA_COLUMNS", "LAWS"]

KINDS = ("plan", "formation", "demo")
LAWS = ("paper", "smooth")
#: Per-run timeout when the campaign file gives none (wall seconds; a guard, not a budget).
DEFAULT_TIMEOUT_S = 120.0
#: Columns that measure wall time or where a run ran: they differ between two runs of the same
#: parameters; every other column is a deterministic function of them when the planner is
#: bounded by ``iterations`` only.
TIMING_COLUMNS = ("started_unix", "wall_s", "worker", "time_s", "first_time_s", "first_cpu_s",
                  "demo_wall_time_s", "sim_per_wall")

# ---------------------------------------------------------------------------- table schema
#: (column, arrow type name): parameters, outcome, timing, then every metric of every kind.
_PARAMS = [("run_id", "string"), ("campaign", "string"), ("kind", "string"), ("scenario", "string"),
           ("scenario_set", "string"), ("scenario_source", "string"), ("scenario_digest", "string"),
           ("layout_family", "string"), ("layout_seed", "int64"), ("planner", "string"),
           ("seed", "int64"), ("law", "string"), ("followers", "int64"), ("budget_s", "float64"),
           ("iterations", "int64"), ("formation_aware", "bool"), ("apf_overrides", "string")]
_OUTCOME = [("status", "string"), ("error", "string")]
_TIMING = [("started_unix", "float64"), ("wall_s", "float64"), ("worker", "string")]
#: plan: the benchmark's per-run record; length_m is the planner's headline length (the leader's
#: path length for formation and demo runs too), min_threat_distance_m the closest approach to
#: a bare threat surface (plan: the path; formation: the followers with the APF on; demo: the
#: airborne followers, or the leader when none got airborne).
_PLAN = [("length_m", "float64"), ("straight_line_m", "float64"), ("first_iterations", "float64"),
         ("first_time_s", "float64"), ("time_s", "float64"), ("iterations_done", "float64"),
         ("min_clearance_m", "float64"), ("max_curvature", "float64"),
         ("min_threat_distance_m", "float64"), ("length_raw_m", "float64"),
         ("length_pruned_m", "float64"), ("length_smooth_m", "float64"), ("kept_corners", "int64"),
         ("first_cpu_s", "float64")]
_FORMATION_MODE = ["formation_rms_m", "max_formation_error_m", "min_separation_m",
                   "shell_toggles_per_min", "turn_reversals_per_min", "threat_entries",
                   "time_in_shell_frac"]
_FORMATION = ([("duration_s", "float64"), ("separation_override_frac", "float64")]
              + [(k, "float64") for k in _FORMATION_MODE]
              + [("off_min_threat_distance_m", "float64")]
              + [(f"off_{k}", "float64") for k in _FORMATION_MODE if k != "turn_reversals_per_min"])
_DEMO = [("mission_completed", "bool"), ("sim_time_s", "float64"), ("demo_wall_time_s", "float64"),
         ("sim_per_wall", "float64"), ("leader_min_threat_distance_m", "float64"),
         ("followers_joined", "int64"), ("join_time_s", "float64"),
         ("formation_rms_settled_m", "float64"), ("min_separation_overall_m", "float64")]
_COLUMNS = _PARAMS + _OUTCOME + _TIMING + _PLAN + _FORMATION + _DEMO
SCHEMA_COLUMNS = tuple(name for name, _ in _COLUMNS)


def _schema():
    import pyarrow as pa

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([(n, types[t]) for n, t in _COLUMNS])


def _coerce(row: dict) -> dict:
    """A row with exactly the schema's columns and Python scalars of the column's type."""
    out = {}
    for name, typ in _COLUMNS:
        v = row.get(name)
        if v is not None:
            if typ == "float64":
                v = float(v)
            elif typ == "int64":
                v = int(v)
            elif typ == "bool":
                v = bool(v)
            else:
                v = str(v)
        out[name] = v
    return out


# ---------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class ScenarioRef:
    """A scenario as a run carries it: its TOML text travels with the task (remote workers
    need no shared file system); ``scenario_set`` is the summary's group (the file's scenario
    name, or ``family[count]`` for generated layouts)."""

    name: str
    source: str
    text: str
    scenario_set: str
    layout_family: str | None = None
    layout_seed: int | None = None
    slots: int = 1                       # the scenario's follower slots (at least one)

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid (``followers``: formation and demo runs only)."""

    campaign: str
    kind: str
    scenario: ScenarioRef
    planner: str
    seed: int
    budget_s: float | None = None
    iterations: int | None = None
    law: str | None = None
    followers: int | None = None
    formation_aware: bool = False
    apf: tuple[tuple[str, Any], ...] = ()
    timeout_s: float = DEFAULT_TIMEOUT_S
    demo: tuple[tuple[str, Any], ...] = ()

    def identity(self) -> dict:
        """What decides the run's result (not the timeout, not the campaign's name)."""
        return {"kind": self.kind, "scenario": self.scenario.name, "digest": self.scenario.digest,
                "planner": self.planner, "seed": self.seed, "budget_s": self.budget_s,
                "iterations": self.iterations, "law": self.law, "followers": self.followers,
                "formation_aware": self.formation_aware, "apf": [list(x) for x in self.apf],
                "demo": [list(x) for x in self.demo]}

    @property
    def run_id(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def params(self) -> dict:
        """The row's parameter columns."""
        return {"run_id": self.run_id, "campaign": self.campaign, "kind": self.kind,
                "scenario": self.scenario.name, "scenario_set": self.scenario.scenario_set,
                "scenario_source": self.scenario.source, "scenario_digest": self.scenario.digest,
                "layout_family": self.scenario.layout_family, "layout_seed": self.scenario.layout_seed,
                "planner": self.planner, "seed": self.seed, "law": self.law, "followers": self.followers,
                "budget_s": self.budget_s, "iterations": self.iterations,
                "formation_aware": self.formation_aware,
                "apf_overrides": json.dumps(dict(self.apf), sort_keys=True) if self.apf else None}

    def to_json(self) -> dict:
        d = asdict(self)
        d["scenario"] = asdict(self.scenario)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "RunSpec":
        d = dict(d)
        d["scenario"] = ScenarioRef(**d["scenario"])
        d["apf"] = tuple(tuple(x) for x in d.get("apf", ()))
        d["demo"] = tuple(tuple(x) for x in d.get("demo", ()))
        return cls(**d)


@dataclass
class Campaign:
    """A parsed campaign: its name, where it came from and its runs in grid order."""

    name: str
    source: str
    runs: list[RunSpec]
    settings: dict = field(default_factory=dict)


_KEYS = ("name", "scenarios", "layouts", "planners", "kinds", "seeds", "budget_s", "iterations",
         "followers", "laws", "timeout_s", "formation_aware", "apf", "demo")
_DEMO_KEYS = ("speedup", "flavour", "max_sim_s", "form_up")


def _fail(src: str, fld: str, msg: str) -> InputError:
    return InputError(msg, file=src, field=fld)


def _str_list(d: dict, key: str, src: str, default: list[str] | None = None) -> list[str]:
    v = d.get(key, default)
    if v is None:
        raise _fail(src, key, "missing (a list of strings)")
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x.strip() for x in v):
        raise _fail(src, key, f"must be a non-empty list of strings, got {v!r}")
    return [x.strip() for x in v]


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(d: dict, key: str, src: str, positive: bool = True) -> float | None:
    v = d.get(key)
    if v is None:
        return None
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or (positive and v <= 0):
        raise _fail(src, key, f"must be a number > 0, got {v!r}")
    return float(v)


def _scenario_files(entries: list[str], base: Path, src: str) -> list[Path]:
    """Files or globs (relative to the campaign file's folder), or bundled scenario names."""
    from . import scenario as scenario_mod

    out: list[Path] = []
    for i, e in enumerate(entries):
        p = Path(e).expanduser()
        p = p if p.is_absolute() else base / p
        if any(ch in e for ch in "*?["):
            hits = sorted(Path(x) for x in glob.glob(str(p), recursive=True))
            if not hits:
                raise _fail(src, f"scenarios[{i}]", f"{e!r} matches no file")
            out += hits
        elif p.is_file():
            out.append(p)
        elif hasattr(scenario_mod, "resolve_scenario"):
            try:
                out.append(Path(scenario_mod.resolve_scenario(e)))
            except InputError as err:
                raise _fail(src, f"scenarios[{i}]", f"{e!r}: {err.message}") from None
        else:
            raise _fail(src, f"scenarios[{i}]", f"{e!r}: no such file")
    return list(dict.fromkeys(out))


def file_ref(path: Path) -> ScenarioRef:
    """A scenario file (or a bundled scenario's name) as a run carries it (loaded first:
    ``InputError`` naming file and field)."""
    from . import scenario as scenario_mod

    sc = load_scenario(path)
    if hasattr(scenario_mod, "resolve_scenario"):
        path = Path(scenario_mod.resolve_scenario(path))
    return ScenarioRef(sc.name, str(path), path.read_text(encoding="utf-8"), sc.name,
                       slots=max(len(sc.offsets), 1))


def scenario_ref(sc: Scenario, source: str, scenario_set: str | None = None) -> ScenarioRef:
    """An in-memory scenario (e.g. a random layout) as a run carries it: its TOML text."""
    return ScenarioRef(sc.name, source, scenario_to_toml(sc), scenario_set or sc.name,
                       slots=max(len(sc.offsets), 1))


def _layout_refs(spec: Any, src: str, where: str) -> list[ScenarioRef]:
    if not isinstance(spec, dict):
        raise _fail(src, where, "must be a table { family = ..., count = N, seed = S }")
    for k in spec:
        if k not in ("family", "count", "seed"):
            raise _fail(src, f"{where}.{k}", "unknown field (known: family, count, seed)")
    fam, count, seed = spec.get("family"), spec.get("count"), spec.get("seed", 0)
    if not isinstance(fam, str) or not fam:
        raise _fail(src, f"{where}.family", f"must be a layout family name, got {fam!r}")
    if not _int(count) or count < 1:
        raise _fail(src, f"{where}.count", f"must be an integer >= 1, got {count!r}")
    if not _int(seed) or seed < 0:
        raise _fail(src, f"{where}.seed", f"must be an integer >= 0, got {seed!r}")
    try:
        scs = generated_scenarios(fam, count, seed)
    except (ValueError, KeyError) as e:
        raise _fail(src, f"{where}.family", str(e)) from None
    seeds = layout_seeds(seed, count)
    refs = []
    for i, (sc, s) in enumerate(zip(scs, seeds)):
        name = f"{fam}-{seed}-{i:03d}"
        refs.append(ScenarioRef(name, f"layouts:{fam}:{seed}:{i}", scenario_to_toml(replace(sc, name=name)),
                                f"{fam}[{count}]", fam, s, max(len(sc.offsets), 1)))
    return refs


def campaign_from_dict(data: dict, source: str = "<memory>", base: Path | None = None) -> Campaign:
    """Validate a parsed campaign mapping into its runs; ``InputError`` naming ``source`` and the
    field on anything wrong (every scenario is loaded and checked here, before any run)."""
    from .planning import PLANNERS

    src = source
    base = base or Path(".")
    for k in data:
        if k not in _KEYS:
            raise _fail(src, k, f"unknown field (known: {', '.join(_KEYS)})")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise _fail(src, "name", "missing or not a string")
    refs: list[ScenarioRef] = []
    if "scenarios" in data:
        refs += [file_ref(p) for p in _scenario_files(_str_list(data, "scenarios", src), base, src)]
    lay = data.get("layouts")
    if lay is not None:
        for i, one in enumerate(lay if isinstance(lay, list) else [lay]):
            refs += _layout_refs(one, src, f"layouts[{i}]" if isinstance(lay, list) else "layouts")
    if not refs:
        raise _fail(src, "scenarios", "the campaign needs scenarios or layouts")
    if len({r.name for r in refs}) < len(refs):
        dup = sorted({r.name for r in refs if sum(x.name == r.name for x in refs) > 1})
        raise _fail(src, "scenarios", f"two scenarios share the name {dup[0]!r} (their rows would mix)")
    planners = _str_list(data, "planners", src)
    for p in planners:
        base_name = p.split("[", 1)[0]
        if p.startswith("ompl:"):
            from .planning.ompl_ref import ompl_available

            if not ompl_available():
                raise _fail(src, "planners", f"{p!r} needs OMPL: pip install 'formation-mission[bench]'")
        elif base_name not in PLANNERS:
            raise _fail(src, "planners", f"unknown planner {p!r} (known: {', '.join(PLANNERS)})")
    kinds = _str_list(data, "kinds", src, ["plan"])
    for k in kinds:
        if k not in KINDS:
            raise _fail(src, "kinds", f"unknown kind {k!r} (known: {', '.join(KINDS)})")
    seeds = data.get("seeds", 1)
    if _int(seeds):
        if seeds < 1:
            raise _fail(src, "seeds", f"must be >= 1 or a list of integers, got {seeds}")
        seeds = list(range(seeds))
    elif not isinstance(seeds, list) or not seeds or not all(_int(s) and s >= 0 for s in seeds):
        raise _fail(src, "seeds", f"must be an integer n (0 .. n-1) or a list of integers >= 0, got {seeds!r}")
    budget = _number(data, "budget_s", src)
    iters = data.get("iterations")
    if iters is not None and (not _int(iters) or iters < 1):
        raise _fail(src, "iterations", f"must be an integer >= 1, got {iters!r}")
    if budget is None and iters is None:
        budget = 1.0
    followers = data.get("followers", [None])          # None: each scenario's own slots
    if _int(followers):
        followers = [followers]
    if not isinstance(followers, list) or not followers or not all(
            f is None or (_int(f) and f >= 1) for f in followers):
        raise _fail(src, "followers", f"must be a list of integers >= 1, got {followers!r}")
    laws = _str_list(data, "laws", src, ["paper"])
    for law in laws:
        if law not in LAWS:
            raise _fail(src, "laws", f"unknown law {law!r} (known: {', '.join(LAWS)})")
    timeout = _number(data, "timeout_s", src) or DEFAULT_TIMEOUT_S
    aware = data.get("formation_aware", False)
    if not isinstance(aware, bool):
        raise _fail(src, "formation_aware", f"must be true or false, got {aware!r}")
    apf = data.get("apf", {})
    if not isinstance(apf, dict):
        raise _fail(src, "apf", "must be a table of ApfParams fields")
    apf_items = tuple(sorted(apf.items()))
    if apf_items:
        try:
            _apf_params("paper", apf_items)
        except (TypeError, ValueError) as e:
            raise _fail(src, "apf", str(e)) from None
    demo = data.get("demo", {})
    if not isinstance(demo, dict) or any(k not in _DEMO_KEYS for k in demo):
        raise _fail(src, "demo", f"must be a table with keys among {', '.join(_DEMO_KEYS)}")
    if "form_up" in demo and not isinstance(demo["form_up"], bool):
        raise _fail(src, "demo.form_up", f"must be true or false, got {demo['form_up']!r}")
    demo_items = tuple(sorted(demo.items()))

    runs: list[RunSpec] = []
    common = dict(campaign=name, budget_s=budget, iterations=iters, formation_aware=aware, timeout_s=timeout)
    for ref in refs:
        for kind in kinds:
            for pl in planners:
                for seed in seeds:
                    if kind == "plan":
                        runs.append(RunSpec(kind=kind, scenario=ref, planner=pl, seed=seed, **common))
                    elif kind == "formation":
                        runs += [RunSpec(kind=kind, scenario=ref, planner=pl, seed=seed, law=law,
                                         followers=f or ref.slots, apf=apf_items, **common)
                                 for law in laws for f in followers]
                    else:   # the follower process runs the default law
                        runs += [RunSpec(kind=kind, scenario=ref, planner=pl, seed=seed, law="paper",
                                         followers=f or ref.slots, demo=demo_items, **common)
                                 for f in followers]
    settings = {"planners": planners, "kinds": kinds, "seeds": seeds, "budget_s": budget,
                "iterations": iters, "followers": followers, "laws": laws, "timeout_s": timeout}
    return Campaign(name, src, runs, settings)


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate a campaign TOML file; ``InputError`` (exit 2) naming file and field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("no such file", file=str(path)) from None
    except UnicodeDecodeError:
        raise InputError("not a text (UTF-8) file", file=str(path)) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=str(path)) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML: {e}", file=str(path)) from None
    return campaign_from_dict(data, str(path), path.resolve().parent)


# ---------------------------------------------------------------------------- layouts
def layout_seeds(seed: int, count: int) -> list[int]:
    """Per-layout seeds of ``layouts = {seed, count}``: independent streams, not seed + i (two
    campaigns with neighbouring seeds must not share layouts)."""
    ss = np.random.SeedSequence(seed).spawn(count)
    return [int(s.generate_state(1, np.uint32)[0]) for s in ss]


def generated_scenarios(family: str, count: int, seed: int) -> list[Scenario]:
    """``count`` seeded layouts of ``family`` (``mission_planner.layouts``: sparse, dense,
    corridor, domes), one independent seed each."""
    from .layouts import FAMILIES, generate_layout

    if family not in FAMILIES:
        raise ValueError(f"unknown layout family {family!r} (known: {', '.join(FAMILIES)})")
    return [generate_layout(family, s) for s in layout_seeds(seed, count)]


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def scenario_to_toml(sc: Scenario) -> str:
    """A scenario file for ``sc`` (the schema ``scenario.load_scenario`` reads; floats as repr,
    so the file reloads to the same numbers)."""
    from .world import AAA

    w = sc.world
    lines = [f"name = {_toml_value(sc.name)}", f"description = {_toml_value(sc.description)}", "",
             "[world]", f"size_m = {_toml_value(list(w.size))}",
             f"home = {{ lat = {w.home.lat!r}, lon = {w.home.lon!r}, alt_amsl_m = {w.home.alt!r} }}", "",
             "[mission]", f"start_m = {_toml_value(sc.start)}", f"goal_m = {_toml_value(sc.goal)}",
             f"planning_buffer_m = {float(w.buffer)!r}", "", "[aircraft]"]
    lines += [f"{k} = {float(v)!r}" for k, v in sc.aircraft.as_dict().items()]
    lines += ["", "[formation]", f"offsets_m = {_toml_value([list(o) for o in sc.offsets])}"]
    for t in w.threats:
        kind = "aaa" if isinstance(t, AAA) else "radar"
        lines += ["", "[[threats]]", f"kind = {_toml_value(kind)}",
                  f"name = {_toml_value(t.name)}", f"center_m = {_toml_value(list(t.center))}",
                  f"radius_m = {float(t.radius)!r}"]
        if isinstance(t, AAA):
            lines.append(f"height_m = {float(t.height)!r}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- one run
def _apf_params(law: str, items: Iterable[tuple[str, Any]]):
    from .apf import ApfParams

    return ApfParams(**{**dict(items), "threat_law": law})


_SCENARIO_FILES: dict[str, Path] = {}


def _scenario_file(ref: ScenarioRef) -> Path:
    """The run's scenario as a file in this process's temp folder (the plan and demo kinds take
    a path; the follower processes of a demo read it)."""
    p = _SCENARIO_FILES.get(ref.digest)
    if p is None or not p.exists():
        d = Path(tempfile.gettempdir()) / f"mp-campaign-{os.getpid()}"
        d.mkdir(exist_ok=True)
        p = d / f"{ref.digest}.toml"
        write_text_atomic(p, ref.text)
        _SCENARIO_FILES[ref.digest] = p
    return p


def scenario_of(ref: ScenarioRef) -> Scenario:
    """The ``Scenario`` a run's reference carries."""
    return scenario_from_dict(tomllib.loads(ref.text), source=ref.source)


def _plan_row(spec: RunSpec) -> dict:
    """One benchmark task (``planning.bench.run_task``): the bench's own checks decide ``ok``."""
    from .planning.bench import Task, run_task

    sc = scenario_of(spec.scenario)
    r = run_task(Task(str(_scenario_file(spec.scenario)), spec.planner, spec.seed, spec.budget_s,
                      spec.iterations, spec.formation_aware))
    buffer = sc.planning_buffer + (sc.formation_extent if spec.formation_aware else 0.0)
    row = {"length_m": r.length_m, "straight_line_m": sc.straight_line_length(),
           "first_iterations": r.first_iterations, "first_time_s": r.first_time_s, "time_s": r.time_s,
           "iterations_done": r.iterations, "min_clearance_m": r.min_clearance_m,
           "max_curvature": r.max_curvature, "length_raw_m": r.length_raw_m,
           "length_pruned_m": r.length_pruned_m, "length_smooth_m": r.length_smooth_m,
           "kept_corners": r.kept_corners, "first_cpu_s": getattr(r, "first_cpu_s", None),
           # the clearance is exact against the buffered threats; a buffer shifts a radar's or an
           # AAA's signed distance by exactly its width
           "min_threat_distance_m": r.min_clearance_m + buffer}
    if not r.ok:
        row["__failed__"] = r.error or "planning failed"
    return row


def bench_result(row: dict):
    """A plan row back as ``planning.bench.RunResult`` (for the benchmark's own tables and JSON);
    a run that timed out or crashed is a failed result carrying the row's error text."""
    from dataclasses import fields

    from .planning.bench import RunResult

    def num(k: str, default: float | None = math.nan) -> float | None:
        v = row.get(k)
        return default if v is None else float(v)

    # the record's optional fields the table has a column for
    extra = {f.name: num(f.name, None) for f in fields(RunResult) if f.name in ("first_cpu_s",)}
    return RunResult(row["scenario"], row["planner"], int(row["seed"]), row["status"] == "ok",
                     num("length_m"), num("first_iterations", None), num("first_time_s", None),
                     num("time_s", row.get("budget_s") or math.nan), num("iterations_done", None),
                     num("min_clearance_m"), num("max_curvature", None),
                     "" if row["status"] == "ok" else (row.get("error") or row["status"]),
                     num("length_raw_m"), num("length_pruned_m"), num("length_smooth_m"),
                     None if row.get("kept_corners") is None else int(row["kept_corners"]), **extra)


def formation_run(spec: RunSpec, record: bool = False):
    """One formation-study run (``formation.run_one``) with the campaign's planner budget:
    ``(formation.RunResult, the leader's Plan)``; ``record`` keeps the time series (figures)."""
    from .formation import LeaderPath, StudyConfig, run_one
    from .planning import plan_path

    sc = scenario_of(spec.scenario)
    plans: list = []

    def leader(s: Scenario, planner: str, seed: int) -> LeaderPath:
        name, _, pol = planner.partition("[")
        kw = {"goal_bias": pol.rstrip("]")} if pol else {}
        p = plan_path(s, name, seed=seed, budget_s=spec.budget_s, iterations=spec.iterations,
                      formation_aware=spec.formation_aware, **kw)
        plans.append(p)
        m = p.metrics
        return LeaderPath(np.asarray(p.smooth, float), float(m["length_m"]),
                          None if m.get("first_iterations") is None else float(m["first_iterations"]),
                          planner, seed)

    r = run_one(sc, spec.planner, spec.seed, _apf_params(spec.law or "paper", spec.apf),
                StudyConfig(followers=spec.followers or 0, formation_aware=spec.formation_aware),
                record=record, leader_source=leader)
    return r, plans[0]


def _formation_row(spec: RunSpec) -> dict:
    r, plan = formation_run(spec)
    m = plan.metrics
    row = {"length_m": r.path_length_m, "straight_line_m": float(np.linalg.norm(plan.goal - plan.start)),
           "first_iterations": r.first_iterations, "first_time_s": m.get("first_time_s"),
           "time_s": m.get("time_s"), "iterations_done": m.get("iterations"),
           "min_clearance_m": m.get("min_clearance_m"), "max_curvature": m.get("max_curvature"),
           "duration_s": r.duration_s}
    row.update({k: v for k, v in r.on.items()})
    row.update({f"off_{k}": v for k, v in r.off.items()})
    return row


def formation_result(row: dict):
    """A formation row back as ``formation.RunResult`` (for the study's own tables and JSON)."""
    from .formation import RunResult

    keys = ["min_threat_distance_m"] + _FORMATION_MODE
    on = {k: row.get(k) for k in keys + ["separation_override_frac"]}
    off = {k: row.get(f"off_{k}") for k in keys}
    for d in (on, off):
        for k in ("threat_entries",):
            d[k] = None if d[k] is None else int(d[k])
    return RunResult(row["scenario"], row["planner"], row["seed"], row["length_m"], row["first_iterations"],
                     row["duration_s"], off, on)


def run_demo_once(scenario_path: Path, planner: str, seed: int, followers: int, budget_s: float | None,
                  out: Path, base_port: int, options: dict, iterations: int | None = None) -> dict:
    """The one call into the closed loop (``demo.run_demo``, lock-step unless ``options`` say
    ``realtime``): its report dict. Lock-step plans with ``iterations`` (deterministic)."""
    from .demo import DEFAULT_ITERATIONS, DemoConfig, run_demo

    cfg = DemoConfig(scenario=scenario_path, followers=followers, planner=planner, seed=seed,
                     budget_s=budget_s or 1.0, iterations=iterations or DEFAULT_ITERATIONS,
                     out=out, base_port=base_port, draw=False,
                     **{k: v for k, v in options.items()
                        if k in ("speedup", "flavour", "max_sim_s", "realtime", "form_up")})
    with open(out.parent / f"{out.name}.log", "w") as log:
        return run_demo(cfg, stream=log)


def _demo_row(spec: RunSpec) -> dict:
    sc = scenario_of(spec.scenario)
    n_f = spec.followers or spec.scenario.slots
    out = Path(tempfile.gettempdir()) / f"mp-campaign-{os.getpid()}" / f"demo-{spec.run_id}"
    out.parent.mkdir(parents=True, exist_ok=True)
    rep = run_demo_once(_scenario_file(spec.scenario), spec.planner, spec.seed, n_f, spec.budget_s,
                        out, free_udp_port_block(1 + n_f), dict(spec.demo), spec.iterations)
    fs = rep.get("followers") or []

    def agg(key: str, fn) -> float | None:
        v = [f[key] for f in fs if f.get(key) is not None]
        return fn(v) if v else None

    plan = rep.get("plan", {})
    leader = rep.get("leader", {})
    row = {"length_m": plan.get("length_smooth_m"), "straight_line_m": sc.straight_line_length(),
           "first_time_s": plan.get("first_time_s"), "time_s": plan.get("time_s"),
           "min_clearance_m": plan.get("min_clearance_m"), "max_curvature": plan.get("max_curvature"),
           "mission_completed": rep.get("mission_completed"),
           "sim_time_s": rep.get("sim_time_s"), "demo_wall_time_s": rep.get("wall_time_s"),
           "sim_per_wall": rep.get("sim_per_wall"), "threat_entries": rep.get("threat_entries"),
           "leader_min_threat_distance_m": leader.get("min_threat_distance_m"),
           # the closest airborne follower; the leader when no follower got airborne
           "min_threat_distance_m": (agg("min_threat_distance_m", min) if agg("min_threat_distance_m", min)
                                     is not None else leader.get("min_threat_distance_m")),
           "followers_joined": sum(bool(f.get("joined")) for f in fs),
           "join_time_s": agg("join_time_s", max), "formation_rms_m": agg("formation_rms_m", max),
           "formation_rms_settled_m": agg("formation_rms_settled_m", max),
           "max_formation_error_m": agg("formation_max_m", max),
           "min_separation_m": agg("min_separation_m", min),
           "min_separation_overall_m": agg("min_separation_overall_m", min)}
    if not rep.get("mission_completed"):
        row["__failed__"] = "the leader did not complete its mission"
    return row


_KIND_RUNNERS: dict[str, Callable[[RunSpec], dict]] = {"plan": _plan_row, "formation": _formation_row,
                                                       "demo": _demo_row}


def compute_run(spec: RunSpec) -> dict:
    """The run's metric columns, computed here (no timeout); raises on a failing run. A run that
    completed but failed its own check carries ``__failed__`` (the error text)."""
    return _KIND_RUNNERS[spec.kind](spec)


# ---------------------------------------------------------------------------- runner processes
def _die_with_parent(parent: int | None = None) -> None:
    """Linux: this process gets SIGTERM when its parent dies (called in the process itself, never
    between fork and exec: a forked child of a threaded parent must not run Python there)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except OSError:
        return
    if parent is not None and os.getppid() != parent:    # it died before the call
        os._exit(1)


#: Seconds a new runner may take to import the planners before its first run (not the run's
#: timeout: a loaded machine takes a while to start Python with numpy and scipy; at load 35-40 on
#: 2 cores that was measured above 180 s). A hang guard only: a runner that starts answers at once.
RUNNER_START_S = 600.0


class _Runner:
    """A private child process that computes runs one at a time (``serve``), killed and replaced
    when a run outlives its timeout."""

    def __init__(self) -> None:
        env = dict(os.environ)
        # one core per run: the pool decides the parallelism
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   MP_CAMPAIGN_PARENT=str(os.getpid()))
        self.log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from mission_planner.campaign import serve; serve()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, env=env)
        self.buf = b""
        self.ready = False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.log.close()

    def _stderr_tail(self) -> str:
        try:
            self.log.seek(0)
            return self.log.read().decode(errors="replace")[-800:].strip()
        except (OSError, ValueError):
            return ""

    def _line(self, timeout_s: float) -> bytes | None:
        """The child's next line; None past the timeout; b"" when it exited."""
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    return b""
                self.buf += chunk
        line, _, self.buf = self.buf.partition(b"\n")
        return line

    def call(self, spec: RunSpec, timeout_s: float) -> tuple[str, dict | str]:
        """('ok', row) | ('error', text) | ('timeout', text) | ('crash', text)."""
        if not self.ready:
            line = self._line(RUNNER_START_S)
            if not line:
                return "crash", (f"runner process did not start within {RUNNER_START_S:g} s "
                                 f"(code {self.proc.poll()}): {self._stderr_tail()}")
            self.ready = True
        try:
            self.proc.stdin.write((json.dumps(spec.to_json()) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            return "crash", f"runner process exited (code {self.proc.poll()}): {self._stderr_tail()}"
        line = self._line(timeout_s)
        if line is None:
            return "timeout", f"no result within the timeout of {timeout_s:g} s (run killed)"
        if not line:
            return "crash", f"runner process exited (code {self.proc.wait()}): {self._stderr_tail()}"
        msg = json.loads(line)
        if "error" in msg:
            return "error", msg["error"]
        return "ok", msg["row"]


_LOCAL = threading.local()


def _runner() -> _Runner:
    r = getattr(_LOCAL, "runner", None)
    if r is None or not r.alive():
        r = _LOCAL.runner = _Runner()
    return r


def execute(spec: RunSpec) -> dict:
    """The task of the pool or the cluster: one run, as one row of the table, never raising.

    The run computes in this process's (thread's) runner child; past ``spec.timeout_s`` the child
    is killed (``status = timeout``), an exception becomes ``status = failed`` with its text.
    """
    started, t0 = time.time(), time.perf_counter()
    runner = _runner()
    outcome, payload = runner.call(spec, spec.timeout_s)
    if outcome in ("timeout", "crash"):
        runner.kill()
        _LOCAL.runner = None
    elif "ompl:" in spec.planner:                   # ompl:NAME and the bench's ref:ompl:NAME
        # OMPL seeds its RNG only before the first planner of a process: a fresh one per run
        runner.kill()
        _LOCAL.runner = None
    row = dict(spec.params())
    if outcome == "ok":
        assert isinstance(payload, dict)
        err = payload.pop("__failed__", None)
        row.update(payload)
        row.update(status="failed" if err else "ok", error=err or "")
    else:
        row.update(status="timeout" if outcome == "timeout" else "failed", error=str(payload))
    row.update(started_unix=started, wall_s=time.perf_counter() - t0,
               worker=f"{socket.gethostname()}:{os.getpid()}")
    return _coerce(row)


def _jsonable(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


def serve() -> None:
    """The runner child's loop: a run spec per line on stdin, a result per line on its stdout."""
    parent = os.environ.get("MP_CAMPAIGN_PARENT")
    _die_with_parent(int(parent) if parent else None)
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)                 # library prints go to the log, never into the protocol
    sys.stdout = sys.stderr
    from . import formation, planning  # noqa: F401 - imported before "ready": not in a run's time
    from .planning import bench  # noqa: F401

    out.write("ready\n")
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            spec = RunSpec.from_json(json.loads(line))
            row = {k: _jsonable(v) for k, v in compute_run(spec).items()}
            msg = {"row": row}
        except MissionPlannerError as e:   # a user-facing failure: its message says it all
            msg = {"error": f"{type(e).__name__}: {e}"}
        except Exception as e:  # noqa: BLE001 - every failure of a run is a recorded result
            import traceback

            where = traceback.extract_tb(e.__traceback__)[-1]
            msg = {"error": f"{type(e).__name__}: {e} (at {Path(where.filename).name}:{where.lineno})"}
        out.write(json.dumps(msg) + "\n")
        out.flush()


# ---------------------------------------------------------------------------- results table
class ResultStore:
    """``DIR/runs.parquet``: a folder of Parquet part files, one per flush, each complete or absent.

    Reading concatenates the parts (columns a part lacks read as null) and keeps the first row of
    every ``run_id``; ``compact`` rewrites them as one part (a kill in between leaves duplicates,
    which reading drops)."""

    def __init__(self, out: str | Path) -> None:
        self.dir = Path(out) / "runs.parquet"
        self._seq = 0

    def parts(self) -> list[Path]:
        return sorted(self.dir.glob("part-*.parquet")) if self.dir.is_dir() else []

    def read(self) -> list[dict]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        parts = self.parts()
        if not parts:
            return []
        table = pa.concat_tables([pq.read_table(p) for p in parts], promote_options="default")
        seen: set[str] = set()
        rows = []
        for r in table.to_pylist():
            if r["run_id"] not in seen:
                seen.add(r["run_id"])
                rows.append(r)
        return rows

    def done_ids(self) -> set[str]:
        import pyarrow.parquet as pq

        ids: set[str] = set()
        for p in self.parts():
            ids.update(pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist())
        return ids

    def append(self, rows: Sequence[dict]) -> Path | None:
        """Write ``rows`` as a new part (temporary name, then renamed into place)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not rows:
            return None
        self.dir.mkdir(parents=True, exist_ok=True)
        self._seq += 1
        path = self.dir / f"part-{time.time_ns():020d}-{os.getpid()}-{self._seq:05d}.parquet"
        table = pa.Table.from_pylist([_coerce(r) for r in rows], schema=_schema())
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path

    def compact(self) -> None:
        """Several parts -> one (the new part first, then the old ones removed)."""
        old = self.parts()
        if len(old) <= 1:
            return
        rows = self.read()
        self.append(rows)
        for p in old:
            p.unlink(missing_ok=True)


# ---------------------------------------------------------------------------- progress
class Progress:
    """done / failed / remaining and an estimate of the time left, on one stderr line."""

    def __init__(self, total: int, skipped: int = 0, stream: IO[str] | None = None,
                 min_interval_s: float = 0.2, label: str = "campaign") -> None:
        self.total, self.skipped, self.stream, self.label = total, skipped, stream, label
        self.done = self.failed = self.timeout = 0
        self.t0 = time.monotonic()
        self.last = 0.0
        self.min_interval_s = min_interval_s

    def update(self, status: str) -> None:
        self.done += 1
        self.failed += status == "failed"
        self.timeout += status == "timeout"
        self.show()

    def line(self) -> str:
        el = time.monotonic() - self.t0
        left = self.total - self.done
        eta = el / self.done * left if self.done else math.nan
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        eta_s = "--:--" if not math.isfinite(eta) else f"{int(eta) // 60:02d}:{int(eta) % 60:02d}"
        return (f"{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} done, "
                f"{self.failed} failed, {self.timeout} timeout, {left} remaining"
                + (f" ({self.skipped} already in the table)" if self.skipped else "")
                + f", {el:.0f} s, ETA {eta_s}")

    def show(self, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if force or now - self.last >= self.min_interval_s or self.done >= self.total:
            self.last = now
            self.stream.write("\r" + self.line())
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()


# ---------------------------------------------------------------------------- executors
class LocalPool(ProcessPoolExecutor):
    """A process pool whose workers die with this process (a killed campaign leaves no run going
    on) and that can make a fresh copy of itself when a worker dies and breaks it."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        super().__init__(max_workers=workers, initializer=_pool_worker_init, initargs=(os.getpid(),))

    def respawn(self) -> "LocalPool":
        """A new pool of the same size (this one is broken: ``concurrent.futures`` never reuses one)."""
        _stop_pool(self)
        return LocalPool(self.workers)


def local_executor(workers: int | None = None) -> LocalPool:
    """The default: a process pool over ``workers`` processes (default: the cores)."""
    return LocalPool(max(1, workers or os.cpu_count() or 1))


def _pool_worker_init(parent: int) -> None:
    # a forked worker inherits the campaign's SIGTERM handler, whose KeyboardInterrupt the pool
    # would hand back as the task's result and carry on
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent(parent)


def dask_executor(address: str):
    """``(executor, client)`` of the Dask cluster at ``address`` (``tcp://HOST:PORT``); each run
    is one task (``pure=False``: a run is never answered from another run's result)."""
    try:
        from distributed import Client
    except ImportError:
        raise InputError("Dask is not installed: pip install 'formation-mission[campaign]'",
                         field="--scheduler") from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as e:
        raise InputError(f"cannot reach the Dask scheduler {address}: {e}", field="--scheduler") from None
    return client.get_executor(pure=False), client


@dataclass
class CampaignResult:
    """What one call of ``run_campaign`` did, and every row of the campaign's grid."""

    rows: list[dict]
    executed: int
    skipped: int
    wall_s: float


def _stop_pool(ex: Executor) -> None:
    # a process pool's busy workers would finish their runs first (and shutdown forgets them):
    # kill them, their runners die with them
    procs = list((getattr(ex, "_processes", None) or {}).values())
    for p in procs:
        try:
            p.kill()
        except (OSError, AttributeError):
            pass
    try:
        ex.shutdown(wait=False, cancel_futures=True)
    except TypeError:
        ex.shutdown(wait=False)


def _failed_row(spec: RunSpec, error: str) -> dict:
    row = dict(spec.params())
    row.update(status="failed", error=error, started_unix=time.time(), wall_s=math.nan, worker="")
    return _coerce(row)


class _Scheduler:
    """Feeds runs to an executor and survives a worker process that dies.

    A local pool whose worker dies (killed, out of memory) is broken for good, and every future
    in it fails with ``BrokenProcessPool``, the culprit's and its neighbours' alike. The runs that
    were in flight become suspects: each is retried alone on a fresh pool, so only a run that
    breaks the pool by itself is recorded ``failed`` ("worker process died"); the others complete.
    At most two runs per worker are in flight on a local pool (so a break touches few runs); a
    Dask cluster gets them all at once and its own errors (e.g. ``KilledWorker``) become failed rows.
    """

    def __init__(self, executor: Executor, pending: Sequence[RunSpec]) -> None:
        self.executor = executor
        self.queue = deque(pending)
        self.suspects: deque[RunSpec] = deque()
        self.inflight: dict[Future, RunSpec] = {}
        self.alone: Future | None = None        # the suspect now running by itself
        workers = getattr(executor, "_max_workers", None)
        self.window = 2 * workers if isinstance(executor, ProcessPoolExecutor) and workers else len(pending) or 1

    def busy(self) -> bool:
        return bool(self.queue or self.suspects or self.inflight)

    def _submit(self, spec: RunSpec) -> Future | None:
        try:
            f = self.executor.submit(execute, spec)
        except BrokenProcessPool:             # it broke between two steps: the run never started
            return None
        self.inflight[f] = spec
        return f

    def _fill(self) -> bool:
        """Submit what may run now; False when the pool turned out broken."""
        if self.suspects:
            if not self.inflight:
                spec = self.suspects.popleft()
                self.alone = self._submit(spec)
                if self.alone is None:
                    self.suspects.appendleft(spec)
                    return False
            return True
        while self.queue and len(self.inflight) < self.window:
            spec = self.queue.popleft()
            if self._submit(spec) is None:
                self.queue.appendleft(spec)
                return False
        return True

    def _collect(self, f: Future, rows: list[dict]) -> bool:
        """The row of finished ``f`` into ``rows``; True when ``f`` failed because the pool broke."""
        spec = self.inflight.pop(f)
        alone, self.alone = f is self.alone, (None if f is self.alone else self.alone)
        try:
            rows.append(f.result())
        except BrokenProcessPool as e:
            if alone:
                rows.append(_failed_row(spec, f"worker process died while running it ({e})"))
            else:
                self.suspects.append(spec)
            return True
        except Exception as e:  # noqa: BLE001 -- a cluster's error is this run's result
            rows.append(_failed_row(spec, f"{type(e).__name__}: {e}"))
        return False

    def step(self, timeout_s: float, rows: list[dict]) -> None:
        """Wait up to ``timeout_s`` for runs to finish; their rows go to ``rows`` (also when this
        raises: the pool broke and cannot be replaced)."""
        broken = not self._fill()
        if not broken:
            ready, _ = wait(set(self.inflight), timeout=timeout_s, return_when=FIRST_COMPLETED)
            for f in ready:
                broken |= self._collect(f, rows)
        if broken:
            respawn = getattr(self.executor, "respawn", None)
            if respawn is None:
                raise MissionPlannerError("a worker process of the campaign's pool died and the pool "
                                          "cannot be replaced; re-run to resume")
            # every other future of the broken pool fails as well (or has finished): wait for them
            wait(set(self.inflight))
            for f in list(self.inflight):
                self._collect(f, rows)
            self.alone = None
            self.executor = respawn()


def run_campaign(campaign: Campaign, out: str | Path, executor: Executor,
                 progress: IO[str] | None = sys.stderr, flush_s: float = 1.0,
                 on_row: Callable[[dict], None] | None = None, label: str = "campaign") -> CampaignResult:
    """Run every run of ``campaign`` not yet in ``out/runs.parquet`` on ``executor``.

    Rows are appended as runs finish (a part at most every ``flush_s`` seconds; ``label`` names
    the progress line: the front-ends' own name); SIGTERM and
    Ctrl-C write what has finished and re-raise ``KeyboardInterrupt``. Returns the grid's rows
    (from the table, so earlier sessions' rows included), in grid order.
    """
    t0 = time.monotonic()
    store = ResultStore(out)
    done = store.done_ids()
    pending = [s for s in campaign.runs if s.run_id not in done]
    pending = list({s.run_id: s for s in pending}.values())
    skipped = len(campaign.runs) - len(pending)
    bar = Progress(len(pending), skipped, progress, label=label)
    bar.show(force=True)
    buf: list[dict] = []
    last_flush = time.monotonic()

    old_term = None
    if threading.current_thread() is threading.main_thread():
        def _term(signum, frame):  # noqa: ARG001
            raise KeyboardInterrupt
        old_term = signal.signal(signal.SIGTERM, _term)
    sched = _Scheduler(executor, pending)
    try:
        while sched.busy():
            n = len(buf)
            try:
                sched.step(flush_s, buf)
            finally:
                for row in buf[n:]:
                    bar.update(row["status"])
                    if on_row:
                        on_row(row)
            if buf and (time.monotonic() - last_flush >= flush_s or not sched.busy()):
                store.append(buf)
                buf, last_flush = [], time.monotonic()
    except BaseException:
        store.append(buf)
        buf = []
        _stop_pool(sched.executor)
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if sched.executor is not executor:     # a pool made here after a worker died
            _stop_pool(sched.executor)
    store.append(buf)
    store.compact()
    by_id = {r["run_id"]: r for r in store.read()}
    rows = [by_id[s.run_id] for s in campaign.runs if s.run_id in by_id]
    return CampaignResult(rows, len(pending), skipped, time.monotonic() - t0)


# ---------------------------------------------------------------------------- summary
#: Metrics summarised per kind (row columns, plus the derived length_gap_pct).
SUMMARY_METRICS = {
    "plan": ["length_m", "length_gap_pct", "min_threat_distance_m", "first_iterations", "time_s"],
    "formation": ["length_gap_pct", "min_threat_distance_m", "off_min_threat_distance_m", "formation_rms_m",
                  "min_separation_m", "shell_toggles_per_min", "turn_reversals_per_min", "threat_entries"],
    "demo": ["length_gap_pct", "min_threat_distance_m", "formation_rms_m", "min_separation_m",
             "threat_entries", "sim_time_s"],
}
_GROUP = ("kind", "scenario_set", "planner", "law", "followers")
_PCTS = (5, 25, 50, 75, 95)


def _with_gap(rows: Sequence[dict]) -> list[dict]:
    """Rows plus ``length_gap_pct``: the run's length above the shortest successful length of
    any run of the campaign on the same scenario (%), so layouts of different sizes pool."""
    best: dict[str, float] = {}
    for r in rows:
        L = r.get("length_m")
        if r["status"] == "ok" and L is not None and math.isfinite(L):
            best[r["scenario"]] = min(best.get(r["scenario"], math.inf), L)
    out = []
    for r in rows:
        r = dict(r)
        L, b = r.get("length_m"), best.get(r["scenario"])
        r["length_gap_pct"] = (100.0 * (L - b) / b if r["status"] == "ok" and L is not None and b
                               and math.isfinite(L) else None)
        out.append(r)
    return out


def _stats(values: list[float]) -> dict | None:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if not len(v):
        return None
    d = {"n": int(len(v)), "mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
         "max": float(v.max())}
    d.update({f"p{p}": float(np.percentile(v, p)) for p in _PCTS})
    return d


def summarise(rows: Sequence[dict], name: str = "", wall_s: float | None = None) -> dict:
    """The campaign's summary: counts, and per (kind, scenario set, planner, law, followers) the
    mean, std, min, max and percentiles of the kind's metrics over its successful runs."""
    rows = _with_gap(rows)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in _GROUP), []).append(r)
    out_groups = []
    for key, rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        g = dict(zip(_GROUP, key))
        g.update(runs=len(rs), ok=len(ok), failed=sum(r["status"] == "failed" for r in rs),
                 timeout=sum(r["status"] == "timeout" for r in rs),
                 success_rate=len(ok) / len(rs),
                 metrics={m: _stats([r.get(m) for r in ok]) for m in SUMMARY_METRICS[key[0]]})
        out_groups.append(g)
    status = [r["status"] for r in rows]
    return {"campaign": name, "runs": len(rows), "ok": status.count("ok"), "failed": status.count("failed"),
            "timeout": status.count("timeout"), "session_wall_s": wall_s,
            "run_wall_s_total": float(sum(r.get("wall_s") or 0.0 for r in rows)),
            "groups": out_groups}


def _cell(st: dict | None, fmt: str) -> str:
    if not st:
        return "-"
    return (f"{format(st['mean'], fmt)} ± {format(st['std'], fmt)} "
            f"[{format(st['p5'], fmt)} {format(st['p50'], fmt)} {format(st['p95'], fmt)}]")


_FMT = {"length_m": ".0f", "length_gap_pct": ".1f", "min_threat_distance_m": ".0f",
        "off_min_threat_distance_m": ".0f", "first_iterations": ".0f", "time_s": ".3f",
        "formation_rms_m": ".0f", "min_separation_m": ".0f", "shell_toggles_per_min": ".1f",
        "turn_reversals_per_min": ".1f", "threat_entries": ".2f", "sim_time_s": ".0f"}


def format_summary(summary: dict) -> str:
    """One table per kind: a row per (scenario set, planner, law, followers), a column per metric
    as ``mean ± std [p5 p50 p95]`` over the successful runs."""
    lines = [f"campaign {summary['campaign']}: {summary['runs']} runs, {summary['ok']} ok, "
             f"{summary['failed']} failed, {summary['timeout']} timeout"]
    for kind in KINDS:
        gs = [g for g in summary["groups"] if g["kind"] == kind]
        if not gs:
            continue
        metrics = SUMMARY_METRICS[kind]
        head = ["scenario", "planner", "law", "foll", "runs", "ok %"] + metrics
        body = [[g["scenario_set"], g["planner"], g["law"] or "-",
                 "-" if g["followers"] is None else str(g["followers"]), str(g["runs"]),
                 f"{100 * g['success_rate']:.0f}"] + [_cell(g["metrics"][m], _FMT.get(m, ".2f")) for m in metrics]
                for g in gs]
        widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(head)]
        lines += ["", f"{kind} runs: mean ± std [p5 p50 p95] over the successful runs"]
        lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)))
        lines.append("-" * len(lines[-1]))
        lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in body]
    return "\n".join(lines)


def draw_plots(rows: Sequence[dict], out: str | Path) -> list[Path]:
    """``length_gap.png`` and ``min_threat_distance.png``: one histogram per (kind, scenario set,
    planner, law) over the successful runs."""
    from .plot import plt, save_figure

    rows = _with_gap(rows)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if r["status"] == "ok":
            label = f"{r['kind']} {r['scenario_set']} {r['planner']}" + (f" {r['law']}" if r["law"] else "")
            groups.setdefault(label, []).append(r)
    written = []
    for metric, title, fname in (
            ("length_gap_pct", "path length above the best run on the same scenario (%)", "length_gap.png"),
            ("min_threat_distance_m", "closest approach to a threat surface (m)", "min_threat_distance.png")):
        fig, ax = plt.subplots(figsize=(8, 4.5))
        any_data = False
        for label, rs in groups.items():
            v = np.array([r.get(metric) for r in rs if r.get(metric) is not None], float)
            v = v[np.isfinite(v)]
            if len(v):
                any_data = True
                ax.hist(v, bins=min(40, max(5, len(v) // 5)), histtype="step", linewidth=1.5,
                        label=f"{label} (n={len(v)})")
        ax.set_xlabel(title)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
        if any_data:
            ax.legend(fontsize=7)
        path = Path(out) / fname
        save_figure(fig, path)
        written.append(path)
    return written


def write_summary(rows: Sequence[dict], out: str | Path, name: str, wall_s: float | None = None) -> dict:
    """``out/summary.json`` (atomic) and the plots; returns the summary."""
    s = summarise(rows, name, wall_s)
    write_text_atomic(Path(out) / "summary.json", json.dumps(s, indent=1))
    draw_plots(rows, out)
    return s
