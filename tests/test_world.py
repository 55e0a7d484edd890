"""Threat geometry: signed distances and segment clearance against brute-force sampling."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mission_planner.frames import GeoPoint
from mission_planner.world import AAA, SEGMENT_TOL_M, Radar, World

HOME = GeoPoint(-35.363261, 149.165230, 584.0)


def brute_sd_radar(t, p):
    """Signed distance by dense sampling of the half-ball surface (dome and base disk)."""
    c = np.array(t.center)
    th, ph = np.meshgrid(np.linspace(0, 2 * np.pi, 361), np.linspace(0, np.pi / 2, 181))
    dome = c + t.radius * np.stack([np.cos(th) * np.cos(ph), np.sin(th) * np.cos(ph), np.sin(ph)], -1).reshape(-1, 3)
    rr, aa = np.meshgrid(np.linspace(0, t.radius, 101), np.linspace(0, 2 * np.pi, 361))
    disk = c + np.stack([rr * np.cos(aa), rr * np.sin(aa), 0 * rr], -1).reshape(-1, 3)
    surf = np.vstack([dome, disk])
    d = np.min(np.linalg.norm(surf - p, axis=1))
    inside = np.linalg.norm(p - c) < t.radius and p[2] > c[2]
    return -d if inside else d


def brute_sd_aaa(t, p):
    cx, cy, z0 = t.center
    aa, zz = np.meshgrid(np.linspace(0, 2 * np.pi, 721), np.linspace(z0, z0 + t.height, 401))
    side = np.stack([cx + t.radius * np.cos(aa), cy + t.radius * np.sin(aa), zz], -1).reshape(-1, 3)
    rr, aa = np.meshgrid(np.linspace(0, t.radius, 201), np.linspace(0, 2 * np.pi, 721))
    caps = [np.stack([cx + rr * np.cos(aa), cy + rr * np.sin(aa), 0 * rr + z], -1).reshape(-1, 3)
            for z in (z0, z0 + t.height)]
    surf = np.vstack([side] + caps)
    d = np.min(np.linalg.norm(surf - p, axis=1))
    inside = math.hypot(p[0] - cx, p[1] - cy) < t.radius and z0 < p[2] < z0 + t.height
    return -d if inside else d


RADAR = Radar("R", (3000.0, 4000.0, 0.0), 1500.0)
RAISED = Radar("H", (3000.0, 4000.0, 300.0), 1000.0)
CYL = AAA("A", (6000.0, 7000.0, 200.0), 900.0, 2000.0)


@pytest.mark.parametrize("threat, brute", [(RADAR, brute_sd_radar), (RAISED, brute_sd_radar), (CYL, brute_sd_aaa)])
def test_signed_distance_matches_brute_force(threat, brute):
    rng = np.random.default_rng(7)
    c = np.array(threat.center)
    pts = c + rng.normal(0, 1200, (60, 3))
    exact = threat.signed_distance(pts)
    for p, e in zip(pts, exact):
        # the sampled surface is within ~15 m of the true one at these resolutions
        assert e == pytest.approx(brute(threat, p), abs=15.0)


def test_signed_distance_signs_and_values():
    assert RADAR.signed_distance(np.array([3000, 4000, 1000.0])) == pytest.approx(-500)
    assert RADAR.signed_distance(np.array([3000, 4000, 2000.0])) == pytest.approx(500)
    assert RADAR.signed_distance(np.array([3000, 4000, 100.0])) == pytest.approx(-100)  # base is nearer
    assert CYL.signed_distance(np.array([6000, 7000, 1200.0])) == pytest.approx(-900)
    assert CYL.signed_distance(np.array([6000 + 1200, 7000, 1200.0])) == pytest.approx(300)
    assert CYL.signed_distance(np.array([6000 + 1200, 7000, 2200.0 + 400])) == pytest.approx(500)
    assert CYL.signed_distance(np.array([6000, 7000, 100.0])) == pytest.approx(100)      # below the base


def _world(buffer=0.0):
    return World((15000, 20000, 5000), (RADAR, RAISED, CYL, AAA("B", (10000, 12000, 0), 600, 1500)),
                 HOME, buffer)


@pytest.mark.parametrize("buffer", [0.0, 200.0])
def test_segment_clearance_bounds_brute_sampling(buffer):
    w = _world(buffer)
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, (400, 3)) * [15000, 20000, 5000]
    b = np.clip(a + rng.normal(0, 2500, (400, 3)), 0, [15000, 20000, 5000])
    got = w.segment_clearance(a, b)
    ts = np.linspace(0, 1, 3001)
    pts = a[:, None] + ts[None, :, None] * (b - a)[:, None]
    sampled = w.clearance(pts.reshape(-1, 3)).reshape(len(a), -1).min(axis=1)
    spacing = np.linalg.norm(b - a, axis=1) / 3000
    # never above the sampled minimum (plus the search tolerance), never below it by more
    # than what sampling can miss (half a sample spacing, 1-Lipschitz)
    assert np.all(got <= sampled + SEGMENT_TOL_M)
    assert np.all(got >= sampled - spacing / 2 - SEGMENT_TOL_M)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=6, max_size=6), st.sampled_from([0.0, 150.0]))
def test_scalar_segment_check_agrees_with_batched(u, buffer):
    w = _world(buffer)
    box = np.array([15000, 20000, 5000.0])
    a, b = np.array(u[:3]) * box, np.array(u[3:]) * box
    b = a + (b - a) * 0.3   # short segments like the planner's, many near surfaces
    batched = w.segment_clearance(a, b)[0]
    if abs(batched) > 2 * SEGMENT_TOL_M:
        assert w.segment_clear_one(*a, *b) == (batched > 0)
    assert w.point_clear_one(*a) == (w.clearance(a)[0] > 0)


def test_inflation_is_exact_offset_and_nearest_threat():
    w0, w2 = _world(0.0), _world(200.0)
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 1, (500, 3)) * [15000, 20000, 5000]
    assert np.allclose(w2.clearance(p), w0.clearance(p) - 200.0)
    assert w0.inflated(200.0).buffer == 200.0
    idx, d, n = w0.nearest_threat(p)
    assert np.allclose(d, w0.clearance(p))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # stepping along the normal increases the distance to that threat by about the step
    step = w0.threat_distances(p + 5.0 * n)[np.arange(len(p)), idx]
    assert np.allclose(step - d, 5.0, atol=0.05)


def test_a_world_without_threats_is_infinitely_clear(tmp_path):
    """A scenario with no ``[[threats]]`` loads and plans (it used to fail on an empty argmin)."""
    from mission_planner.planning import plan_path
    from mission_planner.scenario import load_scenario
    f = tmp_path / "empty.toml"
    f.write_text('name = "empty"\n[world]\nsize_m = [10000, 10000, 3000]\n'
                 'home = { lat = -35.36, lon = 149.16, alt_amsl_m = 584 }\n'
                 '[mission]\nstart_m = [1000, 1000, 500]\ngoal_m = [9000, 9000, 500]\nplanning_buffer_m = 200\n')
    sc = load_scenario(f)
    idx, d, n = sc.world.nearest_threat(np.array([[5000.0, 5000.0, 500.0]]))
    assert np.isinf(d).all() and not n.any()
    plan = plan_path(sc, "hybrid", seed=0, iterations=50)
    assert plan.waypoints[0] == pytest.approx(sc.start) and plan.waypoints[-1] == pytest.approx(sc.goal)
