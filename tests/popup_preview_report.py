"""The followers after a pop-up replan, from `mission-planner demo` output folders: per follower,
the slot error (RMS and max) from the replan (when the pop-up became known) over ``--window``
sim-s and to the end of the flight, and its nearest approach to the pop-up's surface after it.

    python tests/popup_preview_report.py [--window 120] OUT_DIR [OUT_DIR ...]
    python tests/popup_preview_report.py --write-scenario DIR      # the measured case


(docs/threat-announce.md, "The follower's plan after a replan", was measured with it.)
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def write_scenario(folder: Path) -> Path:
    """``popup-late.toml``: ``popup_cases``' base layout on a longer route, its pop-up appearing
    ahead of the formation after the form-up's release."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from popup_cases import BASE, START

    text = BASE.format(name="popup-late", kind="aaa", warning=2000.0, sx=START[0], sy=START[1], sz=START[2],
                       gx=2500.0, gy=28000.0, gz=600.0)
    text = text.replace("size_m = [9000, 14000, 3000]", "size_m = [12000, 32000, 3000]")
    text += ('\n[[threats]]\nkind = "aaa"\nname = "P1"\ncenter_m = [2300, 20000, 0]\nradius_m = 900\n'
             "height_m = 2500\nappears_at_s = 459\n")
    path = Path(folder) / "popup-late.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def follower_figures(out: Path, window_s: float) -> list[dict]:
    """One dict per follower of the demo run in ``out``."""
    rep = json.loads((out / "report.json").read_text())
    (pop,) = rep["popups"]
    known = pop["known_sim_s"]
    rows = []
    for i, ac in enumerate(pop["aircraft"][1:]):
        log = list(csv.DictReader(open(out / f"follower{i + 1}.csv")))
        t = np.array([float(r["t_s"]) for r in log])
        e = np.array([float(r["slot_error_m"]) for r in log])
        win = (t >= known) & (t <= known + window_s)
        rest = t >= known
        rows.append({"follower": i + 1, "known_s": known,
                     "rms_window_m": float(np.sqrt(np.mean(e[win] ** 2))), "max_window_m": float(e[win].max()),
                     "rms_rest_m": float(np.sqrt(np.mean(e[rest] ** 2))), "max_rest_m": float(e[rest].max()),
                     "min_popup_m": ac.get("min_after_known_m"), "entries": ac.get("entries")})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=120.0, metavar="S")
    ap.add_argument("--write-scenario", type=Path, metavar="DIR", help="write popup-late.toml into DIR and stop")
    ap.add_argument("outs", nargs="*", type=Path)
    a = ap.parse_args(argv)
    if a.write_scenario is not None:
        print(write_scenario(a.write_scenario))
        return 0
    print(f"{'run':<28} {'f':>2} {'known s':>8} {'rms win':>8} {'max win':>8} {'rms rest':>9} "
          f"{'max rest':>9} {'min pop-up m':>13}")
    for out in a.outs:
        for r in follower_figures(out, a.window):
            print(f"{out.name:<28} {r['follower']:>2} {r['known_s']:>8.1f} {r['rms_window_m']:>8.1f} "
                  f"{r['max_window_m']:>8.1f} {r['rms_rest_m']:>9.1f} {r['max_rest_m']:>9.1f} "
                  f"{r['min_popup_m']:>13.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
