"""The offline formation study: slots, leader sampling, APF on vs off through sitl_sim's model, CLI."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from mission_planner import cli
from mission_planner.apf import ApfParams, ideal_positions
from mission_planner.formation import (METRIC_KEYS, LeaderPath, StudyConfig, fly_formation,
                                       formation_slots, leader_trajectory, random_layout, run_one,
                                       run_study, summarise, table3)
from mission_planner.frames import GeoPoint
from mission_planner.scenario import AircraftLimits, Scenario, load_scenario
from mission_planner.world import AAA, Radar, World


def _scenario(threats, offsets=((150.0, -150.0, -150.0),)) -> Scenario:
    w = World((15000.0, 20000.0, 5000.0), tuple(threats), GeoPoint(-35.0, 149.0, 500.0), 200.0)
    return Scenario("synthetic", "", w, np.array([2000.0, 1000.0, 1000.0]),
                    np.array([2000.0, 12000.0, 1000.0]), AircraftLimits(), np.array(offsets, float))


def _straight(sc: Scenario, _planner: str, seed: int) -> LeaderPath:
    pts = np.linspace(sc.start, sc.goal, 50)
    return LeaderPath(pts, float(np.linalg.norm(sc.goal - sc.start)), 1.0, "straight", seed)


def test_slots_start_with_the_scenarios_and_keep_their_spacing():
    base = np.array([[150.0, -150.0, -150.0]])
    s = formation_slots(base, 5, 120.0)
    np.testing.assert_allclose(s[0], base[0])
    np.testing.assert_allclose(s[1], [-150.0, -150.0, -150.0])       # the mirror image first
    pts = np.vstack([s, np.zeros(3)])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    assert d[np.triu_indices(len(pts), 1)].min() >= 120.0


def test_leader_trajectory_runs_at_constant_speed_with_the_tangent_heading():
    pts = np.array([[0.0, 0.0, 1000.0], [6000.0, 0.0, 1000.0], [6000.0, 6000.0, 1600.0]])
    tr = leader_trajectory(pts, 60.0, 0.1)
    step = np.linalg.norm(np.diff(tr.p, axis=0), axis=1)
    assert np.all(step <= 6.0 + 1e-9) and np.median(step) == pytest.approx(6.0)
    np.testing.assert_allclose(np.linalg.norm(tr.v, axis=1), 60.0)
    assert tr.azimuth[10] == pytest.approx(0.0) and tr.pitch[10] == pytest.approx(0.0)
    assert tr.azimuth[-10] == pytest.approx(math.pi / 2)
    assert tr.pitch[-10] == pytest.approx(math.atan2(600.0, 6000.0))


def test_apf_keeps_the_follower_off_a_threat_that_the_rigid_copy_grazes():
    # The leader passes 230 m west of a cylinder; its slot (150 m right) is 80 m from the wall.
    a = AAA("A", (2000.0 + 230.0 + 800.0, 6000.0, 0.0), 800.0, 4000.0)
    sc = _scenario([a])
    r = run_one(sc, "straight", 0, leader_source=_straight)
    assert r.off["min_threat_distance_m"] == pytest.approx(80.0, abs=2.0)
    assert r.on["min_threat_distance_m"] >= 200.0
    assert r.on["min_separation_m"] >= 50.0
    assert r.on["formation_rms_m"] > 0.0 and r.off["formation_rms_m"] == 0.0
    assert r.on["threat_entries"] == 0
    # Away from the threat the follower is back in its slot.
    assert r.on["shell_toggles_per_min"] > 0.0


def test_separation_holds_when_followers_must_cross():
    # Slots chosen so that followers start on each other's side: they must cross to rejoin.
    sc = _scenario([], offsets=((-120.0, -150.0, 0.0), (120.0, -150.0, 0.0), (0.0, -300.0, 0.0)))
    tr = leader_trajectory(np.linspace(sc.start, sc.goal, 50), 60.0, 0.1)
    tr_short = type(tr)(tr.t[:900], tr.p[:900], tr.v[:900], tr.azimuth[:900], tr.pitch[:900])
    swapped = sc.offsets[[1, 0, 2]]
    params = ApfParams()
    from mission_planner.apf import ideal_positions
    start = ideal_positions(tr_short.p[0], tr_short.azimuth[0], 0.0, sc.offsets)
    _, on, series = fly_formation(sc, tr_short, swapped, params, StudyConfig(), record=True,
                                  start_p=start)
    assert series["slot_error"][0][:2].min() > 200.0                 # they did start crossed
    assert on["min_separation_m"] >= params.min_separation_m
    assert series["slot_error"][-1].max() < 60.0                 # and got to their slots


def test_summary_has_the_json_contract_and_table3_prints_it():
    sc = _scenario([Radar("R", (2000.0 + 1700.0 + 250.0, 6000.0, 0.0), 1700.0)])
    recs, firsts = run_study([sc], ["straight"], runs=2, leader_source=_straight,
                             executor=_Inline(), record_first=True)
    rec = recs[0]
    for key in ("scenario", "followers", "runs", "apf_off", "apf_on"):
        assert key in rec
    for mode in ("apf_off", "apf_on"):
        for k in METRIC_KEYS:
            assert isinstance(rec[mode][k], float)
    assert rec["runs"] == 2 and rec["followers"] == 1
    text = table3(recs)
    assert "synthetic" in text and "Min dist APF off" in text
    assert firsts[("synthetic", "straight")].series is not None
    assert summarise(list(firsts.values()))["runs"] == 1


def test_random_layouts_are_valid_scenarios():
    base = load_scenario("missions/scenario1.toml")
    for seed in range(5):
        sc = random_layout(base, seed)
        assert len(sc.world.threats) >= 1
        assert sc.world.clearance(np.vstack([sc.start, sc.goal])).min() > 0.0


class _Inline:
    """A serial stand-in for the process pool (the executor is an argument)."""

    def submit(self, fn, *args):
        from concurrent.futures import Future

        f = Future()
        f.set_result(fn(*args))
        return f

    def shutdown(self, **_):
        pass


def test_cli_formation_bad_input(tmp_path, capsys):
    assert cli.main(["formation", "missions/scenario1.toml", "--planners", "bogus"]) == 2
    assert "--planners" in capsys.readouterr().err
    assert cli.main(["formation", "missions/scenario1.toml", "--runs", "0"]) == 2
    assert cli.main(["formation", str(tmp_path / "missing.toml")]) == 2
    out = tmp_path / "f.json"
    assert cli.main(["formation", "missions/scenario1.toml", "--followers", "0", "--json", str(out)]) == 2
    assert not out.exists()
    assert cli.main(["formation", "missions/scenario1.toml", "--set", "nope=1"]) == 2
    assert cli.main(["formation", "missions/scenario1.toml", "--set", "k_p=abc"]) == 2
    assert cli.main(["formation", "missions/scenario1.toml", "--set", "k_p=-1"]) == 2
    assert "--set" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_formation_end_to_end(tmp_path, capsys):
    """No flags but the run count: the default law on the demo's leader path (formation-aware,
    the hybrid planner, the buffer grown by every flown slot) holds formation RMS <= 30 m with
    every follower >= 200 m from every threat and >= 50 m from every other aircraft; the JSON,
    the overrides and the figures are written."""
    out = tmp_path / "f.json"
    png = tmp_path / "view.png"
    rc = cli.main(["formation", "missions/scenario3.toml", "--runs", "1", "--followers", "3",
                   "--iterations", "300", "--workers", "1",
                   "--set", "v_threat_mps=25", "--json", str(out), "-o", str(png)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "scenario3" in text and "Min dist APF on" in text and "formation-aware leader" in text
    doc = json.loads(out.read_text())
    assert doc["params"]["v_threat_mps"] == 25.0
    rec = doc["records"][0]
    assert rec["scenario"] == "scenario3" and rec["followers"] == 3 and rec["runs"] == 1
    assert rec["planner"] == "hybrid"
    on = rec["apf_on"]
    assert on["formation_rms_m"] <= 30.0, on
    assert on["min_threat_distance_m"] >= 200.0 and on["threat_entries"] == 0
    assert on["min_separation_m"] >= 50.0
    assert png.stat().st_size > 10000 and (tmp_path / "view-forces.png").stat().st_size > 10000


def test_heterogeneous_followers_fly_their_own_airframes_offline():
    """Each follower of the offline study flies its own limits: starting 300 m behind their
    slots, scenario4's slow trainer catches up at no more than its 65 m/s, the fast one uses
    more, and nobody flies below its own min speed."""
    sc = load_scenario("missions/scenario4.toml")
    speed = sc.formation_speed().speed_mps
    traj = leader_trajectory(np.array([[12000.0, 2000.0, 1000.0], [12000.0, 5000.0, 1000.0]]), speed, 0.1)
    assert sc.world.inflated(0.0).clearance(traj.p).min() > 1000.0       # no threat: only the catch-up
    slots = ideal_positions(traj.p[0], traj.azimuth[0], 0.0, sc.offsets)
    _, on, series = fly_formation(sc, traj, sc.offsets, record=True,
                                  start_p=slots - np.array([0.0, 300.0, 0.0]))
    v = np.linalg.norm(series["v_cmd"], axis=2)                 # commanded, per follower
    for i in range(3):
        lim = sc.aircraft_of(i)
        assert lim.min_speed_mps - 1e-6 <= v[:, i].min() and v[:, i].max() <= lim.max_speed_mps + 1e-6
    assert v[:, 0].max() == pytest.approx(65.0, abs=0.5)        # the slow one at its own limit
    assert v[:, 1].max() > 66.0                                # the fast one past it
    err = series["slot_error"]
    assert err[-1].max() < 30.0 and on["min_separation_m"] >= 50.0     # and all caught up


def test_demo_report_measures_the_formation_from_the_first_shell_entry():
    """summarise_tracks on synthetic tracks: the leader flies north past a radar; follower 1
    sits in its slot from the start, follower 2 joins 40 s after the leader's first shell entry."""
    from mission_planner.demo import DELTA_R_M, Track, summarise_tracks
    from mission_planner.frames import enu_to_ned
    sc = _scenario([Radar("R", (2700.0, 6000.0, 0.0), 900.0)],
                   offsets=((150.0, -150.0, -150.0), (-150.0, -150.0, -150.0)))
    frame = sc.world.frame
    t = np.arange(0.0, 200.0, 0.5)
    v = np.array([0.0, 60.0, 0.0])
    lead = np.column_stack([np.full_like(t, 2000.0), 1000.0 + 60.0 * t, np.full_like(t, 1000.0)])
    slots = lead[:, None, :] + np.array([[150.0, -150.0, -150.0], [-150.0, -150.0, -150.0]])[None]
    d = sc.world.inflated(0.0).clearance(lead)
    assert (d <= DELTA_R_M).any() and d.min() > 0
    t_shell = t[np.argmax(d <= DELTA_R_M)]
    late = np.where(t < t_shell + 40.0, 400.0, 0.0)               # 400 m off its slot until then
    f2 = slots[:, 1] + np.column_stack([late, np.zeros_like(t), np.zeros_like(t)])
    tracks = [Track(frame), Track(frame), Track(frame)]
    for tr, p in zip(tracks, (lead, slots[:, 0], f2)):
        lla = frame.to_geodetic(p)
        for k in range(len(t)):
            tr.add(float(t[k]), lla[k], enu_to_ned(v))
    rep = summarise_tracks(sc, tracks[0], tracks[1:], sc.offsets)
    json.dumps(rep)                                                 # plain JSON types only
    assert rep["first_shell_entry_s"] == pytest.approx(t_shell)
    f1, f2r = rep["followers"]
    assert f1["joined_before_shell"] and f1["formation_rms_m"] < 1.0 and f1["time_off_slot_s"] == 0.0
    assert not f2r["joined_before_shell"] and f2r["join_time_s"] == pytest.approx(t_shell + 40.0, abs=1.0)
    assert f2r["time_off_slot_s"] == pytest.approx(40.0, abs=1.0)
    window = t >= t_shell                                          # the rms counts from the entry
    assert f2r["formation_rms_m"] == pytest.approx(float(np.sqrt(np.mean(late[window] ** 2))), rel=0.02)
    assert f2r["formation_rms_after_join_m"] < 1.0
    assert f1["speed_flown_mps"] == pytest.approx([60.0, 60.0], abs=0.1)
    # the settled figure says what it stands on: the window's length and its settled part
    assert f1["formation_window_s"] == pytest.approx(float(t[-1] - t_shell), abs=1.0)
    assert 0.0 < f1["formation_settled_s"] < f1["formation_window_s"] and f1["formation_settled_note"] is None
    # a flight that ends inside its shell pass (every instant within SETTLE_S of it): no settled
    # figure, and a note that says why rather than a bare null
    cut = [Track(frame) for _ in range(3)]
    for tr, p in zip(cut, (lead, slots[:, 0], slots[:, 1])):
        lla = frame.to_geodetic(p)
        for k in np.nonzero(t < t_shell + 30.0)[0]:
            tr.add(float(t[k]), lla[k], enu_to_ned(v))
    short = summarise_tracks(sc, cut[0], cut[1:], sc.offsets)["followers"][0]
    assert short["formation_rms_settled_m"] is None and short["formation_rms_m"] < 1.0
    assert short["formation_settled_s"] == 0.0 and short["formation_window_s"] == pytest.approx(30.0, abs=1.0)
    assert "no settled sample" in short["formation_settled_note"], short["formation_settled_note"]


def test_sitl_aircraft_per_vehicle(tmp_path):
    """sitl-sim --aircraft FILE for every vehicle, SYSID=FILE for one: a mixed formation."""
    from sitl_sim.cli import parse_aircraft
    (tmp_path / "all.toml").write_text("[aircraft]\ncruise_mps = 55\n")
    (tmp_path / "slow.toml").write_text("[aircraft]\ncruise_mps = 50\nmax_speed_mps = 65\n")
    got = parse_aircraft([str(tmp_path / "all.toml"), f"3={tmp_path / 'slow.toml'}"], 3)
    assert [got[i].cruise_mps for i in (1, 2, 3)] == [55, 55, 50] and got[3].max_speed_mps == 65
    assert parse_aircraft([], 2)[2].cruise_mps == 60                  # the model's default
    for bad, msg in (([f"4={tmp_path / 'slow.toml'}"], "no vehicle with system id 4"),
                     ([f"2={tmp_path / 'slow.toml'}"] * 2, "system 2 given twice")):
        with pytest.raises(ValueError, match=msg):
            parse_aircraft(bad, 3)


_HETEROGENEOUS = "test_demo_heterogeneous_formation_closed_loop"


@pytest.fixture(scope="module", autouse=True)
def _heterogeneous_run(request, tmp_path_factory):
    """scenario4's lock-step closed loop, started when the module starts: it runs in the
    background (on the sim clock, so its result does not depend on the load) while the offline
    tests use the other core; its test takes the result."""
    import sys
    from pathlib import Path

    from mission_planner.procs import free_udp_port_block
    if not any(it.module is request.module and it.originalname == _HETEROGENEOUS for it in request.session.items):
        yield None
        return
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from demo_runs import LockstepRuns
    root = Path(__file__).resolve().parent.parent
    runs = LockstepRuns(tmp_path_factory.mktemp("heterogeneous"), workers=1)
    runs.submit("scenario4", lambda: [sys.executable, "-m", "mission_planner.cli", "demo",
                                      str(root / "missions" / "scenario4.toml"), "--followers", "3", "--no-plots",
                                      "--out", str(runs.out("scenario4")), "--base-port", str(free_udp_port_block(4))],
                timeout_s=900)
    yield runs
    runs.close()


@pytest.mark.sitl
@pytest.mark.slow
def test_demo_heterogeneous_formation_closed_loop(_heterogeneous_run):
    """scenario4 end to end (lock-step SITL, three follow processes, real UDP): three different
    airframes, each flown by its own SITL model and follower limits, the leader at the formation
    speed in the formation envelope, formed up first (the default); bounds as the paper's demo
    plus the report's new fields. Without the form-up the second airframe's settled RMS sat at the
    30 m bound (29-34 m as the takeoff timings moved)."""
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    r, report = _heterogeneous_run.take("scenario4")
    assert "formation speed 57.5 m/s" in r.stderr and "min turn radius 1150 m" in r.stderr
    assert report["mission_completed"] and report["threat_entries"] == 0
    assert report["formation_speed_mps"] == 57.5
    sc = load_scenario(root / "missions" / "scenario4.toml")
    for i, f in enumerate(report["followers"]):
        lim = sc.aircraft_of(i)
        assert f["aircraft"] == lim.as_dict()
        lo, hi = f["speed_flown_mps"]
        assert lim.min_speed_mps - 3.0 <= lo and hi <= lim.max_speed_mps + 3.0, (i, f)
        assert f["joined"] and f["min_threat_distance_m"] >= 200.0 and f["min_separation_m"] >= 50.0, f
        # the formation's bounds hold from the leader's first shell entry (or the form-up's end)
        assert f["formation_rms_m"] <= 60.0 and f["formation_rms_settled_m"] <= 30.0, f
        # from the join on (in the chase to the orbit, slot error < 100 m counts as joined): the
        # third airframe now joins ~130 s before the orbit and the window holds that chase
        # (59.3-60.1 m measured); a join that lost its slot again would show here
        assert f["formation_rms_after_join_m"] <= 75.0, f


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    d = np.asarray(b, float)[:2] - np.asarray(a, float)[:2]
    return math.atan2(d[1], d[0])


def _turn_deg(h0: float, h1: float) -> float:
    return abs(math.degrees((h1 - h0 + math.pi) % (2 * math.pi) - math.pi))


@pytest.mark.parametrize("rho_a, rho_b", [(-800.0, -500.0), (-800.0, 500.0), (800.0, -500.0),
                                          (800.0, 500.0), (0.0, -500.0), (0.0, 500.0)])
def test_circle_tangent_leaves_and_meets_each_circle_in_its_own_direction(rho_a, rho_b):
    """The straight from circle a to circle b (signed radii: + left / counter-clockwise, 0 a
    point) starts and ends on the circles, perpendicular to the radius there, and the circles
    are flown the given way round (the centre on the turn's side)."""
    from mission_planner.formation import _perp, circle_tangent
    rng = np.random.default_rng(3)
    ca = rng.uniform(-3000, 3000, (20, 2))
    cb = ca + rng.uniform(2000, 6000, (20, 1)) * np.column_stack(
        [np.cos(a := rng.uniform(0, 2 * np.pi, 20)), np.sin(a)])
    t, pa, pb, L = circle_tangent(ca, rho_a, cb, rho_b)
    assert np.all(np.isfinite(L)) and np.all(L > 0)
    np.testing.assert_allclose(np.linalg.norm(pa - ca, axis=1), abs(rho_a), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(pb - cb, axis=1), abs(rho_b), atol=1e-6)
    np.testing.assert_allclose(pb - pa, L[:, None] * t, atol=1e-6)
    np.testing.assert_allclose(ca - pa, rho_a * _perp(t), atol=1e-6)
    np.testing.assert_allclose(cb - pb, rho_b * _perp(t), atol=1e-6)
    # one circle within reach of the other: no tangent
    _, _, _, L = circle_tangent(np.zeros((1, 2)), 800.0, np.array([[500.0, 0.0]]), -500.0)
    assert np.isnan(L[0])


def test_arc_points_sweep_the_given_way_in_small_steps():
    from mission_planner.formation import arc_points
    c = np.array([100.0, 200.0])
    a, b = c + [1000.0, 0.0], c + [0.0, 1000.0]
    ccw = arc_points(c, 1000.0, a, b, step_deg=10.0)        # a quarter turn left
    cw = arc_points(c, -1000.0, a, b, step_deg=10.0)        # three quarters right
    assert len(ccw) == 9 and len(cw) == 27
    for pts in (ccw, cw):
        np.testing.assert_allclose(np.linalg.norm(pts - c, axis=1), 1000.0)
        np.testing.assert_allclose(pts[-1], b, atol=1e-9)
        step = np.linalg.norm(np.diff(np.vstack([a, pts]), axis=0), axis=1)
        assert step.max() <= 2 * 1000.0 * math.sin(math.radians(5.0)) + 1e-6
    cross = lambda u, v: u[0] * v[1] - u[1] * v[0]     # noqa: E731
    assert cross(ccw[0] - a, ccw[1] - ccw[0]) > 0 and cross(cw[0] - a, cw[1] - cw[0]) < 0


def test_form_up_route_has_no_corner_and_stays_out_of_every_shell():
    """The planner side of the form-up's grid orbits, on a synthetic path past one radar: launch
    -> tangent point -> orbit (with its slots >= keep from the threat) -> tangent -> arc of the
    orbit's radius -> the rejoin waypoint, heading along the path; every leg outside the shell;
    no turn anywhere sharper than the arcs' 10 degree steps; the mission flies exactly that.
    (Orbits tangent to the path are switched off here: the next test has them.)"""
    from mission_planner.formation import form_up_orbit
    from mission_planner.mission import (MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_LOITER_TO_ALT,
                                         MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_TAKEOFF,
                                         MAV_CMD_NAV_WAYPOINT, mission_for_scenario)
    sc = _scenario([Radar("R", (2600.0, 7000.0, 0.0), 1500.0)])
    wp = np.array([[2000.0, 1000.0, 1000.0], [2000.0, 3000.0, 1000.0], [800.0, 7000.0, 1000.0],
                   [2000.0, 12000.0, 1000.0]])
    launch = np.array([2000.0, 1000.0, 100.0])
    R, extent, shell = 1000.0, 212.0, 500.0
    fu, why = form_up_orbit(sc.world, wp, R, extent, shell, 10.0 / 60.0, launch=launch, tangent=False)
    assert fu is not None, why
    keep = max(shell, sc.world.buffer + extent)
    bare = sc.world.inflated(0.0)
    assert bare.clearance(fu.centre[None])[0] >= R + keep
    route = np.vstack([launch, fu.entry, fu.exit_point, fu.exit_route, wp[fu.rejoin]])
    legs = np.vstack([launch, fu.entry]), np.vstack([fu.exit_point, fu.exit_route, wp[fu.rejoin]])
    for leg in legs:
        assert bare.inflated(shell).segment_clear(leg[:-1], leg[1:]).all()
    s = 1.0 if not fu.clockwise else -1.0                    # + counter-clockwise
    for p in (fu.entry[0], fu.exit_point):                   # both on the orbit ...
        assert np.linalg.norm(p[:2] - fu.centre[:2]) == pytest.approx(R)
    orbit_dir = lambda p: math.atan2(*(s * np.array([p[0] - fu.centre[0], -(p[1] - fu.centre[1])])))  # noqa: E731
    # ... and the straights are the orbit's tangents, flown its way round
    assert _turn_deg(_heading(launch, fu.entry[0]), orbit_dir(fu.entry[0])) < 0.1
    assert _turn_deg(orbit_dir(fu.exit_point), _heading(fu.exit_point, fu.exit_route[0])) < 0.1
    out = legs[1]
    turns = [_turn_deg(_heading(out[k - 1], out[k]), _heading(out[k], out[k + 1])) for k in range(1, len(out) - 1)]
    assert max(turns) <= 10.0 + 1e-6
    # ... meeting the path heading along it (within the last half step)
    assert _turn_deg(_heading(out[-2], out[-1]), _heading(wp[fu.rejoin], wp[fu.rejoin + 1])) <= 5.0 + 1e-6
    assert len(route) >= 5
    # the way out may skip planned legs (it is checked itself), but it comes back onto the path
    # before the path's own first threat only when that is cheaper: here the radar lies ahead
    assert fu.rejoin <= 2
    m = mission_for_scenario(wp, sc, launch_below_start=True, form_up=fu)
    cmds = [it.command for it in m.items]
    assert MAV_CMD_NAV_LOITER_TO_ALT not in cmds              # the climb is on the way and in the orbit
    k = cmds.index(MAV_CMD_NAV_LOITER_UNLIM)
    assert cmds[:k] == [MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_CHANGE_SPEED] + [MAV_CMD_NAV_WAYPOINT] * len(fu.entry)
    assert m.items[k].param3 == (R if fu.clockwise else -R)
    assert cmds[k + 1:-1] == [MAV_CMD_NAV_WAYPOINT] * (len(fu.exit_route) + len(wp) - fu.rejoin)
    assert cmds[-1] == MAV_CMD_NAV_LOITER_UNLIM
    frame = sc.world.frame
    lat, lon, _ = frame.to_geodetic(fu.entry[0])
    assert (m.items[2].x, m.items[2].y) == (round(lat * 1e7), round(lon * 1e7))
    # the takeoff points at the way in
    assert _turn_deg(math.radians(90.0 - m.items[0].param4), _heading(launch, fu.entry[0])) < 0.5
    # no room: an orbit bigger than the box
    none, why = form_up_orbit(sc.world, wp, 9000.0, 212.0, 500.0, 10.0 / 60.0)
    assert none is None and "box" in why


def test_form_up_orbit_tangent_to_the_path_is_left_along_it_when_the_followers_are_ready():
    """Room beside the path: the orbit touches a planned leg and the leader leaves it there, along
    the leg (no way out); it is entered where the followers, expected ready after ``ready_m`` of
    the leader's flight, are ready by the time it comes round to the exit (the detour counts the
    way in, the arc and the laps it waits); and it is near the start, not where the
    straight way in along an empty path would cost nothing (the formation forms up early)."""
    from mission_planner.formation import LATE_ORBIT_WEIGHT, form_up_orbit
    from mission_planner.mission import MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT, mission_for_scenario
    sc = _scenario([Radar("R", (2600.0, 9000.0, 0.0), 1500.0)])
    wp = np.array([[2000.0, 1000.0, 1000.0], [2000.0, 5000.0, 1100.0], [800.0, 9000.0, 1100.0],
                   [2000.0, 14000.0, 1000.0]])
    launch = np.array([2000.0, 1000.0, 100.0])
    R, extent, shell = 1000.0, 212.0, 500.0
    bare = sc.world.inflated(0.0)
    keep = max(shell, sc.world.buffer + extent)
    laps = []
    for ready in (0.0,):
        fu, why = form_up_orbit(sc.world, wp, R, extent, shell, 10.0 / 60.0, launch=launch,
                                min_entry_m=1500.0, ready_m=ready)
        assert fu is not None, why
        assert "tangent to the path" in fu.note and len(fu.exit_route) == 0
        leg = fu.rejoin - 1
        a, b = wp[leg], wp[leg + 1]
        u = (b - a)[:2] / np.linalg.norm((b - a)[:2])
        # the exit lies on the leg, at the leg's planned height, and the orbit touches it there
        w = fu.exit_point[:2] - a[:2]
        assert abs(w[0] * u[1] - w[1] * u[0]) < 1e-6 and 0.0 <= w @ u < np.linalg.norm((b - a)[:2])
        z_leg = a[2] + (b[2] - a[2]) * (w @ u) / np.linalg.norm((b - a)[:2])
        assert fu.exit_point[2] == pytest.approx(z_leg) and fu.centre[2] == pytest.approx(z_leg)
        r = fu.exit_point[:2] - fu.centre[:2]
        assert np.linalg.norm(r) == pytest.approx(R) and abs(r @ u) < 1e-6
        s = -1.0 if fu.clockwise else 1.0                 # flown along the leg at the exit
        assert s * np.array([-r[1], r[0]]) @ u == pytest.approx(R)
        assert bare.clearance(fu.centre[None])[0] >= R + keep
        assert bare.inflated(shell).segment_clear(np.vstack([launch, fu.entry[:-1]]), fu.entry).all()
        # the leader's flight until it first passes the exit, and the laps it waits there
        e, c = fu.entry[-1][:2] - fu.centre[:2], r
        sweep = (s * (math.atan2(c[1], c[0]) - math.atan2(e[1], e[0]))) % (2 * math.pi)
        pre = float(np.linalg.norm(np.diff(np.vstack([launch, fu.entry])[:, :2], axis=0), axis=1).sum()) + R * sweep
        n = math.ceil(max(0.0, ready - pre) / (2 * math.pi * R))
        s_exit = float(np.linalg.norm(np.diff(wp[:leg + 1], axis=0), axis=1).sum()) + float(w @ u)
        assert fu.detour_m == pytest.approx(pre + n * 2 * math.pi * R - s_exit, abs=1.0)
        laps.append(n)
        m = mission_for_scenario(wp, sc, launch_below_start=True, form_up=fu)
        cmds = [it.command for it in m.items]
        k = cmds.index(MAV_CMD_NAV_LOITER_UNLIM)
        assert cmds[k + 1:-1] == [MAV_CMD_NAV_WAYPOINT] * (len(wp) - fu.rejoin)
    assert laps[0] == 0
    # an empty path: the cheapest orbit would be at its end after a straight way in along it;
    # the way in is held to the followers' need instead
    empty = _scenario([])
    far = np.array([[2000.0, 1000.0, 1000.0], [2000.0, 19000.0, 1000.0]])
    fu, _ = form_up_orbit(empty.world, far, R, extent, shell, 10.0 / 60.0, launch=launch,
                          min_entry_m=1500.0, ready_m=6000.0)
    assert fu.exit_point[1] - 1000.0 <= 6000.0 + 2 * math.pi * R and LATE_ORBIT_WEIGHT > 1.0
    # a way in the followers can neither climb beneath nor catch up on is avoided
    for chase in ((2500.0, 9000.0), (2500.0, 3000.0)):
        fu, _ = form_up_orbit(empty.world, far, R, extent, shell, 10.0 / 60.0, launch=launch,
                              min_entry_m=1500.0, ready_m=12000.0, chase_m=chase)
        L_in = float(np.linalg.norm(np.diff(np.vstack([launch, fu.entry])[:, :2], axis=0), axis=1).sum())
        assert L_in <= chase[0] + 1.0 or L_in >= chase[1] - 1.0, (chase, L_in)


def test_form_up_waits_for_the_followers_laps_by_the_expected_ready_distance():
    from mission_planner.formation import _wait_laps
    lap = 2 * math.pi * 1000.0
    np.testing.assert_array_equal(_wait_laps(np.array([5000.0, 5000.0, 9000.0]), np.array([4000.0, 5001.0, 9000.0 + 2 * lap]), lap),
                                  [0.0, 1.0, 2.0])


def test_slot_feed_forward_is_the_slots_own_velocity():
    """A leader turning left at omega: the right-hand slot (outside) moves faster, by omega x r."""
    from mission_planner.apf import slot_velocities
    from mission_planner.frames import body_rates_to_enu_turn_rate
    lead_p, lead_v = np.zeros(3), np.array([0.0, 60.0, 0.0])       # flying north
    ideal = ideal_positions(lead_p, math.pi / 2, 0.0, np.array([[150.0, 0.0, 0.0], [-150.0, 0.0, 0.0]]))
    omega = 60.0 / 1200.0                                          # left turn, 1200 m radius
    v = slot_velocities(lead_v, ideal, lead_p, omega)
    np.testing.assert_allclose(v, [[0.0, 60.0 + omega * 150.0, 0.0], [0.0, 60.0 - omega * 150.0, 0.0]])
    np.testing.assert_allclose(slot_velocities(lead_v, ideal, lead_p, 0.0), [lead_v, lead_v])
    # a coordinated left turn banked at phi: NED Euler yaw rate -omega from the body rates
    phi = math.atan(omega * 60.0 / 9.80665)
    q, r = omega * math.sin(phi), -omega * math.cos(phi)            # body rates, banked left (-phi)
    assert body_rates_to_enu_turn_rate(-phi, 0.0, q, r) == pytest.approx(omega)


def test_safety_filter_holds_the_slots_past_a_threat_where_the_papers_shell_does_not():
    # Three followers along a straight leg 330 m from a cylinder's wall: the right slot lies 180 m
    # from it, the far echelon slot 30 m. The default law (the safety filter) keeps every
    # follower >= 200 m from the wall and leaves a slot only by what the wall takes; the paper's
    # on/off shell holds them at its 500 m edge.
    a = AAA("A", (2000.0 + 330.0 + 800.0, 4500.0, 0.0), 800.0, 4000.0)
    sc = replace(_scenario([a]), goal=np.array([2000.0, 7000.0, 1000.0]))
    assert ApfParams().threat_law == "cbf"
    slots = formation_slots(sc.offsets, 3)
    traj = leader_trajectory(np.linspace(sc.start, sc.goal, 20), 60.0, 0.1)
    off, on, s = fly_formation(sc, traj, slots, ApfParams(), StudyConfig(followers=3), record=True)
    _, paper, _ = fly_formation(sc, traj, slots, ApfParams(threat_law="paper"), StudyConfig(followers=3))
    assert off["min_threat_distance_m"] < 50.0                       # the rigid copy grazes the wall
    assert on["min_threat_distance_m"] >= 200.0 and on["threat_entries"] == 0
    assert on["min_separation_m"] >= 50.0
    # each follower leaves its slot by about what the keep distance (240 m) takes, no more
    # (plus the turn's overshoot): 60 m for the right slot, 210 m for the far one
    worst = s["slot_error"].max(axis=0)
    keep = ApfParams().cbf_keep_m
    assert worst[0] <= keep - 180.0 + 120.0 and worst[2] <= keep - 30.0 + 120.0, worst
    assert worst[1] <= 20.0                                           # the left slot: untouched
    assert paper["formation_rms_m"] > 2.0 * on["formation_rms_m"]     # measured 176 vs 76 m


def test_split_climbs_keeps_the_ground_track_and_caps_each_legs_climb():
    from mission_planner.mission import split_climbs
    pts = np.array([[0.0, 0.0, 800.0], [3000.0, 0.0, 1000.0], [3000.0, 2000.0, 1000.0], [3000.0, 2100.0, 940.0]])
    out = split_climbs(pts, 25.0, min_leg_m=0.0)
    assert np.abs(np.diff(out[:, 2])).max() <= 25.0 + 1e-9
    assert len(out) == 1 + 8 + 1 + 3
    for p in pts:                                         # every original point is kept ...
        assert np.min(np.linalg.norm(out - p, axis=1)) < 1e-9
    # ... and the new ones lie on the original legs, evenly
    np.testing.assert_allclose(out[1:9, 0], np.arange(1, 9) * 375.0)
    np.testing.assert_allclose(out[1:9, 2], 800.0 + np.arange(1, 9) * 25.0)
    np.testing.assert_allclose(split_climbs(pts, 0.0), pts)
    # no piece shorter than min_leg_m over the ground: the 100 m leg stays whole
    assert len(split_climbs(pts, 25.0, min_leg_m=300.0)) == 1 + 8 + 1 + 1


def test_demo_forms_up_by_default_and_the_followers_climb_with_the_leader():
    """`demo` forms up unless told --no-form-up; with an orbit a follower joins once its slot
    clears its own takeoff height (it climbs with the leader), without one once the leader has
    left its start circle."""
    import argparse

    from mission_planner.commands import demo_cmd
    from mission_planner.demo import FOLLOWER_TAKEOFF_M, JOIN_ABOVE_TAKEOFF_M, DemoConfig, _join_alt
    p = argparse.ArgumentParser()
    demo_cmd.register(p.add_subparsers())
    assert p.parse_args(["demo"]).form_up is True and DemoConfig().form_up is True
    assert p.parse_args(["demo", "--no-form-up"]).form_up is False
    sc = _scenario([])
    slot = np.array([150.0, -150.0, -150.0])
    assert _join_alt(sc, slot, None) == sc.start[2] - 50.0
    assert _join_alt(sc, slot, object()) == FOLLOWER_TAKEOFF_M + JOIN_ABOVE_TAKEOFF_M + 150.0


def test_a_way_in_turns_on_an_arc_where_no_straight_to_the_orbit_stays_out_of_the_shells():
    """A radar between the launch and the only orbit: the straight (and the tangents) to it
    cross the shell, so the way in is straight -> arc of the turning radius -> straight to the
    orbit's tangent point. Every leg stays out of every shell, the first is long enough for
    the takeoff's straight climb, no turn is sharper than the arc's 10 degree steps (the
    slots can follow it), and the last straight is the orbit's tangent flown its way round.
    With no turning circle there is no way in."""
    from mission_planner.formation import _via_points, _ways_in
    w = World((20000.0, 12000.0, 5000.0), (Radar("R", (6000.0, 6000.0, 0.0), 1000.0),),
              GeoPoint(-35.0, 149.0, 500.0), 0.0)
    shell_w = w.inflated(500.0)
    src = np.array([1000.0, 6000.0, 100.0])
    grid = np.array([[11000.0, 6000.0, 1000.0]])
    R, turn, min_entry = 1000.0, 800.0, 1500.0
    vias = _via_points(shell_w, src, np.asarray(w.size, float), 1000.0, 250.0, turn, min_entry)
    assert len(vias) and (shell_w.clearance(vias) >= turn).all()
    assert (vias[:, :2] >= turn).all() and (vias[:, :2] <= np.array(w.size[:2]) - turn).all()
    for rho in (R, -R):
        ok, _, _ = _ways_in(shell_w, src, grid, rho, min_entry, np.zeros((0, 3)), turn)
        assert not ok[0]                                   # the straight crosses the shell
        ok, L, entries = _ways_in(shell_w, src, grid, rho, min_entry, vias, turn)
        assert ok[0]
        legs = np.vstack([src, entries[0]])
        assert shell_w.segment_clear(legs[:-1], legs[1:]).all()
        assert np.linalg.norm(legs[1, :2] - src[:2]) >= min_entry
        flown = np.linalg.norm(np.diff(legs[:, :2], axis=0), axis=1).sum()
        assert flown == pytest.approx(L[0], rel=0.01)      # the chords of the arc: a little shorter
        turns = [_turn_deg(_heading(legs[k - 1], legs[k]), _heading(legs[k], legs[k + 1]))
                 for k in range(1, len(legs) - 1)]
        assert max(turns) <= 10.0 + 1e-6
        tangent, before = entries[0][-1], entries[0][-2]
        r = tangent[:2] - grid[0, :2]
        d = tangent[:2] - before[:2]
        assert np.linalg.norm(r) == pytest.approx(R)
        assert abs(float(r @ d)) / np.linalg.norm(d) < 1e-6 * R       # tangent there ...
        assert np.sign(r[0] * d[1] - r[1] * d[0]) == np.sign(rho)       # ... flown its way round


def test_slot_feed_forward_reads_the_turn_rate_low_passed():
    """The feed-forward's turn rate: a first-order low-pass (a step reaches 1 - 1/e after tau;
    a short turn, of one tau, is fed forward by less than two thirds); tau 0 passes it raw."""
    from mission_planner.apf import smooth_turn_rate
    tau, dt = 4.0, 0.1
    x, xs = 0.0, []
    for _ in range(int(round(3 * tau / dt))):
        x = smooth_turn_rate(x, 0.05, dt, tau)
        xs.append(x)
    assert xs[int(round(tau / dt)) - 1] == pytest.approx(0.05 * (1 - math.exp(-1.0)), rel=1e-9)
    assert xs[-1] == pytest.approx(0.05 * (1 - math.exp(-3.0)), rel=1e-9)
    assert np.all(np.diff(xs) > 0)
    assert smooth_turn_rate(0.01, 0.05, dt, 0.0) == 0.05
    # what is fed forward: the steady part -- nothing of a turn that has just begun or ended
    from mission_planner.apf import steady_turn_rate
    assert steady_turn_rate(0.05, 0.05) == 0.05 and steady_turn_rate(-0.05, -0.02) == -0.02
    assert steady_turn_rate(0.0, 0.03) == 0.0 and steady_turn_rate(-0.01, 0.03) == 0.0
    rates = np.r_[np.zeros(10), np.full(40, 0.05), np.zeros(100)]       # a 4 s turn, then straight
    lp, fed = 0.0, []
    for w in rates:
        lp = smooth_turn_rate(lp, float(w), dt, tau)
        fed.append(steady_turn_rate(float(w), lp))
    fed = np.array(fed)
    assert fed[:10].max() == 0.0 and fed[50:].max() == 0.0           # none before, none after
    assert 0.0 < fed[49] < 0.05 * (1 - math.exp(-1.0)) + 1e-9          # a ramp within the turn


def test_form_up_wait_ends_on_a_replan_and_commands_nothing_after():
    """A replan replaces the mission (the orbit's item with it): the companion's wait ends there,
    says who was not on station, and neither waits nor commands any more."""
    import io

    from mission_planner.demo import _FormUpWait
    w = _FormUpWait(seq=3, centre=np.zeros(3), exit_point=np.array([1000.0, 0.0, 0.0]), radius_m=1000.0,
                    speed_mps=60.0)
    w._ok_since = {0: 10.0}
    w.abandon(50.0, "a replan replaced the mission (P1)", 3, io.StringIO())
    assert w.over and w.released_s == 50.0 and w.arrived_s == 50.0
    assert w.reason == "abandoned: a replan replaced the mission (P1)" and w.missing == [2, 3]

    class NoLeader:            # step must not touch the leader (nor command it) any more
        lead = None
    w.step(NoLeader(), np.zeros((3, 3)), 60.0, 600.0, io.StringIO())
    w.abandon(70.0, "again", 3, io.StringIO())
    assert w.released_s == 50.0 and w.report()["reason"].startswith("abandoned")


def test_form_up_ready_and_chase_distances_follow_the_followers_climb():
    from mission_planner.demo import _chase_m, _ready_m
    sc = _scenario([])
    slots = formation_slots(sc.offsets, 3)
    ready = _ready_m(sc, slots, 60.0)
    low, high = ready(np.array([800.0, 1400.0]))
    assert high - low == pytest.approx(60.0 * 600.0 / (0.35 * sc.aircraft.max_climb_mps))
    near, catch = _chase_m(sc, slots, 60.0, 800.0, 1500.0, 1900.0)
    assert near == 3400.0
    # the lowest hold (80 m) climbs 570 m at 10 m/s near 45 m/s, then makes up 15 m/s x 57 s at 80 m/s
    assert catch == pytest.approx(60.0 * (57.0 + 15.0 * 57.0 / 20.0))
    slow = replace(sc, aircraft=replace(sc.aircraft, max_climb_mps=5.0))
    assert _chase_m(slow, slots, 60.0, 800.0, 1500.0, 1900.0)[1] == pytest.approx(2 * catch)
def _turn_path(r_m: float = 2000.0, before_m: float = 1500.0, after_m: float = 2500.0) -> np.ndarray:
    """North ``before_m``, a 60 deg left turn of radius ``r_m``, on ``after_m`` (ENU, 1000 m up)."""
    a = np.linspace(0.0, math.pi / 3, 30)
    arc = np.column_stack([9000.0 - r_m + r_m * np.cos(a), 1000.0 + before_m + r_m * np.sin(a),
                           np.full_like(a, 1000.0)])
    out = arc[-1] + after_m * np.array([-math.sin(math.pi / 3), math.cos(math.pi / 3), 0.0])
    return np.vstack([[9000.0, 1000.0, 1000.0], arc, out])


def test_the_slot_preview_takes_the_turns_end_overshoot_out_of_the_echeloned_slot():
    """The echeloned third slot (300 m right, 300 m behind: outside in this left turn) through a
    turn of 2 km radius: with the leader's plan previewed, the slot's speed change at the
    turn's ends is spread over the window and its course led, and the error after the turn's
    end (the overshoot the steady-turn feed-forward alone leaves) and over the flight drop."""
    sc = _scenario(())
    slot = formation_slots(sc.offsets, 3)[2:]
    assert slot[0, 0] == 300.0 and slot[0, 1] == -300.0
    traj = leader_trajectory(_turn_path(after_m=1500.0), 60.0, 0.1)
    err = {}
    for name, prm in (("preview", ApfParams()), ("steady", ApfParams(slot_preview_s=0.0))):
        _, _, series = fly_formation(sc, traj, slot, prm, StudyConfig(followers=1), record=True)
        err[name] = series["slot_error"][:, 0]
    end = np.searchsorted(traj.t, (1500.0 + 2000.0 * math.pi / 3) / 60.0)      # the turn's end
    pre, steady = err["preview"][end:], err["steady"][end:]
    assert pre.max() < 0.8 * steady.max(), (pre.max(), steady.max())
    rms = {k: float(np.sqrt(np.mean(e ** 2))) for k, e in err.items()}
    assert rms["preview"] < 0.8 * rms["steady"], rms


def test_cli_formation_defaults_follow_the_threat_law():
    """The default law flies the demo's leader path; ``--threat-law paper`` alone keeps the
    paper's leader paths and planner (its Table 3, the command docs/paper.md gives)."""
    from mission_planner.commands.formation_cmd import _leader_defaults

    def resolved(*argv: str) -> tuple[bool, str]:
        args = cli.build_parser().parse_args(["formation", "scenario1", *argv])
        _leader_defaults(args)
        return args.formation_aware, args.planners
    assert resolved() == (True, "hybrid")
    assert resolved("--threat-law", "paper") == (False, "improved")
    assert resolved("--threat-law", "paper", "--formation-aware") == (True, "hybrid")
    assert resolved("--no-formation-aware", "--planners", "rrt") == (False, "rrt")


def test_form_up_serves_the_defended_part_of_the_path():
    """The form-up exists to have the formation formed before its threats: where no slot comes
    within a shell on the planned path the demo plans none (``meets_a_shell``), and an orbit is
    never left past the path's last point where a slot meets a shell. A threat early on a long
    path with a threat-free tail and followers expected ready late (a long climb): before this
    rule the cheapest orbit lay by the route's end, after a long straight way in past the threat
    (scenario 1 with one follower: formed up at 341-431 s of a 428 s flight)."""
    from mission_planner.formation import form_up_orbit, meets_a_shell
    sc = _scenario([Radar("R", (3400.0, 5000.0, 0.0), 1800.0)])
    bare = sc.world.inflated(0.0)
    wp = np.array([[2000.0, 1000.0, 1000.0], [1500.0, 5000.0, 1000.0], [2000.0, 9000.0, 1000.0],
                   [2000.0, 19000.0, 1000.0]])
    R, extent, shell = 1000.0, 265.0, 500.0
    assert meets_a_shell(bare, wp, shell + extent)
    far_wp = wp.copy()
    far_wp[:, 0] = 12000.0
    assert not meets_a_shell(bare, far_wp, shell + extent)
    launch = np.array([2000.0, 1000.0, 100.0])
    fu, why = form_up_orbit(sc.world, wp, R, extent, shell, 10.0 / 60.0, launch=launch,
                            min_entry_m=1500.0, ready_m=14000.0, chase_m=(2500.0, 3000.0))
    assert fu is not None, why
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    dense = np.arange(0.0, s[-1], 50.0)
    pts = np.column_stack([np.interp(dense, s, wp[:, k]) for k in range(3)])
    s_last = dense[np.flatnonzero(bare.clearance(pts) <= shell + extent)[-1]]
    # back on the path (the rejoin waypoint, or the tangent exit on the leg before it) before it
    leg = fu.rejoin - 1 if not len(fu.exit_route) else fu.rejoin
    s_back = s[max(leg, 0)] + (np.linalg.norm((fu.exit_point - wp[leg])[:2]) if not len(fu.exit_route) else 0.0)
    assert s_back < s_last, (fu.note, s_back, s_last)


def test_the_slot_previews_window_reaches_its_own_past_and_future():
    """The preview's window runs from ``slot_preview_past_s`` back (the leader's track) to
    ``slot_preview_s`` ahead (its plan): the feed-forward along the heading is the rigid slot's
    displacement between those two instants over their span, so a shorter past part starts the
    slot's speed change of a turn (the echeloned slot, outside a left turn, speeds up) earlier."""
    from mission_planner.apf import previewed_slot_velocities
    from mission_planner.formation import _previewed
    slot = formation_slots(_scenario(()).offsets, 3)[2:]
    traj = leader_trajectory(_turn_path(after_m=1500.0), 60.0, 0.1)
    k = int(np.searchsorted(traj.t, 1500.0 / 60.0 - 5.0))            # 5 s before the turn starts
    ff = {}
    for past in (15.0, 11.25, 0.0):
        prm = ApfParams(slot_preview_past_s=past, slot_course_lead_s=0.0)   # no course lead: exact
        a, b = k + 150, k - int(round(past / 0.1))
        want = previewed_slot_velocities(traj.p[b], traj.azimuth[b], traj.p[a], traj.azimuth[a],
                                         float(traj.t[a] - traj.t[b]), slot, traj.v[k])
        got = _previewed(traj, k, slot, prm, 0.0)
        f = np.array([math.cos(traj.azimuth[k]), math.sin(traj.azimuth[k])])
        ff[past] = float(got[0, :2] @ f)
        assert ff[past] == pytest.approx(float(want[0, :2] @ f), abs=1e-6)
    assert 60.0 < ff[15.0] < ff[11.25] < ff[0.0], ff
    with pytest.raises(ValueError, match="slot_preview_past_s"):
        ApfParams(slot_preview_past_s=-1.0)
