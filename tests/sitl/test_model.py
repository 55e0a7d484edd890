"""Flight-model and guidance tests (pure, no sockets)."""
from __future__ import annotations

import math
import random

import numpy as np
import pymap3d
import pytest

from sitl_sim.geo import LocalFrame
from sitl_sim.guidance import goto_command, l1_leg_command, loiter_command, track_command, velocity_command
from sitl_sim.model import G, AircraftParams, AircraftState, Command, step


def _fly(state, params, cmd_fn, seconds, dt=0.02):
    track = []
    for _ in range(int(round(seconds / dt))):
        state = step(state, params, cmd_fn(state), dt)
        track.append(state)
    return state, track


def _circle_radius(points: np.ndarray) -> float:
    a = np.c_[2 * points, np.ones(len(points))]
    b = (points ** 2).sum(1)
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    return math.sqrt(c + cx * cx + cy * cy)


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_turn_radius_45deg_60mps(dt):
    p = AircraftParams()
    phi = math.radians(45)
    s0 = AircraftState(airspeed=60.0, bank=0.0)
    # roll in (limited roll rate), then measure the steady circle
    _, track = _fly(s0, p, lambda s: Command(60.0, 0.0, bank_rad=phi), 200.0, dt)
    pts = np.array([(s.n, s.e) for s in track[len(track) // 2:]])
    expected = 60.0 ** 2 / (G * math.tan(phi))
    assert abs(_circle_radius(pts) - expected) / expected < 0.02
    assert abs(p.turn_radius(60.0, phi) - expected) < 1e-9


def test_bank_climb_speed_limits_hold():
    p = AircraftParams(max_bank_deg=30, max_climb_mps=5, max_sink_mps=4, max_roll_rate_dps=20)
    s = AircraftState(airspeed=60.0)
    _, track = _fly(s, p, lambda s: Command(500.0, 50.0, bank_rad=math.radians(80)), 60.0)
    assert max(abs(x.bank) for x in track) <= math.radians(30) + 1e-9
    assert max(x.climb for x in track) <= 5 + 1e-9
    assert max(x.airspeed for x in track) <= p.max_speed_mps + 1e-9
    # the roll rate limit: bank cannot jump
    assert abs(track[0].bank) <= math.radians(20) * 0.02 + 1e-9
    _, track = _fly(s, p, lambda s: Command(1.0, -50.0, bank_rad=0.0), 60.0)
    assert min(x.climb for x in track) >= -4 - 1e-9
    assert min(x.airspeed for x in track) >= p.min_speed_mps - 1e-9


def test_velocity_command_is_within_limits_and_converges():
    p = AircraftParams(wind_ned_mps=(0.0, 10.0, 0.0))
    s = AircraftState(airspeed=60.0, heading=0.0)
    s, _ = _fly(s, p, lambda s: velocity_command(s, p, (0.0, -55.0, -3.0)), 60.0)
    vn, ve, vd = s.velocity_ned
    assert abs(vn) < 0.5 and abs(ve + 55.0) < 0.5 and abs(vd + 3.0) < 0.2
    # a request slower than stall is flown at min speed on the requested course
    cmd = velocity_command(s, p, (5.0, 0.0, -100.0))
    assert cmd.airspeed_mps == p.min_speed_mps and cmd.climb_mps == p.max_climb_mps
    assert abs(cmd.bank_rad) <= p.max_bank_rad


def test_l1_leg_converges_in_crosswind():
    p = AircraftParams(wind_ned_mps=(0.0, 10.0, 0.0))
    s = AircraftState(n=0.0, e=600.0, d=-100.0, airspeed=60.0, heading=math.radians(60), wind=p.wind_ned_mps)
    s, _ = _fly(s, p, lambda s: l1_leg_command(s, p, (0.0, 0.0), (50000.0, 0.0), 60.0, 150.0), 150.0)
    assert abs(s.e) < 2.0 and abs(s.alt - 150.0) < 1.0


def test_goto_becomes_a_loiter_circle():
    p = AircraftParams()
    s = AircraftState(n=-4000.0, e=2000.0, d=-100.0, airspeed=60.0, heading=0.0)
    s, track = _fly(s, p, lambda s: goto_command(s, p, (0.0, 0.0, -200.0), 60.0), 400.0)
    r = [math.hypot(x.n, x.e) for x in track[-5000:]]
    assert abs(min(r) - p.loiter_radius) < 5 and abs(max(r) - p.loiter_radius) < 5
    assert abs(s.alt - 200.0) < 1.0


def test_goto_flies_straight_at_a_far_target():
    """A lead point kept 10 s ahead (a companion computer's DO_REPOSITION) is flown straight
    toward, not spiralled around: the loiter field only takes over near the target."""
    p = AircraftParams()
    s = AircraftState(n=0.0, e=0.0, d=-500.0, airspeed=60.0, heading=0.0)
    cross = []
    for _ in range(300):                      # 300 s, target re-sent every second
        tgt = (s.n + 1800.0, 0.0, -500.0)
        for _ in range(50):
            s = step(s, p, goto_command(s, p, tgt, 60.0), 0.02)
        cross.append(abs(s.e))
    assert s.n > 0.9 * 60.0 * 300 and max(cross) < 20.0


def test_track_moving_point():
    p = AircraftParams()
    s = AircraftState(n=-300.0, e=200.0, d=-100.0, airspeed=60.0, heading=0.3)
    t = 0.0
    dt = 0.02
    for _ in range(int(200 / dt)):
        tgt = (60.0 * t, 0.0, -120.0)
        s = step(s, p, track_command(s, p, tgt, (60.0, 0.0, 0.0)), dt)
        t += dt
    assert math.hypot(s.n - 60.0 * t, s.e) < 10.0 and abs(s.alt - 120.0) < 2.0


def test_loiter_in_wind_stays_near_circle():
    p = AircraftParams(wind_ned_mps=(0.0, 10.0, 0.0))
    s = AircraftState(n=3000.0, d=-100.0, airspeed=60.0, wind=p.wind_ned_mps)
    _, track = _fly(s, p, lambda s: loiter_command(s, p, (0.0, 0.0), None, 60.0, 100.0), 400.0)
    r = [math.hypot(x.n, x.e) for x in track[-5000:]]
    assert max(abs(x - p.loiter_radius) for x in r) < 0.1 * p.loiter_radius


def test_params_from_mapping():
    p = AircraftParams.from_mapping({"cruise_mps": 50, "min_speed_mps": 40, "max_speed_mps": 70,
                                     "max_bank_deg": 40, "max_climb_mps": 8, "max_sink_mps": 6,
                                     "wind_ned_mps": [1, 2, 0]})
    assert p.cruise_mps == 50.0 and p.wind_ned_mps == (1.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="cruise_speed"):
        AircraftParams.from_mapping({"cruise_speed": 50})
    with pytest.raises(ValueError, match="min_speed_mps"):
        AircraftParams(min_speed_mps=70)
    with pytest.raises(ValueError, match="max_bank_deg"):
        AircraftParams(max_bank_deg="a lot")


def test_fast_geodetic_within_1cm_of_pymap3d():
    f = LocalFrame(47.397742, 8.545594, 488.0)
    rng = random.Random(4)
    worst = 0.0
    n, e, d = 0.0, 0.0, -100.0
    for _ in range(4000):
        n += rng.uniform(-150, 150)
        e += rng.uniform(-150, 150)
        d = rng.uniform(-3000, 0)
        if rng.random() < 0.01:
            n, e = rng.uniform(-80000, 80000), rng.uniform(-80000, 80000)
        fast = f.ned_to_geodetic_fast(n, e, d)
        exact = pymap3d.ned2geodetic(n, e, d, f.lat0, f.lon0, f.alt0)
        dn, de, dd = pymap3d.geodetic2ned(*fast, *exact)
        worst = max(worst, math.sqrt(dn * dn + de * de + dd * dd))
    assert worst < 0.01


def test_geodetic_to_ned_closed_form_equals_pymap3d():
    rng = random.Random(7)
    for _ in range(500):
        lat0, lon0, alt0 = rng.uniform(-80, 80), rng.uniform(-180, 180), rng.uniform(-100, 3000)
        f = LocalFrame(lat0, lon0, alt0)
        lat, lon = lat0 + rng.uniform(-0.3, 0.3), lon0 + rng.uniform(-0.3, 0.3)
        alt = alt0 + rng.uniform(-500, 3000)
        want = pymap3d.geodetic2ned(lat, lon, alt, lat0, lon0, alt0)
        got = f.geodetic_to_ned(lat, lon, alt)
        assert all(isinstance(x, float) for x in got)
        assert max(abs(float(w) - g) for w, g in zip(want, got)) < 1e-8
