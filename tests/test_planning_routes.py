"""The hybrid's fast first path, its 3-D route classes (critical altitudes) and the roadmap reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mission_planner.frames import GeoPoint
from mission_planner.layouts import generate_layout
from mission_planner.planning import plan_path
from mission_planner.planning.firstpath import footprint_path
from mission_planner.planning.reference import roadmap_route, run_reference
from mission_planner.planning.tree import make_edge_check
from mission_planner.planning.visgraph import critical_altitudes, reachable_altitudes, section_disks, shortest_track
from mission_planner.world import AAA, Radar, World

HOME = GeoPoint(-35.0, 149.0, 500.0)


def _length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _brute_shortest(start, goal, disks, box, sides):
    """Shortest track on the full visibility graph (every pair), Dijkstra by hand.

    Every pair's disk test in one broadcast, written apart from the module's own test."""
    ang = (np.arange(sides) + 0.5) * (2.0 * math.pi / sides)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1) / math.cos(math.pi / sides)
    V = [np.asarray(start[:2], float), np.asarray(goal[:2], float)]
    for cx, cy, r in disks:
        V += [np.array([cx, cy]) + r * q for q in ring]
    V = [v for k, v in enumerate(V) if k < 2 or (all(np.hypot(*(v - d[:2])) >= d[2] * (1 - 1e-9) for d in disks)
                                              and 0 <= v[0] <= box[0] and 0 <= v[1] <= box[1])]
    V = np.array(V)
    n = len(V)
    A, Bp = V[:, None, None, :], V[None, :, None, :]                # (n, n, 1, 2)
    C, R = np.asarray(disks)[None, None, :, :2], np.asarray(disks)[None, None, :, 2]
    ab = Bp - A
    s = np.clip(np.sum((C - A) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    near = A + s[..., None] * ab - C
    clear = np.all(np.sum(near * near, axis=-1) >= (R * (1 - 1e-9)) ** 2, axis=-1)
    L = np.hypot(*(V[None, :, :] - V[:, None, :]).transpose(2, 0, 1))
    dist = np.full(n, math.inf)
    dist[0] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        u = int(np.argmin(np.where(done, math.inf, dist)))
        if done[u] or not math.isfinite(dist[u]):
            break
        done[u] = True
        upd = clear[u] & ~done
        dist[upd] = np.minimum(dist[upd], dist[u] + L[u, upd])
    return float(dist[1])


def test_reduced_visibility_graph_gives_the_full_graphs_shortest_track():
    """Only tangent edges are kept; the track must still be the full graph's shortest."""
    rng = np.random.default_rng(3)
    for _ in range(4):
        disks = np.column_stack([rng.uniform(2e3, 8e3, (4, 2)), rng.uniform(400, 1200, 4)])
        start, goal = np.array([500.0, 500.0]), np.array([9500.0, 9500.0])
        tr = shortest_track(start, goal, disks, (10e3, 10e3), sides=8)
        ref = _brute_shortest(start, goal, disks, (10e3, 10e3), 8)
        if tr is None:
            assert not math.isfinite(ref)
            continue
        assert _length(np.column_stack([tr, np.zeros(len(tr))])) == pytest.approx(ref, abs=0.5)


def test_footprint_path_is_exactly_clear_and_climbs_evenly():
    threats = (Radar("R1", (5000.0, 5000.0, 0.0), 1500.0), AAA("A1", (7000.0, 3500.0, 0.0), 600.0, 2500.0),
               Radar("R2", (3000.0, 7000.0, 0.0), 1000.0))
    w = World((10e3, 10e3, 4e3), threats, HOME, 200.0)
    start, goal = np.array([1000.0, 1000.0, 500.0]), np.array([9000.0, 9000.0, 1500.0])
    edge = make_edge_check(w, 0.15, 0.15)
    p = footprint_path(w, start, goal, 0.15, 0.15, edge)
    assert p is not None and np.allclose(p[0], start) and np.allclose(p[-1], goal)
    assert all(edge(*p[k], *p[k + 1]) for k in range(len(p) - 1))
    # Round the footprints: every vertex outside every buffered disk, at any altitude.
    for cx, cy, r in ((t.center[0], t.center[1], t.radius + 200.0) for t in threats):
        assert np.all(np.hypot(p[:, 0] - cx, p[:, 1] - cy) >= r)
    g = np.diff(p[:, 2]) / np.hypot(*np.diff(p[:, :2], axis=0).T)
    assert np.allclose(g, g[0])                         # one even climb
    # Too steep for an even climb over that track: no first path (the tree's job then).
    assert footprint_path(w, start, goal * [1, 1, 0] + [0, 0, 3900.0], 0.15, 0.15,
                          make_edge_check(w, 0.15, 0.15)) is None


def test_critical_altitudes_open_the_saddle_between_two_domes():
    """Two overlapping domes: below the saddle altitude their sections touch, above it a gap opens."""
    w = World((20e3, 20e3, 5e3), (Radar("a", (8000.0, 10000.0, 0.0), 2000.0),
                                   Radar("b", (11000.0, 10000.0, 0.0), 2000.0)), HOME, 100.0)
    zs = critical_altitudes(w, 4000.0)
    R = 2100.0
    saddle = math.sqrt(R * R - 1500.0 ** 2)             # where the sections' radii sum to 3000 m
    inner = [z for z in zs if z < R]
    assert inner and all(z > saddle for z in inner) and min(inner) < saddle + 0.05 * R
    d = section_disks(w, min(inner))
    assert d[0, 2] + d[1, 2] < 3000.0                   # a gap between the sections there
    d = section_disks(w, saddle - 10.0)
    assert d[0, 2] + d[1, 2] > 3000.0
    assert any(abs(z - R) < 0.01 * R + 2.0 for z in zs)  # the domes' tops
    # Apart at their bases: no saddle altitude.
    w2 = World((20e3, 20e3, 5e3), (Radar("a", (5000.0, 10000.0, 0.0), 1000.0),
                                    Radar("b", (12000.0, 10000.0, 0.0), 1000.0)), HOME, 100.0)
    assert all(z > 1000.0 for z in critical_altitudes(w2, 4000.0))


def test_hybrid_flies_through_the_saddle_of_a_dome_wall():
    """A wall of overlapping domes across the box: round it is long, through a saddle short."""
    domes = tuple(Radar(f"R{k}", (x, 10000.0, 0.0), 1400.0) for k, x in enumerate(range(1000, 20001, 2000)))
    from mission_planner.scenario import scenario_from_dict

    d = {"name": "wall", "world": {"size_m": [20000.0, 20000.0, 5000.0],
                                   "home": {"lat": -35.0, "lon": 149.0, "alt_amsl_m": 500.0}},
         "mission": {"start_m": [10000.0, 3000.0, 900.0], "goal_m": [10000.0, 17000.0, 900.0],
                     "planning_buffer_m": 100.0},
         "aircraft": {"cruise_mps": 60.0, "min_speed_mps": 45.0, "max_speed_mps": 80.0, "max_bank_deg": 45.0,
                      "max_climb_mps": 10.0, "max_sink_mps": 10.0},
         "formation": {"offsets_m": [[150.0, -150.0, -150.0]]},
         "threats": [{"kind": "radar", "name": t.name, "center_m": list(t.center), "radius_m": t.radius}
                     for t in domes]}
    sc = scenario_from_dict(d, source="test")
    p = plan_path(sc, "hybrid", seed=0, budget_s=1.0)
    m = p.metrics
    assert m["smoothing_failed_segments"] == 0 and m["max_curvature"] <= sc.aircraft.kappa_max
    assert m["min_clearance_m"] > 0
    # The saddle between two domes 2000 m apart (buffered 1500 m) lies at sqrt(1500^2 - 1000^2)
    # = 1118 m: the route climbs to about there and no more, and stays near the straight line.
    assert 1118.0 < p.smooth[:, 2].max() < 1500.0
    assert m["length_m"] < 1.03 * 14000.0
    assert m["first_source"] in ("footprint", "tree")


@pytest.mark.parametrize("family, seed", [("dense", 1), ("domes", 3)])
def test_hybrid_first_path_comes_from_the_footprints(family, seed):
    p = plan_path(generate_layout(family, seed), "hybrid", seed=0, budget_s=0.1)
    assert p.metrics["first_source"] == "footprint"
    # first_iterations stays the tree's own metric: None when the tree's share of the budget
    # ended before its first path (a loaded machine), never the footprint path's.
    assert p.metrics["first_iterations"] is None or p.metrics["first_iterations"] >= 1
    assert 0 < p.metrics["first_cpu_s"] <= p.metrics["time_s"]


def test_roadmap_reference_finds_an_exact_route_and_is_polished():
    """Two overlapping domes and a cylinder across the way: an exact route, shortened by the polish."""
    from mission_planner.scenario import scenario_from_dict

    d = {"name": "ref", "world": {"size_m": [12000.0, 12000.0, 4000.0],
                                  "home": {"lat": -35.0, "lon": 149.0, "alt_amsl_m": 500.0}},
         "mission": {"start_m": [1000.0, 1000.0, 600.0], "goal_m": [11000.0, 11000.0, 900.0],
                     "planning_buffer_m": 150.0},
         "aircraft": {"cruise_mps": 60.0, "min_speed_mps": 45.0, "max_speed_mps": 80.0, "max_bank_deg": 45.0,
                      "max_climb_mps": 8.0, "max_sink_mps": 8.0},
         "formation": {"offsets_m": [[150.0, -150.0, -150.0]]},
         "threats": [{"kind": "radar", "name": "R1", "center_m": [5500.0, 6500.0, 0.0], "radius_m": 1500.0},
                     {"kind": "radar", "name": "R2", "center_m": [6500.0, 5000.0, 0.0], "radius_m": 1200.0},
                     {"kind": "aaa", "name": "A1", "center_m": [8500.0, 8000.0, 0.0], "radius_m": 500.0,
                      "height_m": 3000.0}]}
    sc = scenario_from_dict(d, source="test")
    w = sc.world.inflated(sc.planning_buffer)
    ac = sc.aircraft
    raw = roadmap_route(w, sc.start, sc.goal, ac.climb_gradient, ac.sink_gradient, 800, 0)
    edge = make_edge_check(w, ac.climb_gradient, ac.sink_gradient)
    assert raw is not None and all(edge(*raw[k], *raw[k + 1]) for k in range(len(raw) - 1))
    r = run_reference(sc, seed=0, budget_s=0.15)
    assert r["ok"] and r["min_clearance_m"] > 0
    assert r["length_m"] < r["length_raw_m"]
    P = r["path"]
    assert all(edge(*P[k], *P[k + 1]) for k in range(len(P) - 1))
    # Not far above the straight line's length (the detour round the domes' shoulders is short).
    assert r["length_m"] < 1.1 * float(np.linalg.norm(sc.goal - sc.start))


def test_reachable_altitudes_cap_each_threats_section():
    """A dome far from a low start is sectioned no higher than the aircraft can be when it gets there."""
    w = World((20000.0, 20000.0, 5000.0), (Radar("R", (10000.0, 10000.0, 0.0), 2000.0),
                                          AAA("A", (3000.0, 15000.0, 0.0), 500.0, 1000.0)), HOME, 100.0)
    start, goal = np.array([1000.0, 1000.0, 300.0]), np.array([19000.0, 19000.0, 3000.0])
    cap = reachable_altitudes(w, start, goal, 0.05, 0.1)
    d_start = math.hypot(9000.0, 9000.0) - 2100.0
    d_goal = math.hypot(9000.0, 9000.0) - 2100.0
    assert cap[0] == pytest.approx(min(300.0 + 0.05 * d_start, 3000.0 + 0.1 * d_goal))
    # At a slice above the cap the dome is cut at the cap: a wider disk than the slice's own.
    z = cap[0] + 800.0
    capped, free = section_disks(w, z, cap), section_disks(w, z)
    assert capped[0, 2] == pytest.approx(math.sqrt(2100.0 ** 2 - cap[0] ** 2))
    assert capped[0, 2] > free[0, 2]
    # The cylinder is blocked wherever the slice is below its top, capped or not.
    assert len(section_disks(w, 500.0, cap)) == 2


def test_visibility_graph_finds_the_climbing_route_over_dome_shoulders():
    """corridor-2: the short route passes two domes' shoulders at the altitudes the climb reaches
    there (about 1200 m and 1500 m). A slice at one altitude either misses it (too low: round the
    far side, +6.4 %) or hugs the domes closer than the climb allows (unflyable); sections capped
    at each threat's reachable altitude find it. The roadmap reference (4 s) found 24112 m."""
    from mission_planner.planning import planner as P
    from mission_planner.planning.visgraph import best_track

    sc = generate_layout("corridor", 2)
    ac, buf = sc.aircraft, sc.planning_buffer
    climb = ac.climb_gradient * P.GRADIENT_SLACK * P.PROFILE_SLACK
    sink = ac.sink_gradient * P.GRADIENT_SLACK * P.PROFILE_SLACK
    vg = best_track(sc.world.inflated(buf + P.PLAN_MARGIN_M + P.VG_EXTRA_M),
                    sc.world.inflated(buf + P.PLAN_MARGIN_M + P.PROFILE_MARGIN_M),
                    np.asarray(sc.start, float), np.asarray(sc.goal, float), ac.kappa_max, climb, sink)
    assert vg is not None and vg.length < 1.005 * 24112.0


def test_hybrid_keeps_a_short_budget():
    """0.2 s on a dense layout, where the finishing stage alone takes longer: every stage checks
    the clock and the best verified curve is returned. Asserted in *process* time (a loaded machine
    stretches wall time by the scheduler, not by the planner): at most 0.25 s, where the planner
    without the hard budget took 0.32 s of CPU (and 4 s of wall time) at load 20."""
    import time

    # lazy imports and first-call compilation (the suite runs without .pyc files) are not the
    # planner's work: they cost up to 0.1 s of CPU in a fresh process, so a first plan on
    # another layout (no cache of this world's) comes first
    plan_path(generate_layout("sparse", 0), "hybrid", seed=0, budget_s=0.05)
    sc = generate_layout("dense", 7)
    c0 = time.process_time()
    p = plan_path(sc, "hybrid", seed=0, budget_s=0.2)
    cpu = time.process_time() - c0
    m = p.metrics
    assert cpu <= 0.25, cpu
    assert m["smoothing_failed_segments"] == 0 and m["max_curvature"] <= sc.aircraft.kappa_max
    assert m["min_clearance_m"] > 0 and math.isfinite(m["length_m"])


def test_a_cylinder_the_climb_clears_only_past_its_rim_is_overflown():
    """The route's altitude where it enters a threat's footprint is capped, but a buffered AAA
    zone has a rounded rim of the buffer's radius: a climb that meets the footprint a little below
    the buffered top is above it over the cylinder itself. Such a threat must vanish from the
    slices above its top (the cap of that threat is the box's top), an unreachable one must not."""
    B = 200.0
    low = AAA("low", (10000.0, 10000.0, 0.0), 1000.0, 1500.0)      # buffered top 1700 m
    high = AAA("high", (10000.0, 16000.0, 0.0), 1000.0, 2500.0)    # buffered top 2700 m
    w = World((20000.0, 20000.0, 5000.0), (low, high), HOME, B)
    start, goal = np.array([1000.0, 10000.0, 500.0]), np.array([19000.0, 10000.0, 500.0])
    # Entering low's footprint (7800 m away) the climb is at most 500 + 0.15 * 7800 = 1670 m, under
    # its buffered top; over the cylinder's own radius (200 m further in) it is 1700 m.
    climb = 0.15
    assert start[2] + climb * (9000.0 - 1000.0 - B) < low.height + B
    cap = reachable_altitudes(w, start, goal, climb, climb)
    assert cap[0] == pytest.approx(5000.0)
    assert cap[1] < high.height + B
    z = low.height + B + 5.0
    d = section_disks(w, z, cap)
    assert len(d) == 1 and d[0, 1] == pytest.approx(16000.0)   # only the unreachable one blocks
    # A little less climb and the rim is out of reach too: low blocks every slice.
    cap2 = reachable_altitudes(w, start, goal, 0.14, 0.14)
    assert cap2[0] < low.height + B and len(section_disks(w, z, cap2)) == 2


@pytest.mark.parametrize("family, seed, reference", [("dense", 7, 16994.0), ("dense", 10, 20162.0)])
def test_visibility_graph_flies_over_a_cylinder_top_the_climb_just_reaches(family, seed, reference):
    """dense-7: OMPL's InformedRRT* (4 s, polished) flies 16 994 m over cylinder A12's top, 8 m
    above its buffered top, after a climb at 85 % of the gradient; our sections capped A12 at
    its footprint edge 1 m under its top, so every slice showed it and the hybrid flew 17 925 m
    round it (+5.5 %). dense-10: the route over A1's top then sinks to a low goal at 85 % of the
    sink limit, feasible at the aircraft's gradients but not at the planning stages' slack ones
    (OMPL 20 162 m, the hybrid 20 273 m round it). Both lengths are OMPL's, polylines without
    the curvature limit; the flown curves come within 0.1 % of them (or below)."""
    from mission_planner.planning import planner as P
    from mission_planner.planning.visgraph import best_track

    sc = generate_layout(family, seed)
    ac, buf = sc.aircraft, sc.planning_buffer
    climb = ac.climb_gradient * P.GRADIENT_SLACK * P.PROFILE_SLACK
    sink = ac.sink_gradient * P.GRADIENT_SLACK * P.PROFILE_SLACK
    full = (sc.world.inflated(buf + P.CURVE_EPS_M + P.PROFILE_MARGIN_M),
            ac.climb_gradient * P.PROFILE_SLACK, ac.sink_gradient * P.PROFILE_SLACK)
    vg = best_track(sc.world.inflated(buf + P.PLAN_MARGIN_M + P.VG_EXTRA_M),
                    sc.world.inflated(buf + P.PLAN_MARGIN_M + P.PROFILE_MARGIN_M),
                    np.asarray(sc.start, float), np.asarray(sc.goal, float), ac.kappa_max, climb, sink,
                    full=full)
    assert vg is not None and vg.length < 1.001 * reference
    # The curve passes the final exact checks as it is.
    edge_eps = make_edge_check(sc.world.inflated(buf + P.CURVE_EPS_M), ac.climb_gradient, ac.sink_gradient)
    pts = vg.points
    assert vg.max_curvature <= ac.kappa_max
    assert all(edge_eps(*pts[k], *pts[k + 1]) for k in range(len(pts) - 1))
    assert vg.plan_curve is None or not vg.plan_curve.full_only
