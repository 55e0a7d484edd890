"""The demo's wall time by phase: another tree's state and this one, one run after the other.

    git archive main | tar -x -C /tmp/before
    python -m tests.demo_wall_phases /tmp/before [--runs s1f1,s1f3] [--pairs 3] [--out DIR]

Each pair runs the other tree (``PYTHONPATH=BEFORE``) and this one one after the other (the
order alternates from pair to pair), each from a neutral working directory on free ports, so
that on a 2-core machine a run has the machine to itself apart from other jobs; the load average
is printed with each run. The phases come from ``report.json``'s ``timing`` (which both trees
write): the command's whole wall time (measured here, from the process's start to its exit),
``plan_wall_s``, ``launch_wall_s`` (the rest of the start-up: run_demo's start to the leader's
mission start, the plan excluded), ``flight_wall_s``, and what is left of ``wall_time_s`` (the
stop and the report) and of the command (its interpreter's start, imports, and exit outside
run_demo). Then whether the two reports agree apart from their wall-clock figures, and whether
tracks.kml and mission.plan are byte for byte the same. Not a test: it takes minutes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mission_planner.procs import free_udp_port_block  # noqa: E402

RUNS = {
    "s1f1": ("missions/scenario1.toml", ["--followers", "1"]),
    "s1f3": ("missions/scenario1.toml", ["--followers", "3"]),
}


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def _run(tree: Path, scenario: str, extra: list[str], out: Path) -> dict:
    """One demo command; its figures (wall s of the command, CPU s of it and its children)."""
    port = free_udp_port_block(1 + int(extra[extra.index("--followers") + 1]))
    argv = [sys.executable, "-m", "mission_planner.cli", "demo", str(REPO / scenario), *extra,
            "--no-plots", "--base-port", str(port), "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    load = _load()
    t0 = time.monotonic()
    with open(out.with_suffix(".log"), "w") as log:
        p = subprocess.Popen(argv, cwd=out.parent, env=env, stdout=log, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(p.pid, 0)
    wall = time.monotonic() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    report = json.loads((out / "report.json").read_text())
    return {"wall": wall, "load": load, "report": report, "dir": out, "cpu": ru.ru_utime + ru.ru_stime}


def _same(a: dict, b: dict) -> bool:
    strip = lambda r: {k: v for k, v in r.items() if k not in ("timing", "wall_time_s")}   # noqa: E731
    return strip(a) == strip(b)


def _row(name: str, tag: str, r: dict, same: str) -> str:
    t = r["report"]["timing"]
    cmd, rd = r["wall"], t["wall_time_s"]
    plan, launch, fly = t["plan_wall_s"], t["launch_wall_s"], t["flight_wall_s"]
    stop = rd - plan - launch - fly
    return (f"| {name} | {tag} | {r['load']} | {cmd:.2f} | {cmd - rd:.2f} | {plan:.2f} | {launch:.2f} "
            f"| {fly:.2f} | {stop:.2f} | {cmd - fly:.2f} | {r['cpu']:.2f} | {same} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="the other tree (e.g. main, unpacked with git archive)")
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--pairs", type=int, default=2, help="pairs per run (the order alternates)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="wall-phases-"))
    out.mkdir(parents=True, exist_ok=True)
    print("| run | state | load | command s | outside run_demo s | plan s | launch s | flight s "
          "| stop + report s | outside the flight s | CPU s (all processes) | same as the other |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.runs.split(","):
        scenario, extra = RUNS[name]
        for k in range(a.pairs):
            trees = [("before", a.before), ("this", REPO)]
            if k % 2:
                trees.reverse()
            got = {tag: _run(tree, scenario, extra, out / f"{name}-{k}-{tag}") for tag, tree in trees}
            rb, ra = got["before"], got["this"]
            files = all((rb["dir"] / f).read_bytes() == (ra["dir"] / f).read_bytes()
                        for f in ("tracks.kml", "mission.plan"))
            same = ("report" if _same(rb["report"], ra["report"]) else "report differs") \
                + (", kml+plan" if files else ", files differ")
            for tag, _ in trees:
                print(_row(name, "before" if tag == "before" else "this", got[tag], same), flush=True)
    print(f"(outputs in {out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
