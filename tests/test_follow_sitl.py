"""End to end: a leader flying a mission in AUTO, one follower steered by the real
`mission-planner follow --lockstep` process (px4 profile) over UDP, the simulator in lock-step:
the follower (every 0.1 sim-s) and this test (sampling the true states every 0.5 sim-s) gate its
clock.

Bounds on the formation error after the join (slot error = distance to the APF's ideal slot,
computed here from the simulator's true states, over 200 sim-s with three leader turns and a
radar whose 500 m influence shell the slot passes through):
* settled (not inside the shell in the 45 sim-s before): RMS <= 60 m, max <= 150 m.
  The APF's correction is 0.08 m/s per metre of slot error (a 12.5 s time constant), so 45 s is
  3.6 time constants; the leader's turns at up to 0.16 rad/s move a slot 212 m away at
  <= 34 m/s, within the follower's speed margin but with a turn-rate-limited lag: the logs
  show 2-15 m on straight legs and transients of up to ~130 m in the leader's turns.
* overall <= 500 m: while the paper's on/off threat term is active the follower deliberately
  leaves its slot, by up to the shell depth it must clear (Delta R = 500 m).
* never closer than 200 m to the threat surface (the paper's Table 3 figure).
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from mission_planner.apf import heading_and_pitch, ideal_positions
from mission_planner.frames import GeoPoint, LocalFrame, ned_to_enu
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import upload
from mission_planner.mavlink.vehicle import Vehicle
from mission_planner.mission import mission_from_waypoints
from mission_planner.scenario import load_scenario
from lockstep_probe import ClockProbe
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LockstepGate
from udp_relay import UdpRelay

HOME = (47.397742, 8.545594, 488.0, 0.0)
OFFSET = np.array([150.0, -150.0, -150.0])
WAIT_SPEEDUP = 20.0     # client waits end after sim_s / this (the paused clock answers at once)
PERIOD_S = 0.1          # the follower's control period
PROBE_S = 0.5           # this test's sampling period (a gate participant too)

SCENARIO = f"""
name = "follow-e2e"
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
center_m = [3594, 6946, 0]
radius_m = 1000
"""
LEG = np.array([[0.0, 4000, 800], [1500, 7000, 800], [4000, 9000, 900], [4000, 18000, 900]])


def _true_enu(sim: Simulator, i: int, frame: LocalFrame) -> tuple[np.ndarray, np.ndarray]:
    snap = sim.snapshot(i)
    lat, lon, alt = snap["position_geodetic"]
    return frame.to_enu(np.array([lat, lon, alt])), ned_to_enu(np.array(snap["state"].velocity_ned))


@pytest.mark.sitl
@pytest.mark.slow
def test_follow_process_keeps_formation_avoids_threat_and_loiters_on_leader_loss(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    sc = load_scenario(scen)
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    configs = [VehicleConfig(home=HOME, airborne=(800.0, 0.0)),
               VehicleConfig(home=HOME, airborne=(650.0, 0.0), spawn_offset=(-400.0, 300.0))]
    gate = LockstepGate({1: PROBE_S, 2: PERIOD_S})      # 1: this test's probe, 2: the follower
    with Simulator(configs, speedup=math.inf, base_port=0, gate=gate) as sim:
        probe = ClockProbe(sim, 1, PROBE_S)
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        lead = Vehicle(conn, 1, speedup=WAIT_SPEEDUP)
        lead.handle(wait_heartbeat(conn, 1, timeout=5))
        lead.wait_position()
        mission = mission_from_waypoints(LEG, frame, cruise_mps=60.0, takeoff=False)
        upload(conn, mission.for_flavour("px4"), 1)
        with UdpRelay(("127.0.0.1", sim.ports[0])) as relay:
            proc = subprocess.Popen(
                [sys.executable, "-m", "mission_planner.cli", "follow", "--leader", relay.url,
                 "--follower", f"udpout://127.0.0.1:{sim.ports[1]}", "--scenario", str(scen),
                 "--offset", ",".join(f"{x:g}" for x in OFFSET), "--lockstep",
                 "--leader-timeout", "3", "--log", str(tmp_path / "f.csv")],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            try:
                # the clock stands at 0 until the follower process is up; then the leader sets off
                assert "connected follower" in proc.stdout.readline()
                lead.start_mission()
                assert sim.sim_time == 0.0
                errors, clearances, times = [], [], []
                joined_at = near_since = None
                t = probe.hold()
                while t < 600.0:
                    lp, lv = _true_enu(sim, 0, frame)
                    fp, _ = _true_enu(sim, 1, frame)
                    az, pitch = heading_and_pitch(lv)
                    ideal = ideal_positions(lp, float(az[0]), float(pitch[0]), OFFSET[None])[0]
                    err = float(np.linalg.norm(fp - ideal))
                    clearance = float(sc.world.clearance(fp)[0])
                    # joined: within 100 m of the slot for 10 sim-s in a row (not a crossing)
                    if err >= 100.0:
                        near_since = None
                    elif near_since is None:
                        near_since = t
                    if joined_at is None and near_since is not None and t - near_since >= 10.0:
                        joined_at = near_since
                    if joined_at is not None:
                        errors.append(err)
                        clearances.append(clearance)
                        times.append(t)
                        if t - joined_at > 200.0:
                            break
                    t = probe.step()
                assert joined_at is not None, "the follower never came within 100 m of its slot"
                assert times[-1] - joined_at > 200.0
                errors, clear = np.array(errors), np.array(clearances[-len(errors):])
                times = np.array(times)
                # settled: no sample inside the radar's 500 m influence shell in the 45 sim-s
                # (3.6 correction time constants) before
                in_shell = times[clear <= 500.0]
                settled = np.array([not np.any((in_shell <= t) & (in_shell >= t - 45.0)) for t in times])
                rms = float(np.sqrt(np.mean(errors[settled] ** 2)))
                print(f"formation after join: max {errors.max():.0f} m overall; settled "
                      f"({settled.sum()} samples) rms {rms:.1f} m, max {errors[settled].max():.1f} m; "
                      f"min threat clearance {clear.min():.0f} m; shell visited {len(in_shell) > 0}")
                assert len(in_shell) > 0, "the test should take the slot through the shell"
                assert settled.sum() > 50
                assert rms <= 60.0 and errors[settled].max() <= 150.0
                assert errors.max() <= 500.0          # leaving the slot to clear a shell: <= its depth
                assert clear.min() >= 200.0, "the follower came within 200 m of the radar"
                assert sim.snapshot(1)["mode"] == "GUIDED"       # OFFBOARD in the px4 flavour

                # kill the leader's link: the follower must loiter within its 3 sim-s timeout
                relay.cut()
                cut_at = t
                while sim.snapshot(1)["mode"] != "LOITER":
                    assert t - cut_at < 3.0 + 2.0, "no loiter within the timeout"
                    t = probe.step()
                loiter_after = t - cut_at
                assert loiter_after >= 2.5          # and not before the timeout either
                relay.restore()
                back_at = t
                while sim.snapshot(1)["mode"] != "GUIDED":
                    assert t - back_at < 10.0, "did not rejoin after the link came back"
                    t = probe.step()
                assert gate.dropped == [], "a participant fell silent"
            finally:
                probe.leave()
                proc.terminate()
                out, _ = proc.communicate(timeout=20)
            assert proc.returncode == 0
            assert "loitering" in out and "rejoining" in out, out
            print(f"loiter {loiter_after:.2f} sim-s after the cut")
        conn.close()
    header = (tmp_path / "f.csv").read_text().splitlines()[0]
    assert header.startswith("t_s,state,x,y,z")
