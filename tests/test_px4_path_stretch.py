"""PX4 guidance: a follower ahead of its slot at its minimum airspeed loses the lead by S-turns.

The SIH airplane's minimum trim airspeed is about its leader's ground speed, so on the real PX4 a
follower that overshot its slot at the join dropped back at 0.5-1 m/s only
(docs/real-autopilots/guidance.md). ``PathStretch`` weaves the path about the course instead. The
pure part is tested directly; the end-to-end part flies one px4-flavour vehicle in lock-step
(the test advances the clock) over real UDP, 150 m ahead of a slot that moves at about the
vehicle's minimum true airspeed, with and without the weave.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from mission_planner.autopilots.px4 import (PX4, STRETCH_HOLD_S, STRETCH_LEG_S, STRETCH_MAX_DEG, PathStretch,
                                           PX4Guidance)
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig


def test_path_stretch_weaves_only_ahead_of_the_slot_at_the_minimum_speed():
    ps = PathStretch(hold_s=0.0)
    held = PathStretch()
    assert held.angle(0.0, -50.0, True, 11.0, 11.0) == 0.0                     # not for long enough yet
    assert held.angle(STRETCH_HOLD_S + 0.1, -50.0, True, 11.0, 11.0) != 0.0
    assert ps.angle(0.0, 50.0, True, 11.0, 11.0) == 0.0          # behind the slot
    assert ps.angle(0.0, -50.0, False, 11.0, 11.0) == 0.0        # ahead, but the speed can still drop
    assert ps.angle(0.0, -10.0, True, 11.0, 11.0) == 0.0         # within the dead band
    signs, angles = [], []
    for k in range(int(4 * STRETCH_LEG_S / 0.5)):
        a = ps.angle(k * 0.5, -200.0, True, 11.0, 11.0)
        signs.append(math.copysign(1.0, a))
        angles.append(abs(a))
    assert max(angles) <= math.radians(STRETCH_MAX_DEG) + 1e-9 and min(angles) > 0.3
    flips = [i for i in range(1, len(signs)) if signs[i] != signs[i - 1]]
    # the first leg is half a leg (the weave straddles the course), the next ones a full leg
    assert flips[0] * 0.5 == pytest.approx(0.5 * STRETCH_LEG_S, abs=0.5)
    assert (flips[1] - flips[0]) * 0.5 == pytest.approx(STRETCH_LEG_S, abs=0.5)
    # a small lead needs a small angle: the along-track speed wanted is v_slot - lead / 20 s
    small = abs(PathStretch(hold_s=0.0).angle(0.0, -30.0, True, 11.0, 11.0))
    assert small == pytest.approx(math.acos((11.0 - 1.5) / 11.0), rel=1e-6)


HOME = (-35.363261, 149.165230, 584.0, 0.0)
ALT = 300.0
K_P, CORR_MAX = 0.08, 15.0                         # the APF's slot correction (ApfParams defaults)


def _lead_lost(stretch: bool, duration_s: float = 90.0) -> float:
    """The along-track lead (m ahead of the slot) left after ``duration_s``, from 150 m."""
    sim = Simulator([VehicleConfig(flavour="px4", home=HOME, airborne=(ALT, 0.0))],
                    speedup=math.inf, base_port=0, lockstep=True, dt=0.1)
    try:
        frame = LocalFrame(GeoPoint(*HOME[:3]))
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        own = Vehicle(conn, 1, speedup=1e6)
        g = PX4Guidance(PX4(), own, frame, 5.0, lambda: True)
        ac = sim.vehicles[0].ap.params
        g.speed_limits, g.cruise = (ac.min_speed_mps, ac.max_speed_mps), ac.cruise_mps
        if not stretch:
            g.stretched = lambda now, p, vel, speed: vel          # the guidance without the weave
        # the slot: north at the vehicle's minimum true airspeed here, starting 150 m behind it
        v_slot = ac.min_speed_mps * 1.03
        u = np.array([0.0, 1.0, 0.0])
        n, e_, d_ = sim.vehicles[0].position_ned
        slot0 = np.array([e_, n - 150.0, -d_])
        t = along = 0.0
        while t < duration_s:
            sim.step(0.2)
            t = sim.sim_time
            own.pump()
            n, e_, d_ = sim.vehicles[0].position_ned
            p = np.array([e_, n, -d_])
            slot_p = slot0 + u * v_slot * t
            err = slot_p - p
            d = float(np.linalg.norm(err))
            vel = u * v_slot + (err / d * min(K_P * d, CORR_MAX) if d > 1e-6 else 0.0)
            g.set_slot(slot_p, u * v_slot)
            g.send(t, p, vel)
            along = float(err @ u)
        assert sim.vehicles[0].mode == "GUIDED", sim.vehicles[0].mode      # OFFBOARD (px4 flavour)
        return -along
    finally:
        sim.close()


@pytest.mark.sitl
def test_px4_follower_ahead_at_its_minimum_speed_loses_the_lead_by_weaving():
    plain, weave = _lead_lost(False), _lead_lost(True)
    print(f"lead after 90 sim-s from 150 m: speed loop only {plain:.0f} m, with the weave {weave:.0f} m")
    # it starts at its cruise speed and slows at 1 m/s^2 (the lead grows to ~250 m meanwhile); at
    # its minimum speed it hardly drops back
    assert plain > 150.0
    assert weave < 50.0
