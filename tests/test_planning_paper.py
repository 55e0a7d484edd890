"""The paper's planners exactly (RRT*, goal-bias rule, first-blocked pruning, Bezier smoothing,
ablation), the seeded layout generator, the gap report, and the hybrid against the paper's three.
Deterministic (iteration budgets); no timing targets."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mission_planner.cli import main
from mission_planner.layouts import CLEAR_M, FAMILIES, generate_layout, layout_dict, layout_toml, parse_layouts
from mission_planner.planning import plan_path
from mission_planner.planning.bench import RunResult, gap_records, split_label
from mission_planner.planning.planner import BASELINE_GOAL_BIAS, PAPER_ALPHA, PAPER_GOAL_BIAS
from mission_planner.planning.prune import greedy_prune
from mission_planner.planning.sampling import make_goal_bias
from mission_planner.planning.smooth import bezier_controls, bezier_points
from mission_planner.scenario import load_scenario, scenario_from_dict

MISSIONS = Path(__file__).resolve().parent.parent / "missions"


@pytest.fixture(scope="module")
def sc1():
    return load_scenario(MISSIONS / "scenario1.toml")


@pytest.fixture(scope="module")
def improved(sc1):
    return plan_path(sc1, "improved", seed=4, iterations=1500)


def _subsequence(sub: np.ndarray, full: np.ndarray) -> bool:
    j = 0
    for p in sub:
        while j < len(full) and not np.array_equal(full[j], p):
            j += 1
        if j == len(full):
            return False
    return True


def test_improved_curve_lies_on_the_cubics_of_the_pruned_waypoints(improved):
    """Returned points are exactly B(t) of the paper's per-segment cubic on the pruned waypoints."""
    p = improved
    alphas = np.asarray(p.metrics["bezier_alphas"])
    assert len(alphas) == len(p.pruned) - 1
    assert np.all((alphas >= 0) & (alphas <= PAPER_ALPHA + 1e-12))       # alpha only lowered
    ctrl = bezier_controls(p.pruned, alphas)
    t = np.linspace(0.0, 1.0, 4001)
    dense = np.vstack([bezier_points(c, t) for c in ctrl])
    d = np.linalg.norm(p.smooth[:, None, :] - dense[None, :, :], axis=2).min(axis=1)
    # 4001 samples per cubic of <= a few km: the nearest one is within a metre of any curve point.
    assert d.max() < 1.0
    # ... and the curve passes through every pruned waypoint (P0 = W_i, P3 = W_{i+1}).
    for w in p.pruned:
        assert np.linalg.norm(p.smooth - w, axis=1).min() < 1e-6


def test_improved_prunes_its_raw_tree_path(improved):
    p = improved
    tree = {tuple(x) for x in np.asarray(p.tree_points).tolist()}
    assert all(tuple(x) in tree for x in p.raw[:-1].tolist())          # raw = tree nodes + goal
    assert _subsequence(p.pruned, p.raw) and len(p.pruned) < len(p.raw)
    assert p.metrics["improvements"] == ["goal-bias", "prune", "smooth"]
    assert p.goal_bias == PAPER_GOAL_BIAS


def test_first_blocked_pruning_is_the_papers_rule():
    """From P1 walk forward to the first Pk whose segment is blocked, keep P(k-1), repeat: a node
    seen again after a blocked one is not jumped to (that is the 'farthest' variant)."""
    pts = np.array([[float(i), 0.0, 0.0] for i in range(6)])
    blocked = {(0, 3), (2, 5)}

    def edge_ok(ax, ay, az, bx, by, bz) -> bool:
        return (int(ax), int(bx)) not in blocked

    first = greedy_prune(pts, edge_ok, rule="first-blocked")
    np.testing.assert_array_equal(first[:, 0], [0, 2, 4, 5])
    far = greedy_prune(pts, edge_ok, rule="farthest")
    np.testing.assert_array_equal(far[:, 0], [0, 5])


def test_goal_bias_rules():
    """uniform-per-iteration: p0 ~ U(0,1) each draw (50 % in effect); per-run: one p0 per run."""
    rng = np.random.default_rng(0)
    per_it = make_goal_bias("uniform-per-iteration", rng)
    u = rng.random(20000)
    share = np.mean([per_it.want_goal(float(x)) for x in u])
    assert abs(share - 0.5) < 0.02
    ps = [make_goal_bias("uniform-per-run", np.random.default_rng(s)).p for s in range(400)]
    assert abs(np.mean(ps) - 0.5) < 0.05 and min(ps) < 0.1 and max(ps) > 0.9
    b = make_goal_bias("uniform-per-run", np.random.default_rng(3))
    assert np.mean([b.want_goal(float(x)) for x in u]) == pytest.approx(b.p, abs=0.02)


def test_ablation_switches_each_improvement_off(sc1):
    kw = dict(seed=5, iterations=800)
    no_prune = plan_path(sc1, "improved", ablate=["prune"], **kw)
    np.testing.assert_array_equal(no_prune.pruned, no_prune.raw)
    no_smooth = plan_path(sc1, "improved", ablate=["smooth"], **kw)
    np.testing.assert_array_equal(no_smooth.smooth, no_smooth.pruned)
    assert no_smooth.metrics["improvements"] == ["goal-bias", "prune"]
    # All three off is the paper's standard RRT*: the same tree, the same raw path.
    bare = plan_path(sc1, "improved", ablate=["goal-bias", "prune", "smooth"], **kw)
    star = plan_path(sc1, "rrtstar", **kw)
    assert bare.goal_bias == star.goal_bias == f"fixed:{BASELINE_GOAL_BIAS:g}"
    np.testing.assert_array_equal(bare.raw, star.raw)
    with pytest.raises(ValueError, match="unknown improvement"):
        plan_path(sc1, "improved", ablate=["fillet"], **kw)
    with pytest.raises(ValueError, match="improved planner only"):
        plan_path(sc1, "hybrid", ablate=["prune"], **kw)


def test_every_planner_reports_the_same_three_stages(sc1):
    for pl in ("rrt", "rrtstar", "improved", "hybrid"):
        p = plan_path(sc1, pl, seed=2, iterations=30000 if pl == "rrt" else 600)
        m = p.metrics
        for k in ("length_raw_m", "length_pruned_m", "length_smooth_m"):
            assert math.isfinite(m[k]) and m[k] > 0
        assert m["length_m"] == m["length_smooth_m"]
        if pl in ("rrt", "rrtstar"):
            np.testing.assert_array_equal(p.pruned, p.raw)               # the paper prunes neither


@pytest.mark.parametrize("seed", [0, 1])
def test_hybrid_matches_or_beats_the_papers_planners(sc1, seed):
    """Same iteration budget, same constraints: the hybrid's flyable curve is the shortest."""
    hy = plan_path(sc1, "hybrid", seed=seed, iterations=1500).metrics
    for pl in ("improved", "rrtstar"):
        m = plan_path(sc1, pl, seed=seed, iterations=1500).metrics
        assert hy["length_smooth_m"] <= m["length_smooth_m"] * 1.001, pl
    assert hy["smoothing_failed_segments"] == 0 and hy["max_curvature"] <= sc1.aircraft.kappa_max


@pytest.mark.parametrize("family", FAMILIES)
def test_layouts_seeded_valid_and_clear(family):
    a, b, c = layout_dict(family, 7), layout_dict(family, 7), layout_dict(family, 8)
    assert a == b and a != c
    sc = generate_layout(family, 7)                   # validates (start/goal outside the buffer)
    w0 = sc.world.inflated(0.0)
    ends = np.vstack([sc.start, sc.goal])
    assert w0.clearance(ends).min() >= sc.planning_buffer + CLEAR_M - 1e-6
    assert not sc.world.segment_clear(sc.start[None], sc.goal[None])[0]       # line blocked
    span = min(sc.world.size[:2])
    assert all(t.radius < 0.2 * span for t in sc.world.threats)               # scaled to its box
    import tomllib

    back = scenario_from_dict(tomllib.loads(layout_toml(a)), source="round-trip")
    np.testing.assert_allclose(back.start, sc.start)
    assert [t.name for t in back.world.threats] == [t.name for t in sc.world.threats]


def test_layouts_vary_box_and_aircraft():
    scs = [generate_layout("dense", s) for s in range(6)]
    assert len({sc.world.size for sc in scs}) == 6
    assert len({sc.aircraft.cruise_mps for sc in scs}) > 1
    assert any(len(sc.world.threats) >= 10 for sc in scs)


def test_parse_layouts_errors():
    assert parse_layouts("dense:3,sparse:2") == [("dense", 3), ("sparse", 2)]
    for bad in ("foo:3", "dense:x", "dense:0", ""):
        with pytest.raises(ValueError):
            parse_layouts(bad)


def test_split_label_and_gap_records():
    assert split_label("improved[adaptive,no-prune]") == ("improved", {"goal_bias": "adaptive",
                                                                      "ablate": ("prune",)})
    with pytest.raises(ValueError):
        split_label("improved[no-fillet]")

    def rr(scen, pl, L, ok=True, ft=0.002):
        return RunResult(scen, pl, 0, ok, L, 1, ft, 1.0, 10, 5.0, None)

    res = [rr("a", "ref:ompl:BITstar", 1000.0), rr("a", "hybrid", 1010.0), rr("b", "ref:ompl:BITstar", 2000.0),
           rr("b", "hybrid", 2000.0), rr("c", "ref:ompl:BITstar", math.nan, ok=False), rr("c", "hybrid", 5.0)]
    g = {(r["family"], r["planner"]): r for r in gap_records(res, {"a": "x", "b": "x", "c": "x"})}
    h = g[("x", "hybrid")]
    # Layout c has no reference path: left out, so 2 layouts, gaps 1 % and 0 %.
    assert h["layouts"] == 2 and h["median_gap_pct"] == pytest.approx(0.5) and h["max_gap_pct"] == pytest.approx(1.0)


def test_cli_bench_bad_ablate_and_layouts(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", str(MISSIONS / "scenario1.toml"), "--ablate", "fillet"]) == 2
    assert "--ablate" in capsys.readouterr().err
    assert main(["bench", "--layouts", "cave:3"]) == 2
    assert "cave" in capsys.readouterr().err
    assert main(["plan", str(MISSIONS / "scenario1.toml"), "--planner", "hybrid", "--ablate", "prune",
                 "-o", "x.json"]) == 2
    assert not (tmp_path / "x.json").exists()


def test_table1_stage_by_stage_and_best_known_from_references_only():
    from mission_planner.planning.bench import best_known, format_tables, summarise

    def rr(pl, L, raw, pruned):
        return RunResult("s1", pl, 0, True, L, 10, 0.01, 1.0, 100, 5.0, None, "", raw, pruned, L, 0)

    res = [rr("rrt", 1300.0, 1400.0, 1400.0), rr("rrtstar", 1100.0, 1150.0, 1150.0),
           rr("improved", 1050.0, 1120.0, 1060.0), rr("hybrid", 990.0, 1200.0, 995.0),
           rr("ref:ompl:BITstar", 1000.0, 1000.0, 1000.0)]
    recs = summarise(res)
    # The hybrid's 990 m is shorter than the reference, yet it does not set the yardstick.
    assert best_known(recs) == {"s1": 1000.0}
    text = format_tables(recs)
    for stage in ("Table 1 (raw)", "Table 1 (pruned)", "Table 1 (smoothed)"):
        assert stage in text
    raw_block = text.split("Table 1 (raw)")[1].split("Table 1 (pruned)")[0]
    assert "1400" in raw_block and "1120" in raw_block and "ref:" not in raw_block
    assert "-1.00%" in text                               # hybrid vs the reference
