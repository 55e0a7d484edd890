"""Unit tests of the APF force laws (paper section 2) and of the force -> velocity mapping."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mission_planner import apf
from mission_planner.apf import ApfParams
from mission_planner.frames import GeoPoint, ned_yaw_to_enu_azimuth
from mission_planner.scenario import AircraftLimits
from mission_planner.world import AAA, Radar, World

LIM = AircraftLimits()
PAPER = ApfParams(threat_law="paper")      # the paper's on/off shell (the default is the safety filter)
PAPER_OFFSET = np.array([[150.0, -150.0, -150.0]])
HOME = GeoPoint(-35.0, 149.0, 500.0)


def world(*threats) -> World:
    return World((15000.0, 20000.0, 5000.0), tuple(threats), HOME, 0.0)


# ---------------------------------------------------------------- ideal position
@pytest.mark.parametrize("az_deg, expected", [
    (0.0, [-150.0, -150.0, -150.0]),     # flying east: right is south, behind is west
    (90.0, [150.0, -150.0, -150.0]),     # flying north: right is east, behind is south
    (180.0, [150.0, 150.0, -150.0]),     # flying west: right is north, behind is east
])
def test_ideal_position_at_yaw_0_90_180(az_deg, expected):
    lead = np.array([1000.0, 2000.0, 800.0])
    p = apf.ideal_positions(lead, math.radians(az_deg), 0.0, PAPER_OFFSET)
    np.testing.assert_allclose(p[0], lead + expected, atol=1e-9)


def test_body_axes_follow_the_enu_azimuth():
    rng = np.random.default_rng(1)
    for psi in rng.uniform(-math.pi, math.pi, 20):
        r = apf.rotation_matrices(psi, 0.0)[0]
        np.testing.assert_allclose(r @ [0, 1, 0], [math.cos(psi), math.sin(psi), 0], atol=1e-12)
        np.testing.assert_allclose(r @ [1, 0, 0], [math.sin(psi), -math.cos(psi), 0], atol=1e-12)
        np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, 1], atol=1e-12)


def test_mavlink_yaw_north_means_forward_north():
    r = apf.rotation_matrices(ned_yaw_to_enu_azimuth(0.0), 0.0)[0]
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 1, 0], atol=1e-12)          # NED yaw 0 = north
    r = apf.rotation_matrices(ned_yaw_to_enu_azimuth(math.pi / 2), 0.0)[0]
    np.testing.assert_allclose(r @ [0, 1, 0], [1, 0, 0], atol=1e-12)          # NED yaw 90 = east


def test_ideal_position_with_pitch_is_about_the_lateral_axis():
    th = math.radians(30.0)
    p = apf.ideal_positions(np.zeros(3), math.pi / 2, th, PAPER_OFFSET)[0]    # north, nose up 30
    fwd = np.array([0.0, math.cos(th), math.sin(th)])
    up = np.array([0.0, -math.sin(th), math.cos(th)])
    right = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(p, 150 * right - 150 * fwd - 150 * up, atol=1e-9)
    # the paper's printed order pitches about the world x axis: the same only at zero pitch
    q = apf.ideal_positions(np.zeros(3), math.pi / 2, th, PAPER_OFFSET, rotation="paper")[0]
    assert np.linalg.norm(p - q) < 1e-9        # heading north: the world x axis IS the lateral axis
    p0 = apf.ideal_positions(np.zeros(3), 0.3, th, PAPER_OFFSET)[0]
    q0 = apf.ideal_positions(np.zeros(3), 0.3, th, PAPER_OFFSET, rotation="paper")[0]
    assert np.linalg.norm(p0 - q0) > 10.0


def test_both_rotation_orders_agree_at_zero_pitch():
    rng = np.random.default_rng(2)
    az = rng.uniform(-math.pi, math.pi, 50)
    a = apf.rotation_matrices(az, 0.0, "geometric")
    b = apf.rotation_matrices(az, 0.0, "paper")
    np.testing.assert_allclose(a, b, atol=1e-12)
    c = apf.rotation_matrices(az, 0.2, "geometric")
    assert np.all(np.abs(np.linalg.det(c) - 1.0) < 1e-12)


# ---------------------------------------------------------------- force laws
def test_formation_force_is_k0_times_unit_error_past_threshold():
    params = ApfParams(k0=5.0, formation_threshold_m=2.0)
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ideal = np.array([[30.0, 40.0, 0.0], [1.0, 1.0, 0.0]])
    f = apf.formation_force(p, ideal, params)
    np.testing.assert_allclose(f[0], 5.0 * np.array([0.6, 0.8, 0.0]))
    np.testing.assert_allclose(f[1], 0.0)                                     # within threshold


@pytest.mark.parametrize("d, sign", [(100.0, -1.0), (150.0, 0.0), (200.0, 0.0), (250.0, 1.0)])
def test_leader_force_dead_band(d, sign):
    params = ApfParams(c=0.1, lambda_m=30.0)
    lead = np.array([[0.0, 0.0, 0.0]])
    p = np.array([[d, 0.0, 0.0]])
    f = apf.leader_force(p, lead, 180.0, params)        # band 150..210
    # too close: pushed away (+x); too far: pulled in (-x); in the band: nothing
    np.testing.assert_allclose(f[0], [-0.1 * sign, 0.0, 0.0], atol=1e-15)
    printed = apf.leader_force(p, lead, 180.0, ApfParams(c=0.1, lambda_m=30.0, leader_as_printed=True))
    np.testing.assert_allclose(printed[0], [0.1 * sign, 0.0, 0.0], atol=1e-15)


def test_threat_force_radar_matches_the_papers_radial_law():
    r = Radar("R", (5000.0, 5000.0, 0.0), 1000.0)
    w = world(r)
    params = PAPER
    pts = np.array([[5000.0 + 1300.0, 5000.0, 200.0],      # ~318 m from the dome: in the shell
                    [5000.0 + 2000.0, 5000.0, 0.0],        # 1000 m: outside
                    [5000.0, 5000.0 + 900.0, 100.0]])       # inside the zone
    f, wt, d, _ = apf.threat_force(pts, w, params)
    radial = (pts[0] - np.array(r.center)) / np.linalg.norm(pts[0] - np.array(r.center))
    np.testing.assert_allclose(f[0], params.m * radial, rtol=1e-6)
    np.testing.assert_allclose(f[1], 0.0)
    assert wt.tolist() == [1.0, 0.0, 1.0]
    # docs/paper.md: we keep repelling inside the zone (the paper's force is zero there)
    inside_dir = (pts[2] - np.array(r.center)) / np.linalg.norm(pts[2] - np.array(r.center))
    np.testing.assert_allclose(f[2], params.m * inside_dir, rtol=1e-6)
    assert d[2, 0] < 0


def test_threat_force_cylinder_uses_the_surface_normal_and_sums_threats():
    a = AAA("A", (3000.0, 3000.0, 0.0), 500.0, 3000.0)
    b = AAA("B", (4600.0, 3000.0, 0.0), 500.0, 3000.0)
    w = world(a, b)
    params = PAPER
    p = np.array([[3800.0, 3100.0, 1000.0]])       # 306 m from A's wall, 304 from B's: both shells
    f, _, d, n = apf.threat_force(p, w, params)
    assert np.all(d[0] < params.delta_r_m)
    np.testing.assert_allclose(n[0, 0, 2], 0.0, atol=1e-6)                     # side wall: horizontal
    np.testing.assert_allclose(f[0], params.m * (n[0, 0] + n[0, 1]), rtol=1e-9)
    assert f[0, 1] > 0 and abs(f[0, 0]) < 0.05 * params.m                       # x parts cancel


def test_smooth_threat_weight_is_continuous_and_bounded():
    params = ApfParams(threat_law="smooth")
    d = np.linspace(-100.0, 700.0, 801)
    w = apf.threat_weight(d, params)
    assert w[0] == 1.0 and w[-1] == 0.0
    assert np.all(np.diff(w) <= 1e-12)                                      # monotone
    assert np.max(np.abs(np.diff(w))) < 0.004                               # no jump
    paper = apf.threat_weight(d, PAPER)
    assert set(np.unique(paper)) == {0.0, 1.0}
    assert paper[d <= 500.0].min() == 1.0 and paper[d > 500.0].max() == 0.0


# ---------------------------------------------------------------- force -> velocity
def _forces(p, lead_p, az, offsets, w, params=ApfParams()):
    return apf.compute_forces(p, lead_p, az, 0.0, offsets, w, params)


def test_mapping_at_the_slot_flies_the_leader_velocity():
    lead_p = np.array([5000.0, 5000.0, 1000.0])
    lead_v = np.array([0.0, 60.0, 0.0])
    slot = apf.ideal_positions(lead_p, math.pi / 2, 0.0, PAPER_OFFSET)
    cmd = apf.follower_command(slot, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET,
                               world(), LIM)
    np.testing.assert_allclose(cmd.velocity[0], lead_v, atol=1e-9)


def test_mapping_correction_is_proportional_then_capped():
    params = ApfParams(k_p=0.1, v_corr_max_mps=15.0, lambda_m=1000.0)   # leader term silent
    lead_p = np.array([5000.0, 5000.0, 1000.0])
    lead_v = np.array([0.0, 60.0, 0.0])
    slot = apf.ideal_positions(lead_p, math.pi / 2, 0.0, PAPER_OFFSET)[0]
    for err, expect in ((50.0, 5.0), (400.0, 15.0)):
        p = (slot - [0.0, err, 0.0])[None]           # behind the slot: correction straight ahead
        cmd = apf.follower_command(p, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET,
                                   world(), LIM, params)
        np.testing.assert_allclose(cmd.desired[0], lead_v + [0.0, expect, 0.0], atol=1e-6)


def test_mapping_respects_the_aircraft_limits():
    rng = np.random.default_rng(7)
    w = world(Radar("R", (5000.0, 5000.0, 0.0), 1500.0), AAA("A", (9000.0, 9000.0, 0.0), 800.0, 4000.0))
    params = ApfParams()
    n = 400
    p = rng.uniform([2000, 2000, 100], [12000, 12000, 3000], (n, 3))
    speed = rng.uniform(LIM.min_speed_mps, LIM.max_speed_mps, n)
    hd = rng.uniform(-math.pi, math.pi, n)
    vz = rng.uniform(-LIM.max_sink_mps, LIM.max_climb_mps, n)
    vh = np.sqrt(speed ** 2 - vz ** 2)
    v = np.column_stack([vh * np.cos(hd), vh * np.sin(hd), vz])
    for i in range(0, n, 50):                  # leader anywhere, slots anywhere: wild commands
        lead_p = p[i] + rng.normal(0, 800, 3)
        lead_v = rng.normal(0, 40, 3)
        offsets = rng.normal(0, 300, (50, 3))
        cmd = apf.follower_command(p[i:i + 50], v[i:i + 50], lead_p, lead_v, rng.uniform(-3, 3),
                                   rng.uniform(-0.3, 0.3), offsets, w, LIM, params)
        out = cmd.velocity
        sp = np.linalg.norm(out, axis=1)
        assert np.all(sp >= LIM.min_speed_mps - 1e-9) and np.all(sp <= LIM.max_speed_mps + 1e-9)
        assert np.all(out[:, 2] <= LIM.max_climb_mps + 1e-9) and np.all(out[:, 2] >= -LIM.max_sink_mps - 1e-9)
        course = np.arctan2(v[i:i + 50, 1], v[i:i + 50, 0])
        turn = np.abs((np.arctan2(out[:, 1], out[:, 0]) - course + np.pi) % (2 * np.pi) - np.pi)
        omega = apf.G * math.tan(math.radians(LIM.max_bank_deg)) / np.linalg.norm(v[i:i + 50], axis=1)
        assert np.all(turn <= omega * params.turn_horizon_s + 1e-9)


def test_inside_a_shell_the_follower_moves_away_at_the_escape_speed():
    a = AAA("A", (5000.0, 5000.0, 0.0), 800.0, 4000.0)
    w = world(a)
    params = PAPER
    lead_p = np.array([5000.0 + 800 + 300, 5000.0, 1000.0])         # leader passing north, 300 m out
    lead_v = np.array([0.0, 60.0, 0.0])
    p = np.array([[5000.0 + 800 + 150, 4850.0, 850.0]])              # in its slot, 150 m from the wall
    cmd = apf.follower_command(p, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET, w, LIM, params)
    assert cmd.forces.shell_active[0]
    assert cmd.velocity[0, 0] >= params.v_threat_mps - 1e-6          # outward (+x) at >= v_threat


def test_head_on_into_a_shell_the_follower_turns_instead_of_slowing():
    a = AAA("A", (5000.0, 5000.0, 0.0), 800.0, 4000.0)
    w = world(a)
    p = np.array([[5000.0, 5000.0 - 800 - 300, 1000.0]])             # 300 m south of the wall
    v = np.array([[0.0, 60.0, 0.0]])                                 # flying straight at it
    lead_p = p[0] + [0.0, 212.0, 150.0]                              # leader ahead, slot right here
    cmd = apf.follower_command(p, v, lead_p, v[0], math.pi / 2, 0.0, np.array([[0.0, -212.0, -150.0]]),
                               w, LIM, PAPER)
    out = cmd.velocity[0]
    turn = abs(math.degrees(math.atan2(out[0], out[1])))
    omega = apf.G * math.tan(math.radians(LIM.max_bank_deg)) / 60.0
    assert turn >= 0.9 * math.degrees(omega * ApfParams().turn_horizon_s)     # max-rate turn away
    assert out[1] < 60.0


def test_separation_barrier_overrides_the_apf():
    # Two followers whose slots are swapped: the APF drives them straight at each other.
    params = ApfParams()
    lead_p = np.array([5000.0, 5000.0, 1000.0])
    lead_v = np.array([0.0, 60.0, 0.0])
    offsets = np.array([[150.0, -150.0, 0.0], [-150.0, -150.0, 0.0]])
    p = np.array([[5000.0 - 75.0, 4850.0, 1000.0], [5000.0 + 75.0, 4850.0, 1000.0]])   # 150 m apart
    v = np.array([[10.0, 59.2, 0.0], [-10.0, 59.2, 0.0]])                             # closing at 20
    free = apf.follower_command(p, v, lead_p, lead_v, math.pi / 2, 0.0, offsets, world(), LIM,
                                params).desired
    assert free[0, 0] > 0 and free[1, 0] < 0                  # the APF alone: straight at each other
    cmd = apf.follower_command(p, v, lead_p, lead_v, math.pi / 2, 0.0, offsets, world(), LIM, params)
    assert cmd.separation_override.all()
    for i, j in ((0, 1), (1, 0)):
        n_ij = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
        opening = n_ij @ (cmd.velocity[i] - v[j])
        assert opening >= -params.separation_gamma * (150.0 - params.separation_target_m) - 1e-9
    assert np.all(cmd.min_barrier_slack >= 0.0)


def test_params_validate():
    with pytest.raises(ValueError):
        ApfParams(threat_law="bogus")
    with pytest.raises(ValueError):
        ApfParams(rotation="xyz")
    with pytest.raises(ValueError):
        ApfParams(k_p=0.0)


def test_scalar_rotation_matches_the_matrix_products():
    rng = np.random.default_rng(3)
    for az, th in rng.uniform(-3, 3, (20, 2)):
        for order in ("geometric", "paper"):
            np.testing.assert_allclose(apf._rotation(az, th, order),
                                       apf.rotation_matrices(az, th, order)[0], atol=1e-12)


# ---------------------------------------------------------------- the "cbf" safety filter
CBF = ApfParams(threat_law="cbf")


def test_cbf_far_from_threats_flies_the_formation_wish_unchanged():
    # 400 m from the wall, inside the paper's 500 m shell: the paper law already escapes, the
    # filter leaves the slot-keeping wish alone (its barrier allows alpha * h of approach).
    a = AAA("A", (5000.0, 5000.0, 0.0), 800.0, 4000.0)
    w = world(a)
    lead_v = np.array([0.0, 60.0, 0.0])
    p = np.array([[5000.0 + 800 + 400, 4850.0, 850.0]])
    lead_p = p[0] + [-150.0, 150.0, 150.0]                          # the follower sits in its slot
    free = apf.follower_command(p, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET, world(), LIM, CBF)
    cmd = apf.follower_command(p, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET, w, LIM, CBF)
    np.testing.assert_allclose(cmd.velocity, free.velocity, atol=1e-9)
    assert np.all(cmd.forces.threat == 0.0) and cmd.forces.shell_active[0]
    paper = apf.follower_command(p, lead_v[None], lead_p, lead_v, math.pi / 2, 0.0, PAPER_OFFSET, w, LIM,
                                 ApfParams(threat_law="paper"))
    assert paper.velocity[0, 0] > cmd.velocity[0, 0] + 10.0       # the paper's shell pushes out


@pytest.mark.parametrize("gap_m, heading_deg", [(300.0, 0.0), (300.0, 80.0), (150.0, 0.0)])
def test_cbf_command_keeps_the_barrier_condition_within_the_limits(gap_m, heading_deg):
    # The slot lies inside the wall: the wish flies at it; the filter must keep
    # n . v >= -alpha (d - keep) (or the best reachable approach) and stay flyable.
    a = AAA("A", (5000.0, 5000.0, 0.0), 800.0, 4000.0)
    w = world(a)
    p = np.array([[5000.0 + 800 + gap_m, 5000.0, 1000.0]])
    hd = math.radians(heading_deg)
    v = np.array([[-60.0 * math.cos(hd), 60.0 * math.sin(hd), 0.0]])     # toward the wall (-x)
    lead_p = p[0] + [0.0, 212.0, 150.0]
    offset = np.array([[-400.0, -212.0, -150.0]])                     # slot 400 m toward the wall
    cmd = apf.follower_command(p, v, lead_p, np.array([0.0, 60.0, 0.0]), math.pi / 2, 0.0, offset, w, LIM, CBF)
    out = cmd.velocity[0]
    need = -CBF.cbf_alpha * (gap_m - CBF.cbf_keep_m)
    assert cmd.desired[0, 0] < 0.0                                    # the wish flies at the wall
    assert LIM.min_speed_mps - 1e-6 <= np.linalg.norm(out) <= LIM.max_speed_mps + 1e-6
    turn = abs(wrap(math.atan2(out[1], out[0]) - math.atan2(v[0, 1], v[0, 0])))
    omega = apf.G * math.tan(math.radians(LIM.max_bank_deg)) / 60.0
    assert turn <= omega * CBF.turn_horizon_s + 1e-6                  # reachable in the horizon
    if heading_deg > 0.0:                      # a 10 deg turn reaches the barrier's set
        assert out[0] >= need - 1e-6
        assert out[0] <= need + 2.0                                   # ... and no more than that
    else:
        # head-on: out of reach within the horizon; the best reachable is a max-rate turn away
        assert turn >= 0.9 * omega * CBF.turn_horizon_s


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_cbf_law_is_known_and_validated():
    assert "cbf" in apf.THREAT_LAWS
    with pytest.raises(ValueError):
        ApfParams(threat_law="cbf", cbf_alpha=0.0)
    assert ApfParams(threat_law="cbf").barrier == (240.0, 0.12, 1000.0)
    assert ApfParams(threat_law="paper").barrier == (300.0, 0.2, 700.0)


# ---------------------------------------------------------------- the slot preview (the leader's plan)
def test_leader_plan_walks_its_legs_from_the_current_item():
    plan = apf.LeaderPlan([[(4, 0.0, 0.0), (5, 1000.0, 0.0), (6, 1000.0, 1000.0)]])
    # 10 m left of the first leg, flying to item 5: 500 m to the corner, 200 m up the next leg,
    # still 10 m to its left (west of a northbound leg)
    x, y, az = plan.ahead(500.0, 10.0, 5, 700.0)
    assert (x, y, az) == pytest.approx((990.0, 200.0, math.pi / 2))
    # on the way to the run's first point (e.g. leaving an orbit): from the leader itself
    assert plan.ahead(-300.0, 0.0, 4, 400.0) == pytest.approx((100.0, 0.0, 0.0))
    # past the run's end: straight on along its last leg
    assert plan.ahead(1000.0, 900.0, 6, 300.0) == pytest.approx((1000.0, 1200.0, math.pi / 2))
    assert plan.ahead(500.0, 10.0, 3, 700.0) is None          # current item in no run (a loiter)
    assert plan.ahead(500.0, 400.0, 5, 700.0) is None         # the leader far off its legs


def test_previewed_feedforward_spreads_a_turns_speed_change_and_leads_the_course():
    """The outside slot of a leader entering a 1 deg/s left turn: averaged over the window the
    slot's speed has risen before the turn (here half way: the window is half in it), across the
    track the feed-forward stays the steady one, and the course lead turns it by rate x lead."""
    off = np.array([[-300.0, -300.0, 0.0]])                    # 300 m left and behind: outside of a right turn
    v = np.array([60.0, 0.0, 0.0])
    w = -math.radians(1.0)                                      # right turn (ENU azimuth rate)
    tau = 10.0
    # the leader flies east until now and turns on a 60 / w circle from now on
    r = 60.0 / abs(w)
    past_p, past_az = np.array([-600.0, 0.0, 0.0]), 0.0
    ahead_az = w * tau
    ahead_p = np.array([r * math.sin(-ahead_az), -r * (1.0 - math.cos(ahead_az)), 0.0])
    prev = apf.previewed_slot_velocities(past_p, past_az, ahead_p, ahead_az, 2 * tau, off, v)
    slot_in_turn = apf.slot_velocities(v, apf.ideal_positions(np.zeros(3), 0.0, 0.0, off), np.zeros(3), w)
    along_in_turn = slot_in_turn[0, 0]
    assert 60.0 < prev[0, 0] < along_in_turn                    # faster already, not yet the turn's speed
    assert prev[0, 0] == pytest.approx(0.5 * (60.0 + along_in_turn), abs=1.0)
    ff = apf.previewed_feedforward(prev, v[None, :], 0.0, 0.0, 0.0)
    assert ff[0, 0] == pytest.approx(prev[0, 0]) and ff[0, 1] == 0.0      # across: the steady one
    rate = (ahead_az - past_az) / (2 * tau)
    led = apf.previewed_feedforward(prev, v[None, :], 0.0, rate, 1.0)
    assert math.atan2(led[0, 1], led[0, 0]) == pytest.approx(rate * 1.0)
    assert np.hypot(led[0, 0], led[0, 1]) == pytest.approx(ff[0, 0])


def test_follower_reads_the_leaders_mission_as_its_autopilot_numbers_it(tmp_path):
    from mission_planner.autopilots import by_name
    from mission_planner.errors import InputError
    from mission_planner.follower import leader_plan
    from mission_planner.scenario import load_scenario

    frame = load_scenario("missions/scenario1.toml").world.frame
    px4 = leader_plan(Path("missions/scenario1.plan"), by_name("px4"), frame)
    ardu = leader_plan(Path("missions/scenario1.plan"), by_name("ardupilot"), frame)
    assert len(px4.runs) == 1 and len(px4.runs[0]) == len(ardu.runs[0]) > 10
    # ArduPilot's seq 0 is home: every item one further on, the same places
    assert [q for q, _, _ in ardu.runs[0]] == [q + 1 for q, _, _ in px4.runs[0]]
    assert np.allclose([p[1:] for p in ardu.runs[0]], [p[1:] for p in px4.runs[0]])
    bad = tmp_path / "bad.plan"
    bad.write_text('{"fileType": 3}')
    with pytest.raises(InputError, match="bad.plan"):
        leader_plan(bad, by_name("px4"), frame)


@pytest.mark.parametrize("rotation", ["geometric", "paper"])
def test_ideal_track_is_ideal_positions_sample_by_sample(rotation):
    """The report's vectorised slot track (``apf.ideal_track``) against the per-sample form."""
    rng = np.random.default_rng(7)
    lp, az, pitch = rng.normal(size=(300, 3)) * 5e3, rng.uniform(-4, 4, 300), rng.uniform(-0.4, 0.4, 300)
    off = np.array([150.0, -150.0, -150.0])
    ref = np.array([apf.ideal_positions(lp[k], az[k], pitch[k], off[None, :], rotation)[0] for k in range(300)])
    assert np.allclose(apf.ideal_track(lp, az, pitch, off, rotation), ref, rtol=0, atol=1e-9)
