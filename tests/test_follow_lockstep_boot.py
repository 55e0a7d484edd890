"""`mission-planner follow --lockstep` against vehicles that boot as the real ones do (no GPS fix
for the first sim seconds): the follower's pre-flight wait answers the lock-step gate, so the
clock runs through the boot instead of standing at 0 until the simulator's join timeout.

The simulator runs in this process, gated by the follower alone (every 0.1 sim-s); the follower
process runs 2 sim-s after its set-up and exits. Lean: ~3 s wall, sim time decides.
"""
from __future__ import annotations

import math
import re
import subprocess
import sys

import pytest

from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LockstepGate

HOME = (47.397742, 8.545594, 488.0, 0.0)
GPS_READY_S = 4.0


@pytest.mark.sitl
def test_follower_preflight_wait_answers_the_gate_through_the_boot():
    configs = [VehicleConfig(flavour="ardupilot", home=HOME, gps_ready_s=GPS_READY_S),
               VehicleConfig(flavour="ardupilot", home=HOME, gps_ready_s=GPS_READY_S, spawn_offset=(0.0, 150.0))]
    # if the pre-flight wait did not answer, the clock would stand at 0 (no fix ever) and the
    # follower's own wait would time out: a non-zero exit
    gate = LockstepGate({2: 0.1}, timeout_s=60.0, join_timeout_s=60.0)
    with Simulator(configs, speedup=math.inf, base_port=0, gate=gate) as sim:
        r = subprocess.run(
            [sys.executable, "-m", "mission_planner.commands.follow_cmd",
             "--leader", f"udpout://127.0.0.1:{sim.ports[0]}", "--follower", f"udpout://127.0.0.1:{sim.ports[1]}",
             "--profile", "ardupilot", "--lockstep", "--duration", "2"],
            capture_output=True, text=True, timeout=120)
        end = sim.sim_time
        dropped = list(gate.dropped)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r"event t=([0-9.]+) connected follower", r.stdout)
    assert m, r.stdout
    t_connected = float(m.group(1))
    # set-up ends at the first tick instant with a fix and a home on both vehicles: after the
    # boot, on the follower's 0.1 s grid, within one HOME_POSITION interval (2 s) of the fix
    assert GPS_READY_S <= t_connected <= GPS_READY_S + 2.5, r.stdout
    assert abs(t_connected * 10 - round(t_connected * 10)) < 1e-6, t_connected
    assert dropped == []
    # the follower left after 2 sim-s of ticking; the clock then ran free (nobody gating), so
    # only a lower bound holds
    assert end >= t_connected + 2.0
