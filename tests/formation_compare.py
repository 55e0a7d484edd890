"""Before/after table of closed-loop formation runs: ``mission-planner demo LAYOUT --followers 3``
with this checkout and with another source tree (e.g. ``git archive main | tar -x -C DIR``), one
pair at a time (the two runs of a layout side by side, lock-step, so the load changes only the
wall time). ``--reuse`` reads back a side already in OUT (a lock-step run repeats to within a
metre or two of RMS: the telemetry's interleaving on a loaded machine still varies).

    python tests/formation_compare.py --before DIR --out OUT scenario1 scenario2 corridor-0 dense-1

A layout is a bundled scenario, a TOML file, or FAMILY-SEED (``layouts.write_layouts``: written
to OUT). Prints per layout and side: settled RMS per follower, RMS in the window, the joins
before the first shell entry, the closest threat surface, the closest pair, the threat
entries, the leader's closest threat surface and the mission's sim time (report.json of each
run, kept in OUT).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from mission_planner.layouts import FAMILIES, write_layouts
from mission_planner.procs import free_udp_port_block


def _scenario(name: str, out: Path) -> str:
    m = re.fullmatch(r"([a-z]+)-(\d+)", name)
    if m and m.group(1) in FAMILIES:
        (out / "layouts").mkdir(parents=True, exist_ok=True)
        return str(write_layouts([(m.group(1), 1)], out / "layouts", int(m.group(2)))[0])
    return name


def _cmd(scenario: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "mission_planner.cli", "demo", scenario, "--followers", "3", "--no-plots",
            "--out", str(out), "--base-port", str(free_udp_port_block(5))]


def _row(rep: dict) -> dict:
    fs = rep["followers"]

    def each(key: str, fmt: str = "{:.0f}") -> str:
        return " / ".join("-" if f.get(key) is None else fmt.format(f[key]) for f in fs)

    def settled(f: dict) -> str:
        # no settled figure: say over how long a window (all of it within SETTLE_S of a shell pass)
        if f.get("formation_rms_settled_m") is not None:
            return f"{f['formation_rms_settled_m']:.0f}"
        return "-" if f.get("formation_window_s") is None else f"- ({f['formation_window_s']:.0f} s)"
    return {"settled": " / ".join(settled(f) for f in fs), "window": each("formation_rms_m"),
            # before the leader's first shell entry and before a slot's (the formation's first threat)
            "joined": "yes" if all(f.get("joined_before_shell") is not False
                                   and f.get("joined_before_slot_shell") is not False for f in fs) else "NO",
            "threat": f"{min(f['min_threat_distance_m'] for f in fs):.0f}",
            "sep": f"{min(f['min_separation_overall_m'] for f in fs):.0f}",
            "entries": str(rep["threat_entries"]),
            "leader": f"{rep['leader']['min_threat_distance_m']:.0f}", "buffer": f"{rep['planning_buffer_m']:.0f}", "sim": f"{rep['sim_time_s']:.0f}",
            "worst": max((f.get("formation_rms_settled_m") or 0.0) for f in fs)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("layouts", nargs="+")
    ap.add_argument("--before", required=True, help="source tree of the 'before' side (its PYTHONPATH)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--reuse", action="store_true",
                    help="read a side back from OUT/LAYOUT/SIDE/report.json where it exists instead of re-running it")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    here = str(Path(__file__).resolve().parents[1])
    print("| layout | settled RMS before (m) | after | RMS in the window before | after | joined before the shell b/a "
          "| min threat b/a (m) | min separation, whole flight, b/a (m) | entries b/a "
          "| leader's min threat b/a (planning buffer) (m) | sim s b/a |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.layouts:
        sc = _scenario(name, out)
        runs = {}
        for side, tree in (("before", a.before), ("after", here)):
            d = out / Path(name).stem / side
            d.mkdir(parents=True, exist_ok=True)
            if a.reuse and (d / "report.json").exists():
                runs[side] = (None, d)
                continue
            env = {**os.environ, "PYTHONPATH": tree}
            runs[side] = (subprocess.Popen(_cmd(sc, d), stdout=open(d / "demo.log", "w"), stderr=subprocess.STDOUT,
                                           env=env, cwd=d), d)
        rows = {}
        for side, (proc, d) in runs.items():
            rc = 0 if proc is None else proc.wait(timeout=900)
            rows[side] = _row(json.loads((d / "report.json").read_text())) if rc == 0 else None
        b, f = rows["before"], rows["after"]
        if b is None or f is None:
            print(f"| {Path(name).stem} | run failed: before {'ok' if b else 'failed'}, after {'ok' if f else 'failed'} |")
            continue
        print(f"| {Path(name).stem} | {b['settled']} | **{f['settled']}** | {b['window']} | {f['window']} | "
              f"{b['joined']} / {f['joined']} | {b['threat']} / {f['threat']} | {b['sep']} / {f['sep']} | "
              f"{b['entries']} / {f['entries']} | {b['leader']} / {f['leader']} ({f['buffer']}) | {b['sim']} / {f['sim']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
