"""PX4 OFFBOARD speed: our px4 flavour flies the trim airspeed the way PX4 fixed-wing does, and the
PX4 guidance's along-track speed loop holds a moving slot where the plain speed command does not.

PX4 flies FW_AIRSPD_TRIM as an *equivalent* airspeed (clamped to FW_AIRSPD_MIN..MAX, slewed at
1 m/s^2); the ground speed is the true airspeed, 10 % more at 2000 m AMSL. A guidance that sets
the trim to the commanded ground speed (the APF's slot velocity plus a proportional correction)
therefore settles ahead of its slot by the difference over the gain; the PI on the along-track
error takes it out. One px4-flavour vehicle, airborne, in lock-step (the test advances the
clock), a synthetic slot on a straight line, real UDP between the guidance and the SITL.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from mission_planner.autopilots.px4 import PX4, PX4Guidance
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig

HOME = (-35.363261, 149.165230, 1200.0, 0.0)      # a high field: 2000 m AMSL in flight
ALT = 800.0
V_SLOT = 55.0                                      # the default aircraft: 45..80 m/s, cruise 60
K_P, CORR_MAX = 0.08, 15.0                         # the APF's slot correction (ApfParams defaults)
DURATION_S = 120.0


def _fly(with_slot: bool) -> np.ndarray:
    """Along-track slot errors (m, + = behind) over the last 25 sim-s of a run."""
    sim = Simulator([VehicleConfig(flavour="px4", home=HOME, airborne=(ALT, 0.0))],
                    speedup=math.inf, base_port=0, lockstep=True, dt=0.05)
    try:
        frame = LocalFrame(GeoPoint(*HOME[:3]))
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        own = Vehicle(conn, 1, speedup=1e6)
        g = PX4Guidance(PX4(), own, frame, 10.0, lambda: True)
        g.speed_limits, g.cruise = (45.0, 80.0), 60.0      # the aircraft's (start() asks the link)
        u = np.array([0.0, 1.0, 0.0])                      # the slot flies north, level, at ALT
        slot0 = np.array([0.0, 0.0, ALT])
        out = []
        t = 0.0
        while t < DURATION_S:
            sim.step(0.1)
            t = sim.sim_time
            own.pump()
            n, e_, d_ = sim.vehicles[0].position_ned     # the truth; its NED frame is ours at home
            p = np.array([e_, n, -d_])
            slot_p = slot0 + u * V_SLOT * t
            e = slot_p - p
            d = float(np.linalg.norm(e))
            vel = u * V_SLOT + (e / d * min(K_P * d, CORR_MAX) if d > 1e-6 else 0.0)
            if with_slot:
                g.set_slot(slot_p, u * V_SLOT)
            g.send(t, p, vel)
            if t > DURATION_S - 25.0:
                out.append(float(e @ u))
        assert sim.vehicles[0].mode == "GUIDED", sim.vehicles[0].mode      # OFFBOARD (px4 flavour)
        return np.array(out)
    finally:
        sim.close()


@pytest.mark.sitl
def test_px4_flavour_trim_is_equivalent_airspeed_and_the_speed_loop_holds_the_slot():
    plain = _fly(with_slot=False)        # the speed command alone (the guidance before the loop)
    loop = _fly(with_slot=True)
    print(f"along-track error, last 25 s: plain median {np.median(plain):.1f} m, "
          f"speed loop median {np.median(loop):.1f} m (max |e| {np.abs(loop).max():.1f} m)")
    # the plain command settles ahead of the slot: (TAS/EAS - 1) x V / (TAS/EAS x k_p) ~ 60 m
    assert np.median(plain) < -40.0
    assert np.abs(loop).max() <= 10.0
