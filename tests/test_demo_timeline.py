"""The demo's start-up pieces outside the flight: its wall-clock timeline, and the plan made in a
forked process of its own (``demo._plan_aside``) -- the same plan, lines and errors as made here."""
from __future__ import annotations

import io
import pickle
import sys
import time
from pathlib import Path

import pytest

from mission_planner.demo import DemoConfig, Timeline, _plan, _plan_aside, format_timeline, process_start_monotonic
from mission_planner.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fresh_process import fork_or_rerun  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_timeline_is_from_the_process_start_and_sorted():
    start = process_start_monotonic()
    assert start is not None and start <= time.monotonic()      # Linux /proc
    tl = Timeline()
    now = time.monotonic()
    tl.mark("second", 12.5, at=now + 0.2)
    tl.mark("first", at=now + 0.1)
    rows = tl.rows()
    assert [r["event"] for r in rows] == ["demo: process started", "first", "second"]
    assert rows[0]["t_s"] == 0.0 and rows[1]["t_s"] > 0.1 and rows[2]["sim_s"] == 12.5
    text = format_timeline(rows).splitlines()
    assert text[0].split() == ["wall", "s", "+s", "event"]
    assert text[3].endswith("second  (sim t=12.5 s)")
    step = float(text[3].split()[1])
    assert step == pytest.approx(0.1, abs=2e-3)                 # the step since the line before


def test_plan_made_aside_is_the_plan_made_here(tmp_path):
    """The forked planner's result, printed lines and mission.plan are those of ``_plan`` run in
    this process; its CPU is reported; a failing plan fails with the error it has here."""
    if not fork_or_rerun(f"{__file__}::test_plan_made_aside_is_the_plan_made_here"):
        return
    cfg = DemoConfig(scenario=ROOT / "missions" / "scenario1.toml", followers=1, iterations=30)
    sc = load_scenario(cfg.scenario)
    here, aside = tmp_path / "here", tmp_path / "aside"
    here.mkdir(), aside.mkdir()
    said_here, said_aside = io.StringIO(), io.StringIO()
    plan, mission, max_s, fu = _plan(cfg, sc, here, said_here)
    tl = Timeline()
    plan2, mission2, max_s2, fu2 = _plan_aside(cfg, sc, aside, said_aside, tl)()
    assert (plan2.smooth == plan.smooth).all() and plan2.metrics["n_waypoints"] == plan.metrics["n_waypoints"]
    assert max_s2 == max_s and (fu2 is None) == (fu is None)
    assert (aside / "mission.plan").read_bytes() == (here / "mission.plan").read_bytes()
    strip = lambda text: [ln for ln in text.splitlines() if " ms" not in ln]   # noqa: E731 (wall ms)
    assert strip(said_aside.getvalue()) == strip(said_here.getvalue()) and said_here.getvalue()
    assert tl.planner_cpu_s is not None and tl.planner_cpu_s > 0
    # what comes back names no class of the planner's: unpickling it does not import scipy
    seen: set[str] = set()

    class Recording(pickle.Unpickler):
        def find_class(self, module, name):
            seen.add(module)
            return super().find_class(module, name)

    Recording(io.BytesIO(pickle.dumps((plan2, mission2, max_s2, fu2)))).load()
    assert not [m for m in seen if m.startswith(("mission_planner.planning", "scipy"))], seen
    assert "plan: path planned" in [r["event"] for r in tl.rows()]
    bad = DemoConfig(scenario=cfg.scenario, followers=1, iterations=30, planner="bogus")
    with pytest.raises(ValueError, match="unknown planner 'bogus'"):
        _plan_aside(bad, sc, aside, io.StringIO(), Timeline())()
