"""Planning: flyable-by-construction properties, determinism, edge cases, CLI (no timing targets)."""
from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from mission_planner.cli import main
from mission_planner.errors import InputError, PlanningError
from mission_planner.planning import Plan, plan_path
from mission_planner.planning.smooth import curvature, smooth_path
from mission_planner.planning.tree import make_edge_check
from mission_planner.scenario import load_scenario, scenario_from_dict

MISSIONS = Path(__file__).resolve().parent.parent / "missions"


def _base(threats: list[dict], start=(1500, 2000, 800), goal=(9210, 16200, 1500)) -> dict:
    return {"name": "t", "world": {"size_m": [15000, 20000, 5000],
                                   "home": {"lat": -35.36, "lon": 149.16, "alt_amsl_m": 584.0}},
            "mission": {"start_m": list(start), "goal_m": list(goal), "planning_buffer_m": 200},
            "threats": threats}


def _check_flyable(plan: Plan, sc) -> None:
    ac = sc.aircraft
    w = sc.world.inflated(plan.buffer_m)
    for name in ("raw", "pruned", "smooth", "waypoints"):
        p = getattr(plan, name)
        np.testing.assert_allclose(p[0], sc.start)
        np.testing.assert_allclose(p[-1], sc.goal)
        assert np.all(w.segment_clear(p[:-1], p[1:])), f"{name} not clear"
        d = np.diff(p, axis=0)
        h = np.hypot(d[:, 0], d[:, 1])
        assert np.all(d[:, 2] <= h * ac.climb_gradient + 1e-6), f"{name} climbs too steeply"
        assert np.all(-d[:, 2] <= h * ac.sink_gradient + 1e-6), f"{name} sinks too steeply"
    assert plan.metrics["min_clearance_m"] > 0
    if plan.planner == "hybrid" and len(plan.smooth) > 2:
        # Independent of the reported metric: the circle through three consecutive samples.
        a, b, c = plan.smooth[:-2], plan.smooth[1:-1], plan.smooth[2:]
        ab, bc, ca = (np.linalg.norm(v, axis=1) for v in (b - a, c - b, a - c))
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        k3 = 2.0 * area2 / np.maximum(ab * bc * ca, 1e-9)
        assert k3.max() <= ac.kappa_max * 1.02, "sampled curve turns tighter than kappa_max"
    if plan.planner == "hybrid":
        # A returned plan is flyable: no corner left unsmoothed, curvature within the bank limit.
        assert plan.metrics["smoothing_failed_segments"] == 0
        assert plan.metrics["max_curvature"] <= ac.kappa_max


@pytest.fixture(scope="module")
def sc1():
    return load_scenario(MISSIONS / "scenario1.toml")


@pytest.mark.parametrize("planner", ["hybrid", "improved", "rrtstar", "rrt"])
def test_paths_clear_and_climbable(sc1, planner):
    # Basic RRT stops at its first path, whose iteration count has a long tail: give it room.
    plan = plan_path(sc1, planner, seed=3, iterations=30000 if planner == "rrt" else 1500)
    _check_flyable(plan, sc1)
    assert plan.metrics["first_iterations"] >= 1


threat_st = st.tuples(st.floats(3000, 12000), st.floats(4000, 15000), st.floats(600, 2000),
                      st.sampled_from(["radar", "aaa"]))


PROPERTY_EXAMPLES = 6
#: planned examples the property needs (measured: 39 of 40 valid random layouts plan in 800
#: iterations), so that it cannot pass on layouts that all fail to plan
MIN_PLANNED = 4


def test_property_every_returned_path_is_clear():
    outcomes: Counter = Counter()

    @settings(max_examples=PROPERTY_EXAMPLES, deadline=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
    @given(st.lists(threat_st, min_size=1, max_size=4), st.integers(0, 1000))
    def check(threats, seed):
        ts = [{"kind": k, "name": f"T{i}", "center_m": [x, y, 0], "radius_m": r,
               **({"height_m": 4000} if k == "aaa" else {})} for i, (x, y, r, k) in enumerate(threats)]
        try:
            sc = scenario_from_dict(_base(ts))
        except InputError:
            reject()                      # start or goal inside a threat: not a planning case
        try:
            plan = plan_path(sc, "hybrid", seed=seed, iterations=800)
        except PlanningError:
            outcomes["no path"] += 1
            return
        _check_flyable(plan, sc)
        outcomes["planned"] += 1

    check()
    assert outcomes["planned"] >= MIN_PLANNED, outcomes


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10_000), st.booleans())
def test_property_random_layouts_give_flyable_plans(layout_seed, formation_aware):
    """The general case: every plan on a random layout is flyable, whatever the seed."""
    from mission_planner.formation import random_layout

    sc = random_layout(load_scenario(MISSIONS / "scenario1.toml"), layout_seed)
    plan = plan_path(sc, "hybrid", seed=layout_seed, iterations=400, formation_aware=formation_aware)
    _check_flyable(plan, sc)


@pytest.mark.parametrize("layout_seed", [0, 1])
def test_random_layouts_within_a_wall_time_budget(layout_seed):
    """What the demo does: a 1 s budget, formation-aware, must give a flyable plan."""
    from mission_planner.formation import random_layout

    sc = random_layout(load_scenario(MISSIONS / "scenario2.toml"), 100 + layout_seed)
    plan = plan_path(sc, "hybrid", seed=layout_seed, budget_s=1.0, formation_aware=True)
    _check_flyable(plan, sc)


def test_smoothing_respects_curvature_bound(sc1):
    ac = sc1.aircraft
    edge = make_edge_check(sc1.world.inflated(201.0), ac.climb_gradient, ac.sink_gradient)
    # A zig-zag far from threats: every piece that is not reported failed obeys kappa_max.
    w = np.array([[1000, 15000, 1000], [3000, 15500, 1050], [5000, 15000, 1100], [5400, 15300, 1100],
                  [7000, 17000, 1200], [9000, 17500, 1300]], float)
    sm = smooth_path(w, edge, ac.kappa_max)
    t = np.linspace(0, 1, 400)
    for i, c in enumerate(sm.controls):
        if i not in sm.failed:
            assert curvature(c, t).max() <= ac.kappa_max * 1.01
    assert np.all(sm.point_kappa[np.isfinite(sm.point_kappa)] <= ac.kappa_max)


def test_deterministic_per_seed(sc1):
    a = plan_path(sc1, "hybrid", seed=11, iterations=1000)
    b = plan_path(sc1, "hybrid", seed=11, iterations=1000)
    c = plan_path(sc1, "hybrid", seed=12, iterations=1000)
    np.testing.assert_array_equal(a.raw, b.raw)
    np.testing.assert_array_equal(a.smooth, b.smooth)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert not (a.raw.shape == c.raw.shape and np.array_equal(a.raw, c.raw))


def test_straight_line_clear_is_returned_at_once():
    sc = scenario_from_dict(_base([{"kind": "radar", "name": "R", "center_m": [12000, 3000, 0], "radius_m": 1000}]))
    plan = plan_path(sc, "hybrid", seed=0, budget_s=5.0)
    assert plan.metrics["straight_line"] and plan.metrics["iterations"] == 0
    assert len(plan.raw) == 2 and len(plan.waypoints) == 2
    assert plan.metrics["time_s"] < 1.0      # "at once": no tree was grown
    _check_flyable(plan, sc)


def test_json_round_trip(sc1, tmp_path):
    plan = plan_path(sc1, "hybrid", seed=1, iterations=600)
    back = Plan.from_json(plan.to_json())
    for k in ("raw", "pruned", "smooth", "waypoints"):
        np.testing.assert_allclose(getattr(back, k), getattr(plan, k), atol=1e-3)
    assert back.metrics["n_waypoints"] == len(plan.waypoints) and back.seed == 1


def _walled(tmp_path: Path) -> Path:
    """Goal enclosed: climbing over the AAA ring is beyond the climb gradient."""
    ring = [{"kind": "aaa", "name": f"A{i}", "center_m": [9210 + 2500 * math.cos(a), 16200 + 2500 * math.sin(a), 0],
             "radius_m": 900, "height_m": 4800} for i, a in enumerate(np.linspace(0, 2 * np.pi, 9)[:-1])]
    text = ["name = 'walled'", "[world]", "size_m = [15000, 20000, 5000]",
            "home = { lat = -35.36, lon = 149.16, alt_amsl_m = 584.0 }", "[mission]",
            "start_m = [1500, 2000, 800]", "goal_m = [9210, 16200, 1500]", "planning_buffer_m = 200"]
    for t in ring:
        text += ["[[threats]]", "kind = 'aaa'", f"name = '{t['name']}'", f"center_m = {t['center_m']}",
                 "radius_m = 900", "height_m = 4800"]
    p = tmp_path / "walled.toml"
    p.write_text("\n".join(text))
    return p


def test_unreachable_exit_3_and_no_file(tmp_path, capsys):
    scen = _walled(tmp_path)
    out = tmp_path / "plan.json"
    rc = main(["plan", str(scen), "--iterations", "400", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 3
    assert "walled" in err and "400 iterations" in err
    assert not out.exists() and not list(tmp_path.glob(".plan.json*"))


def test_cli_plan_json_and_png(tmp_path, capsys):
    out, png = tmp_path / "p.json", tmp_path / "p.png"
    rc = main(["plan", str(MISSIONS / "scenario1.toml"), "--iterations", "800", "--seed", "2",
               "-o", str(out), "-o", str(png)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["planner"] == "hybrid" and len(d["waypoints"]) == d["metrics"]["n_waypoints"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, code, needle", [
    (["plan", "missing.toml", "-o", "x.json"], 2, "missing.toml"),
    (["plan", str(MISSIONS / "scenario1.toml"), "-o", "x.txt"], 2, "unknown output format"),
    (["plan", str(MISSIONS / "scenario1.toml"), "--budget-s", "-1", "-o", "x.json"], 2, "--budget-s"),
    (["bench", str(MISSIONS / "scenario1.toml"), "--planners", "foo"], 2, "foo"),
])
def test_cli_bad_input(argv, code, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == code
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_bench_json_contract(tmp_path, capsys):
    from mission_planner.planning.bench import Task, run_task, summarise

    tasks = [Task(str(MISSIONS / "scenario1.toml"), p, s, None, 300) for p in ("rrt", "hybrid") for s in (0, 1)]
    recs = summarise([run_task(t) for t in tasks])
    keys = {"scenario", "planner", "runs", "success_rate", "mean_length_m", "std_length_m",
            "mean_first_iterations", "mean_first_time_s", "mean_time_s", "min_clearance_m"}
    assert len(recs) == 2 and all(keys <= set(r) for r in recs)
    assert all(r["runs"] == 2 for r in recs)


def test_ompl_reference_runs():
    pytest.importorskip("ompl")
    from mission_planner.planning.ompl_ref import run_ompl

    sc = load_scenario(MISSIONS / "scenario1.toml")
    r = run_ompl(sc, "RRTstar", seed=0, budget_s=0.3)
    assert r["ok"] and r["min_clearance_m"] > 0 and r["error"] == ""
    # The first-path time is when the first solution appeared, not the end of the budget.
    assert r["first_time_s"] is not None and r["first_time_s"] < 0.5 * 0.3 <= r["time_s"]
