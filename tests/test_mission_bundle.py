"""The bundled planned missions (missions/scenarioN.plan|.waypoints) are current, and the plan
command writes the same files through its output dispatch."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from mission_planner.bundle import (BUNDLE_ITERATIONS, BUNDLE_SEED, MISSIONS_DIR,
                                   bundled_mission_texts)
from mission_planner.mission_files import read_mission

BIN = Path(sys.executable).parent


def test_bundled_missions_are_not_stale():
    fresh = bundled_mission_texts()
    assert len(fresh) == 2 * len(list(MISSIONS_DIR.glob("scenario*.toml")))
    stale = [p.name for p, text in fresh.items()
             if not p.exists() or p.read_text(encoding="utf-8") != text]
    assert not stale, f"stale bundled missions {stale}: run `mission-planner regen-missions`"
    for p in fresh:
        m = read_mission(p)                       # and each one reads back
        assert len(m.items) > 3 and m.home is not None


def test_plan_command_writes_mission_files(tmp_path):
    wpl, plan = tmp_path / "m.waypoints", tmp_path / "m.plan"
    r = subprocess.run([str(BIN / "mission-planner"), "plan", str(MISSIONS_DIR / "scenario2.toml"),
                        "--seed", str(BUNDLE_SEED), "--iterations", str(BUNDLE_ITERATIONS),
                        "-o", str(wpl), "-o", str(plan)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert wpl.read_text() == (MISSIONS_DIR / "scenario2.waypoints").read_text()
    assert plan.read_text() == (MISSIONS_DIR / "scenario2.plan").read_text()


def test_regen_check_reports_a_stale_file(tmp_path):
    import shutil
    for f in MISSIONS_DIR.glob("scenario1.*"):
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "scenario1.plan").write_text("{}")
    r = subprocess.run([str(BIN / "mission-planner"), "regen-missions", "--check", "--dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "stale:" in r.stdout and "scenario1.plan" in r.stdout and "waypoints" not in r.stdout
    assert (tmp_path / "scenario1.plan").read_text() == "{}"          # --check writes nothing
