"""Finishing stage: fillet track, threat floor, altitude-profile LP, visibility-graph routes, bench
failure listing. Brute-force references, no timing targets."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mission_planner.frames import GeoPoint
from mission_planner.planning.bench import RunResult, format_failures
from mission_planner.planning.track import altitude_profile, fillet_track, segment_floor, smooth_decoupled
from mission_planner.planning.tree import make_edge_check
from mission_planner.planning.visgraph import section_disks, shortest_track
from mission_planner.world import AAA, Radar, World

HOME = GeoPoint(-35.36, 149.16, 584.0)


def _world(*threats, buffer=200.0) -> World:
    return World((15000.0, 20000.0, 5000.0), tuple(threats), HOME, buffer)


def test_fillet_track_is_g1_with_arcs_of_the_radius():
    xy = np.array([[0, 0], [3000, 0], [3000, 2500], [6000, 4000], [6200, 4100], [9000, 3000]], float)
    R = 450.0
    tr = fillet_track(xy, R)
    s = np.linspace(0.0, tr.length, 20001)
    p, _ = tr.sample(s)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    ds = s[1] - s[0]
    # Unit speed along the arc length (continuous positions, no jumps).
    assert np.allclose(step, ds, rtol=1e-3)
    # Headings continuous (G1) and turning no faster than 1/R.
    h = np.unwrap(np.arctan2(*np.diff(p, axis=0).T[::-1]))
    assert np.abs(np.diff(h)).max() / ds <= 1.0 / R * 1.01
    np.testing.assert_allclose(p[0], xy[0], atol=1e-6)
    np.testing.assert_allclose(p[-1], xy[-1], atol=1e-6)
    assert tr.length <= np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()


def test_fillet_stays_outside_a_disk_the_polygon_circumscribes():
    # A polygon whose edges touch a disk of radius >= R: its fillets keep outside (module doc).
    c, rho, R = np.array([5000.0, 5000.0]), 1200.0, 450.0
    ang = np.linspace(-0.3, 2.0, 12)
    ring = c + rho / math.cos((ang[1] - ang[0]) / 2) * np.stack([np.cos(ang), np.sin(ang)], 1)
    tr = fillet_track(ring, R)
    p, _ = tr.sample(np.linspace(0, tr.length, 5000))
    assert np.linalg.norm(p - c, axis=1).min() >= rho - 1e-6


def test_segment_floor_is_the_lowest_clear_level():
    """Checked with the World's own exact segment query: a level chord just above the floor is
    clear, one just below it is not (the floor is neither under- nor over-estimated)."""
    w = _world(Radar("R", (5000.0, 6000.0, 0.0), 1500.0), AAA("A", (8000.0, 9000.0, 0.0), 900.0, 3000.0))
    rng = np.random.default_rng(4)
    a = rng.uniform([3000, 4000], [10000, 11000], (60, 2))
    b = a + rng.normal(0, 600, (60, 2))
    f = segment_floor(w, a, b)
    assert np.isfinite(f).sum() >= 10 and (~np.isfinite(f)).sum() >= 10
    for i in range(len(a)):
        lvl = lambda z: (np.append(a[i], z)[None], np.append(b[i], z)[None])  # noqa: E731
        if np.isfinite(f[i]):
            assert w.segment_clear(*lvl(f[i] + 0.01))[0]
            assert not w.segment_clear(*lvl(f[i] - 0.5))[0]
        else:
            assert w.segment_clear(*lvl(0.01))[0]


def test_altitude_profile_respects_every_bound():
    n, ds = 140, 100.0
    floor = np.full(n, -np.inf)
    floor[65:75] = 1700.0                          # a ridge to climb over
    climb, sink, d2 = 1 / 6, 1 / 8, 1 / 600
    z = altitude_profile(floor, ds, 800.0, 1200.0, climb, sink, d2, 5000.0)
    assert z is not None
    assert z[0] == pytest.approx(800.0) and z[-1] == pytest.approx(1200.0)
    assert np.all(z[65:75] >= 1700.0 - 1e-6)
    dz = np.diff(z)
    assert dz.max() <= climb * ds + 1e-6 and -dz.min() <= sink * ds + 1e-6
    assert np.abs(np.diff(z, 2)).max() <= d2 * ds * ds + 1e-6
    # Too high to reach: infeasible, reported as None rather than a violating profile.
    floor[10:12] = 4000.0
    assert altitude_profile(floor, ds, 800.0, 1200.0, climb, sink, d2, 5000.0) is None


def test_smooth_decoupled_climbs_a_switchback_it_needs():
    # A dome right after the start: the corner the path turns at is where it gains height;
    # filleting it would lose the ground distance the climb needs, pushing it out not.
    w = _world(Radar("R", (4000.0, 4000.0, 0.0), 1500.0))
    kappa = 9.80665 / 60.0 ** 2
    path = np.array([[1500, 2000, 200], [2800, 700, 300], [4000, 4000, 2000], [6000, 8000, 1500]], float)
    sm = smooth_decoupled(path, w.inflated(201.5), kappa, 0.97 / 6, 0.97 / 6)
    assert sm is not None
    edge = make_edge_check(w.inflated(201.0), 1 / 6, 1 / 6)
    pts = sm.points
    assert all(edge(*pts[i], *pts[i + 1]) for i in range(len(pts) - 1))
    assert sm.max_curvature <= kappa
    np.testing.assert_allclose(pts[0], path[0])
    np.testing.assert_allclose(pts[-1], path[-1])


def test_shortest_track_round_one_disk_is_tangent_arc_tangent():
    c, r = np.array([5000.0, 5000.0]), 1000.0
    s, g = np.array([5000.0, 2000.0]), np.array([5000.0, 8000.0])
    tr = shortest_track(s, g, np.array([[c[0], c[1], r]]), (15000.0, 20000.0), sides=64)
    d = 3000.0
    exact = 2 * math.sqrt(d * d - r * r) + r * (math.pi - 2 * math.acos(r / d))
    L = np.linalg.norm(np.diff(tr, axis=0), axis=1).sum()
    assert exact <= L <= exact * 1.002
    # Every edge misses the disk.
    a, b = tr[:-1], tr[1:]
    t = np.clip(np.einsum("ij,ij->i", c - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    assert np.linalg.norm(a + t[:, None] * (b - a) - c, axis=1).min() >= r * (1 - 1e-9)


def test_section_disks_shrink_with_altitude():
    w = _world(Radar("R", (5000.0, 5000.0, 0.0), 1800.0), AAA("A", (9000.0, 9000.0, 0.0), 800.0, 3000.0))
    low, high, top = section_disks(w, 0.0), section_disks(w, 1500.0), section_disks(w, 3300.0)
    assert len(low) == 2 and low[0, 2] == pytest.approx(2000.0) and low[1, 2] == pytest.approx(1000.0)
    assert high[0, 2] == pytest.approx(math.sqrt(2000.0 ** 2 - 1500.0 ** 2))
    assert len(top) == 0                          # above the dome and the buffered AAA top


def test_bench_lists_failures_by_reason():
    def rr(seed, ok, err=""):
        return RunResult("s1", "rrtstar", seed, ok, math.nan, None, None, 1.0, None, math.nan, None, err)

    text = format_failures([rr(0, True), rr(1, False, "scenario s1: no feasible path found by rrtstar within 1 s"),
                            rr(2, False, "scenario s1: no feasible path found by rrtstar within 1 s")])
    assert "s1 rrtstar: 2 x no feasible path found by rrtstar within # s [1, 2]" in text
    assert format_failures([rr(0, True)]) == ""
