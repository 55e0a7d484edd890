"""End to end: the default form-up on a generated layout, three followers, in the closed loop.

`mission-planner demo` as a user runs it (lock-step, real SITL, real follower processes over
UDP): the leader flies the tangent way in, orbits until every follower holds its orbit station,
leaves on the tangent and an arc onto the path. Asserted on the report, the bounds of the
formation work: every follower joined before the leader's first shell entry and before any slot
first comes within the shell after the release; the leader's flown track >= the planning buffer
- 20 m from every threat surface; every follower >= 200 m from every threat surface and >= 50 m
from every other aircraft; formation RMS from the first shell entry (with none: from the end of the
form-up) <= 60 m; settled RMS <= 30 m for every slot, the echeloned third included (the slot
preview of the leader's plan); no threat entry.

The layout: the first of the `corridor` family (a 14 x 10 km box, not the bundled one, with its
own random aircraft). Its flight is short (about 510 sim-s), which keeps the test lean.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mission_planner.layouts import write_layouts
from mission_planner.procs import free_udp_port_block
from mission_planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(700)     # hang guard: the run takes ~20 s on an idle machine
def test_default_form_up_joins_before_the_first_threat_and_holds_the_bounds(tmp_path):
    (path,) = write_layouts([("corridor", 1)], tmp_path, first_seed=0)
    sc = load_scenario(path)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mission_planner.cli", "demo", str(path), "--followers", "3",
           "--no-plots", "--out", str(out), "--base-port", str(free_udp_port_block(4))]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["mission_completed"] and rep["threat_entries"] == 0
    fu = rep["form_up"]
    assert fu is not None and fu["reason"] == "every follower in its slot" and fu["missing_followers"] == []
    assert fu["released_s"] > fu["arrived_s"]
    # the leader flies what was planned: within 20 m of the planning buffer at worst
    assert rep["leader"]["min_threat_distance_m"] >= sc.planning_buffer - 20.0, rep["leader"]
    for f in rep["followers"]:
        assert f["joined"] and f["joined_before_shell"] and f["joined_before_slot_shell"], f
        assert f["join_time_s"] <= fu["released_s"] + 60.0, f
        assert f["min_threat_distance_m"] >= 200.0 and f["min_separation_overall_m"] >= 50.0, f
        assert f["formation_rms_m"] <= 60.0, f
    # settled RMS <= 30 m for every slot, the echeloned third (424 m out) too: with the slot
    # preview (the leader's plan) 18 / 25 / 24 m; without it (the steady-turn feed-forward alone,
    # the main branch of 2026-12-15) 34 / 18 / 51 m; with k_p = 0.12 and the preview's window
    # 11.25 s back, 15 s ahead 14 / 20 / 26 m (docs/formation.md)
    settled = [f["formation_rms_settled_m"] for f in rep["followers"]]
    assert max(settled) <= 30.0, settled
