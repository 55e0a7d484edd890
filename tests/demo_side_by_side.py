"""Before/after table of the demo: another tree's state and this one, side by side.

    git archive main | tar -x -C /tmp/before
    python -m tests.demo_side_by_side /tmp/before [--runs s1f1,s1f3,cor0,s1f3rt] [--out DIR]

Each run is started twice at once -- the other tree (``PYTHONPATH=BEFORE``) and this one, each on
its own ports, from a neutral working directory so that neither imports the other's files --
one pair at a time; the load average is printed before and after each pair (a lock-step demo
keeps about one core busy, so on two cores the two of a pair share the machine fairly, and the
CPU seconds are the figures to compare when other jobs load it). Figures from each
``report.json`` (``timing``), the demo command's whole wall time measured here. Not a test: it
takes minutes.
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

#: name -> (scenario, extra demo arguments); ``cor0`` is the generated corridor layout, seed 0
RUNS = {
    "s1f1": ("missions/scenario1.toml", ["--followers", "1"]),
    "s1f3": ("missions/scenario1.toml", ["--followers", "3"]),
    "cor0": ("corridor-0", ["--followers", "3"]),
    "s1f3rt": ("missions/scenario1.toml", ["--followers", "3", "--realtime", "--speedup", "20"]),
}


def _load() -> str:
    """The 1-minute load average."""
    return Path("/proc/loadavg").read_text().split()[0]


def _pair(name: str, scenario: str, extra: list[str], before: Path, out: Path) -> list[dict]:
    procs = []
    for k, (tag, pythonpath, port) in enumerate((("before", str(before), 23600), ("after", str(REPO), 23700))):
        d = out / f"{name}-{tag}"
        env = {**os.environ, "PYTHONPATH": pythonpath}
        argv = [sys.executable, "-m", "mission_planner.cli", "demo", scenario, *extra, "--no-plots",
                "--base-port", str(port), "--out", str(d)]
        log = open(out / f"{name}-{tag}.log", "w")
        procs.append((tag, d, time.monotonic(), subprocess.Popen(argv, cwd=out, env=env, stdout=log,
                                                                  stderr=subprocess.STDOUT)))
    walls: dict[str, float] = {}
    while len(walls) < len(procs):          # each one's own end, whichever ends first
        for tag, _, t0, p in procs:
            if tag not in walls and p.poll() is not None:
                walls[tag] = time.monotonic() - t0
        time.sleep(0.05)
    return [{"tag": tag, "wall": walls[tag], "report": json.loads((d / "report.json").read_text()), "dir": d}
            for tag, d, _, _ in procs]


def _same(a: dict, b: dict) -> bool:
    strip = lambda r: {k: v for k, v in r.items() if k not in ("timing", "wall_time_s")}   # noqa: E731
    return strip(a) == strip(b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="the other tree (e.g. main, unpacked with git archive)")
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="side-by-side-"))
    out.mkdir(parents=True, exist_ok=True)
    if "cor0" in a.runs:
        sys.path.insert(0, str(REPO))
        from mission_planner.layouts import write_layouts
        write_layouts([("corridor", 1)], out, 0)
    print("| run | state | load before / after | sim s | wall s (command) | launch s | flight sim/wall "
          "| CPU each follower | sitl-sim | demo | reports |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.runs.split(","):
        scenario, extra = RUNS[name]
        scenario = str(out / f"{scenario}.toml") if scenario == "corridor-0" else str(REPO / scenario)
        l0 = _load()
        rows = _pair(name, scenario, extra, a.before.resolve(), out)
        l1 = _load()
        same = "identical" if _same(rows[0]["report"], rows[1]["report"]) else "differ"
        for r in rows:
            t = r["report"]["timing"]
            cpu = t["cpu_s"]
            f = [v for k, v in cpu.items() if k.startswith("follower")]
            print(f"| {name} | {r['tag']} | {l0} / {l1} | {r['report']['sim_time_s']:.1f} | {r['wall']:.1f} "
                  f"| {t['launch_wall_s']:.2f} | {t['flight_sim_per_wall']:.1f} "
                  f"| {min(f):.2f}-{max(f):.2f} | {cpu['sitl-sim']:.2f} | {cpu['demo']:.2f} | {same} |", flush=True)
    print(f"(outputs in {out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
