"""The real `mission-planner follow` process under link faults (extends test_follow_sitl.py's
single cut): the leader flies a mission in AUTO; relay A sits between the follower process and
the LEADER's port, relay B between it and its OWN vehicle's port. Both relays run on the
simulator's clock, so every cut below is in sim seconds, like the follower's timeout.

1. leader telemetry cut for 5 s, then 30 s: the follower vehicle reports LOITER in its HEARTBEAT
   (seen by an independent observer link) within the timeout (+ one tick and a mode change), the
   process prints the loss, then "rejoining" when the link returns, and the vehicle is back in
   OFFBOARD (GUIDED);
2. its own vehicle's link cut: no setpoints reach the autopilot, whose setpoint-loss failsafe
   takes over (LOITER + STATUSTEXT) after ``--fs-timeout``; afterwards the process takes it back;
3. the leader cut for good: the follower loiters and stays loitering;
and from the first to the last sample the follower's true position is outside every bare threat.
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from udp_relay import UdpRelay  # noqa: E402

from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.mavlink.mission_transfer import upload  # noqa: E402
from mission_planner.mavlink.vehicle import Vehicle  # noqa: E402
from mission_planner.mission import mission_from_waypoints  # noqa: E402
from mission_planner.scenario import load_scenario  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)
SPEEDUP = 30.0
TIMEOUT = 3.0          # --leader-timeout, sim s
FS_TIMEOUT = 3.0       # the vehicle's setpoint-loss failsafe, sim s
SCENARIO = f"""
name = "follow-faults"
[world]
size_m = [15000, 20000, 5000]
home = {{ lat = {HOME[0]}, lon = {HOME[1]}, alt_amsl_m = {HOME[2]} }}
[mission]
start_m = [100, 100, 800]
goal_m = [4000, 18000, 900]
planning_buffer_m = 0
[[threats]]
kind = "radar"
name = "R1"
center_m = [750, 5200, 0]
radius_m = 450
[[threats]]
kind = "aaa"
name = "A1"
center_m = [-1500, 14000, 0]
radius_m = 600
height_m = 3000
"""
LEG = np.array([[0.0, 4000, 800], [0, 9000, 800], [1000, 13000, 850], [1000, 30000, 850]])


@pytest.mark.sitl
@pytest.mark.slow
def test_follower_loiters_reports_rejoins_and_never_enters_a_threat(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    world = load_scenario(scen).world
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    configs = [VehicleConfig(home=HOME, airborne=(800.0, 0.0)),
               VehicleConfig(home=HOME, airborne=(650.0, 0.0), spawn_offset=(-400.0, 300.0),
                             fs_timeout_s=FS_TIMEOUT)]
    lines: list[str] = []
    with Simulator(configs, speedup=SPEEDUP, base_port=0) as sim:
        clock = lambda: sim.sim_time  # noqa: E731
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        lead = Vehicle(conn, 1, speedup=SPEEDUP)
        lead.handle(wait_heartbeat(conn, 1, timeout=5))
        lead.wait_position()
        upload(conn, mission_from_waypoints(LEG, frame, cruise_mps=60.0, takeoff=False).for_flavour("px4"), 1)
        oconn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[1]}")     # independent observer
        obs = Vehicle(oconn, 2, speedup=SPEEDUP)
        obs.handle(wait_heartbeat(oconn, 2, timeout=5))
        clearances: list[float] = []

        def watch(seconds: float, until=None) -> float:
            """Pump the observer and sample the true position for ``seconds`` sim s (or until)."""
            t0 = sim.sim_time
            while sim.sim_time - t0 < seconds:
                obs.pump(0.005)
                lead.pump()
                lat, lon, alt = sim.snapshot(1)["position_geodetic"]
                clearances.append(float(world.clearance(frame.to_enu(np.array([lat, lon, alt])))[0]))
                if until is not None and until():
                    return sim.sim_time - t0
            if until is not None:
                raise AssertionError(f"not within {seconds} sim s; events: {lines[-5:]}")
            return seconds

        def events(text: str) -> int:
            return sum(text in ln for ln in lines)

        with UdpRelay(("127.0.0.1", sim.ports[0]), clock=clock) as to_leader, \
                UdpRelay(("127.0.0.1", sim.ports[1]), clock=clock) as to_own:
            proc = subprocess.Popen(
                [sys.executable, "-m", "mission_planner.cli", "follow", "--leader", to_leader.url,
                 "--follower", to_own.url, "--scenario", str(scen), "--speedup", f"{SPEEDUP:g}",
                 "--leader-timeout", f"{TIMEOUT:g}"],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            reader = threading.Thread(target=lambda: [lines.append(ln.strip()) for ln in proc.stdout],
                                      daemon=True)
            reader.start()
            try:
                deadline = time.monotonic() + 30
                while not events("connected follower"):
                    assert time.monotonic() < deadline and proc.poll() is None, lines
                    time.sleep(0.02)
                lead.start_mission()
                watch(300.0, lambda: events("joined") > 0 and obs.in_mode("offboard"))
                report = []
                for k, cut in enumerate((5.0, 30.0)):
                    to_leader.cut(cut)
                    took = watch(TIMEOUT + 3.0, lambda: obs.in_mode("loiter"))
                    assert took >= TIMEOUT - 0.5, f"loitered {took:.1f} s after the cut: too early"
                    watch(TIMEOUT, lambda k=k: events("leader telemetry lost") == k + 1)
                    back = watch(cut + 15.0, lambda: obs.in_mode("offboard"))
                    assert events("rejoining") == k + 1
                    report.append(f"cut {cut:g} s: LOITER after {took:.1f} s, OFFBOARD again "
                                  f"{back:.1f} s after that")
                # the follower's own link: the autopilot's failsafe takes over
                n_texts = len(obs.tm.statustext)
                to_own.cut(20.0)
                took = watch(FS_TIMEOUT + 3.0, lambda: obs.in_mode("loiter"))
                assert took >= FS_TIMEOUT - 0.5
                watch(5.0, lambda: any("ailsafe" in t or "etpoint" in t for t in obs.tm.statustext[n_texts:]))
                fs_text = [t for t in obs.tm.statustext[n_texts:]][-1]
                watch(40.0, lambda: obs.in_mode("offboard"))
                report.append(f"own link cut: vehicle LOITER after {took:.1f} s ({fs_text!r}), "
                              f"taken back after the link returned")
                # the leader for good
                lost, rejoined = events("leader telemetry lost"), events("rejoining")
                to_leader.cut()
                watch(TIMEOUT + 3.0, lambda: obs.in_mode("loiter"))
                watch(30.0)
                assert obs.in_mode("loiter") and events("rejoining") == rejoined
                assert events("leader telemetry lost") == lost + 1
            finally:
                proc.terminate()
                proc.wait(20)
                reader.join(5)
        conn.close()
        oconn.close()
    print("\n" + "\n".join(ln for ln in lines if ln.startswith("event")))
    print("\n".join(report) + f"\nmin true clearance to a bare threat {min(clearances):.0f} m "
          f"over {len(clearances)} samples")
    assert min(clearances) > 0.0, "the follower entered a threat"
