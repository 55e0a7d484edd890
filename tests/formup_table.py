"""The form-up's before/after table: every case flown by this checkout with the form-up, by an
older checkout with it (``--before DIR``: e.g. ``git archive main | tar -x -C DIR``) and by this
one without it (``--no-form-up``: the cost's reference), the pair of form-up runs side by side.

    python tests/formup_table.py OUTDIR [--before DIR] [CASE ...]

``--reuse`` takes the older checkout's and the no-form-up reports from an earlier run into OUTDIR.
CASE: a bundled scenario name (scenario1..4) or a generated layout ``FAMILY-SEED``
(``layouts.write_layouts``: ``corridor-0``, ``dense-1``); default: all of those six.
Each run is ``mission-planner demo CASE --followers 3 --no-plots`` (lock-step: the figures do
not depend on the machine's load). Prints one row per case and code version.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mission_planner.layouts import write_layouts  # noqa: E402
from mission_planner.procs import free_udp_port_block  # noqa: E402
from mission_planner.scenario import load_scenario  # noqa: E402

CASES = ("scenario1", "scenario2", "scenario3", "scenario4", "corridor-0", "dense-1")


def case_path(case: str, d: Path) -> Path:
    """The scenario file of a case (a generated layout is written into ``d``)."""
    if case.startswith("scenario"):
        return ROOT / "missions" / f"{case}.toml"
    fam, seed = case.rsplit("-", 1)
    (p,) = write_layouts([(fam, 1)], d, int(seed))
    return p


def run(path: Path, out: Path, code: Path | None, *extra: str, reuse: bool = False) -> dict:
    """One lock-step demo; its report (``code``: run that checkout's package instead; ``reuse``:
    an earlier run's report in ``out``, if there is one -- a lock-step run repeats exactly)."""
    if reuse and (out / "report.json").exists():
        return json.loads((out / "report.json").read_text())
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    cmd = [sys.executable, "-m", "mission_planner.cli", "demo", str(path), "--followers", "3", "--no-plots",
           "--out", str(out), "--base-port", str(free_udp_port_block(4)), *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out.parent, timeout=1200)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return json.loads((out / "report.json").read_text())


def _f(x, fmt: str = "{:.0f}") -> str:
    return "-" if x is None else fmt.format(x)


def row(case: str, who: str, rep: dict, ref_s: float, buffer_m: float) -> str:
    fu = rep.get("form_up") or {}
    fs = rep["followers"]
    per = lambda key: " / ".join(_f(f[key]) for f in fs)  # noqa: E731
    joined = all(f["joined_before_shell"] and f["joined_before_slot_shell"] for f in fs)
    return " | ".join([
        case, who, _f(rep["sim_time_s"]), _f(rep["sim_time_s"] - ref_s),
        f"{_f(fu.get('arrived_s'))}-{_f(fu.get('released_s'))} (ready {_f(fu.get('ready_s'))})",
        _f(rep.get("rejoined_s")), per("join_time_s"),
        f"{_f(rep['first_shell_entry_s'])} / {_f(rep['first_slot_shell_entry_s'])}",
        "yes" if joined else "NO", per("formation_rms_m"), per("formation_rms_settled_m"),
        _f(min(f["min_threat_distance_m"] for f in fs)), _f(min(f["min_separation_overall_m"] for f in fs)),
        f"{_f(rep['leader']['min_threat_distance_m'])} / {buffer_m:.0f}", str(rep["threat_entries"])])


HEADER = ("case | code | sim s | cost s | orbit (s) | back on path s | joins s | leader / slot shell s | "
          "joined first | RMS window m | settled RMS m | min threat m | min sep m | leader min / buffer m | entries")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("cases", nargs="*", default=list(CASES))
    ap.add_argument("--before", type=Path, help="an older checkout to compare with (its package dir)")
    ap.add_argument("--reuse", action="store_true",
                    help="take the older checkout's and the no-form-up runs from OUTDIR where they exist")
    a = ap.parse_intermixed_args()
    a.out.mkdir(parents=True, exist_ok=True)
    print("| " + HEADER + " |")
    print("|" + "---|" * len(HEADER.split("|")))
    with ThreadPoolExecutor(2) as pool:
        for case in a.cases:
            d = a.out / case
            d.mkdir(exist_ok=True)
            path = case_path(case, d)
            jobs = {"this": pool.submit(run, path, d / "this", None)}
            if a.before is not None:
                jobs["before"] = pool.submit(run, path, d / "before", a.before.resolve(), reuse=a.reuse)
            ref = pool.submit(run, path, d / "no-form-up", None, "--no-form-up", reuse=a.reuse).result()
            buffer_m = load_scenario(path).planning_buffer
            for who in ("before", "this"):
                if who in jobs:
                    print("| " + row(case, who, jobs[who].result(), ref["sim_time_s"], buffer_m) + " |")
            print("| " + row(case, "no form-up", ref, ref["sim_time_s"], buffer_m) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
