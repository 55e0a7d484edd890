"""Two trees' lock-step demos side by side: the same runs, one pair at a time, a table of both.

    git archive main | tar -x -C /tmp/prev
    python tests/sitl/measure_pair.py --prev /tmp/prev [--runs s1f3,s1f1,cor3,s1f3rt] [--out DIR]
    python tests/sitl/measure_pair.py --prev /tmp/prev --fingerprint

``--fingerprint`` runs ``phases/fingerprint.py`` (a scripted in-process lock-step run, digest of
every datagram and state) with each tree's ``sitl_sim``, PX4 and ArduPilot flavours, and says
whether the digests agree: the check that a change to the simulator's hot paths left its output
the same bit for bit (the demo's reports also depend on the other processes' scheduling).

For each run the previous tree (``PYTHONPATH=PREV``, so its ``mission_planner`` and
``sitl_sim`` are imported) and this one start ``mission-planner demo ... --no-plots`` at the same
moment on their own ports, so both see the same machine load; the table has each
``report.json``'s sim time, wall times and per-process CPU (``timing``), the load average over
the pair, and whether the two reports agree apart from the wall-clock figures. Runs: ``s1f3`` /
``s1f1`` scenario 1 with 3 / 1 followers, ``cor3`` the generated corridor layout (seed 0) with
3, ``s1f3rt`` the paced ``--realtime --speedup 20`` mode. A measuring tool, not a test.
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

ROOT = Path(__file__).resolve().parents[2]
RUNS = {
    "s1f3": (["missions/scenario1.toml", "--followers", "3"]),
    "s1f1": (["missions/scenario1.toml", "--followers", "1"]),
    "cor3": (["{corridor}", "--followers", "3"]),
    "s1f3rt": (["missions/scenario1.toml", "--followers", "3", "--realtime", "--speedup", "20"]),
}
WALL_KEYS = ("wall_time_s", "timing")


def _start(tree: Path | None, argv: list[str], out: Path, port: int) -> subprocess.Popen:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "mission_planner.cli", "demo", *argv, "--no-plots", "--out", str(out),
           "--base-port", str(port)]
    return subprocess.Popen(cmd, cwd=str(tree or ROOT), env=env, stdout=subprocess.DEVNULL,
                            stderr=open(out.with_suffix(".log"), "w"))


def _row(name: str, state: str, rep: dict, load: str, same: str) -> str:
    t = rep["timing"]
    cpu = t["cpu_s"]
    fol = [v for k, v in cpu.items() if k.startswith("follower")]
    sim_s = rep["sim_time_s"]
    flight_sim = sim_s / t["flight_wall_s"] if t.get("flight_wall_s") else float("nan")
    return (f"| {name} | {state} | {sim_s:.0f} | {t['wall_time_s']:.1f} | {t['launch_wall_s']:.1f} | "
            f"{t['flight_wall_s']:.1f} | {flight_sim:.0f} | {cpu['sitl-sim']:.2f} | "
            f"{min(fol):.2f}-{max(fol):.2f} | {cpu['demo']:.2f} | {load} | {same} |")


def fingerprints(prev: Path) -> int:
    """Both trees' ``fingerprint.py`` digests, per flavour; 0 if every pair agrees."""
    script = Path(__file__).resolve().parent / "phases" / "fingerprint.py"
    bad = 0
    for flavour in ("px4", "ardupilot"):
        digests = []
        for tree in (prev, ROOT):
            env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            out = subprocess.run([sys.executable, str(script), flavour], env=env, check=True, capture_output=True,
                                 text=True).stdout.split()
            digests.append(out[-1])
        same = digests[0] == digests[1]
        bad += not same
        print(f"{flavour}: prev {digests[0][:16]} this {digests[1][:16]} {'identical' if same else 'DIFFER'}")
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prev", type=Path, required=True, help="the previous tree (git archive of main)")
    ap.add_argument("--runs", default="s1f3,s1f1,cor3,s1f3rt")
    ap.add_argument("--out", type=Path, default=None, help="keep the reports here (default: a temp dir)")
    ap.add_argument("--ports", default="31000,32000", help="base ports: previous tree, this tree")
    ap.add_argument("--fingerprint", action="store_true",
                    help="compare the simulator's output bit for bit (phases/fingerprint.py) instead of demos")
    a = ap.parse_args()
    if a.fingerprint:
        return fingerprints(a.prev)
    out = a.out or Path(tempfile.mkdtemp(prefix="lockstep-pair-"))
    out.mkdir(parents=True, exist_ok=True)
    corridor = out / "corridor-0.toml"
    subprocess.run([sys.executable, "-c", "import sys; from mission_planner.layouts import write_layouts; "
                    "write_layouts([('corridor', 1)], sys.argv[1], 0)", str(out)], cwd=ROOT, check=True)
    ports = [int(p) for p in a.ports.split(",")]
    print("| run | state | sim s | wall s | launch s | flight s | flight sim/wall | CPU sitl-sim | "
          "CPU each follower | CPU demo | load avg | reports |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.runs.split(","):
        argv = [str(corridor) if x == "{corridor}" else x for x in RUNS[name]]
        argv = [str(ROOT / x) if x.startswith("missions/") else x for x in argv]
        dirs = [out / f"{name}-prev", out / f"{name}-new"]
        load0 = os.getloadavg()[0]
        procs = [_start(a.prev, argv, dirs[0], ports[0]), _start(None, argv, dirs[1], ports[1])]
        codes = [p.wait() for p in procs]
        load1 = os.getloadavg()[0]
        if any(codes):
            print(f"| {name} | exit codes {codes}: see {out}/*.log |")
            continue
        reps = [json.loads((d / "report.json").read_text()) for d in dirs]
        bare = [{k: v for k, v in r.items() if k not in WALL_KEYS} for r in reps]
        same = "identical" if bare[0] == bare[1] else "differ"
        load = f"{load0:.1f}-{load1:.1f}"
        for state, rep in zip(("prev", "new"), reps):
            print(_row(name, state, rep, load, same), flush=True)
        time.sleep(2)
    print(f"reports in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
