"""The follower's slot preview when a pop-up makes the leader replan in flight (real UDP, our
SITL in lock-step, the real `follow` process).

The leader (this test, a lock-step participant like the demo's ground station) flies mission A
(north, then a right turn at 3.5 km) in AUTO; the follower process previews its slot from A's file
(`--leader-mission`). At ``REPLAN_S`` a pop-up AAA is announced on A's right-turn leg and, with
the clock held, the leader's mission is replaced by B the way `lead` does it on PX4 (a full
upload, MISSION_SET_CURRENT to its first item): a lead-in ahead, then straight on to 6 km.
Mission B's items are numbered from 0 again, so B's current items land on A's legs: a follower
that keeps A previews A's right turn while the leader flies straight on.

Run as a script it prints the figures of docs/threat-announce.md ("The follower's plan after a
replan"): `python tests/test_popup_preview_sitl.py` (this tree), and with
`PYTHONPATH=OTHER_TREE` for another one.
"""
from __future__ import annotations

import csv
import math
import re
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.autopilots import by_name
from mission_planner.mavlink.mission_transfer import PymavlinkMissionClient, upload, write_partial
from mission_planner.mavlink.threats import announcement_for, send_announcement
from mission_planner.mavlink.vehicle import Vehicle
from mission_planner.mission import mission_from_waypoints
from mission_planner.mission_files import write_plan
from mission_planner.world import AAA
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LockstepGate

HOME = (47.397742, 8.545594, 488.0, 0.0)
ALT = 600.0
OFFSET = (150.0, -150.0, 0.0)           # the slot: right of and behind the leader
REPLAN_S = 10.0                          # sim s of the clock (the mission starts at ~0.5 s)
AFTER_S = 55.0                           # flown after the replan
#: A: north, a right turn at 3.5 km (onto the pop-up's ground); B: straight on to 6 km
A = np.array([[0.0, 2000, ALT], [0, 3500, ALT], [3000, 6500, ALT], [3000, 30000, ALT]])
B = np.array([[0.0, 1000, ALT], [0, 6000, ALT], [-1500, 12000, ALT], [-1500, 30000, ALT]])
POPUP = AAA("P1", (2500.0, 5500.0, 0.0), 800.0, 2500.0)     # on A's leg after its right turn
SCENARIO = f"""
name = "popup-preview"
[world]
size_m = [20000, 40000, 5000]
home = {{ lat = {HOME[0]}, lon = {HOME[1]}, alt_amsl_m = {HOME[2]} }}
[mission]
start_m = [0, 0, {ALT:g}]
goal_m = [0, 30000, {ALT:g}]
planning_buffer_m = 0
"""


def fly(folder: Path, timeout_s: float = 240.0, paced: float | None = None, flavour: str = "px4",
        after_s: float = AFTER_S) -> dict:
    """Fly the case once (see the module doc); the follower's events and figures. ``paced``: at
    that speed-up instead of lock-step (the follower reads the new mission in a thread);
    ``flavour`` "ardupilot": both aircraft ArduPilot, B written the way `lead` does there (a
    partial write behind the current item, then that item + 1 made current); ``after_s``: sim-s
    flown after the replan."""
    folder = Path(folder)
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    scen = folder / "s.toml"
    scen.write_text(SCENARIO)
    plan_a = folder / "a.plan"
    mission_a = mission_from_waypoints(A, frame, cruise_mps=None, takeoff=False, change_speed=False)
    mission_b = mission_from_waypoints(B, frame, cruise_mps=None, takeoff=False, change_speed=False)
    write_plan(mission_a, plan_a, firmware=flavour)
    ap = by_name(flavour)
    log = folder / "follower.csv"
    configs = [VehicleConfig(flavour=flavour, home=HOME, airborne=(ALT, 0.0), mission_ready_s=0),
               VehicleConfig(flavour=flavour, home=HOME, airborne=(ALT, 0.0), spawn_offset=(OFFSET[1], OFFSET[0]))]
    gate = None if paced else LockstepGate({1: 0.1, 2: 0.1}, timeout_s=60.0, join_timeout_s=60.0)
    wall0 = time.monotonic()
    with Simulator(configs, speedup=paced or math.inf, base_port=0, gate=gate) as sim:
        url = f"udpout://127.0.0.1:{sim.ports[0]}"
        conn = connect_pymavlink(url)
        lead = Vehicle(conn, 1, speedup=paced or 1.0)
        lead.handle(wait_heartbeat(conn, 1, timeout=10))
        answered = [-1]

        def answer() -> None:
            if gate is not None and lead.tm.time_boot_ms > answered[0]:
                answered[0] = lead.tm.time_boot_ms
                conn.mav.system_time_send(0, answered[0])

        items_a = mission_a.for_flavour(flavour)
        upload(conn, items_a, 1)
        proc = subprocess.Popen(
            [sys.executable, "-m", "mission_planner.commands.follow_cmd", "--leader", url,
             "--follower", f"udpout://127.0.0.1:{sim.ports[1]}", "--leader-sysid", "1", "--follower-sysid", "2",
             "--scenario", str(scen), "--offset=" + ",".join(f"{x:g}" for x in OFFSET), "--profile", flavour,
             *(["--speedup", f"{paced:g}"] if paced else ["--lockstep"]), "--leader-mission", str(plan_a), "--log", str(log),
             "--duration", f"{REPLAN_S + after_s + 5.0:g}"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()
        try:
            lead.idle = answer
            lead.wait_position()
            if gate is None:        # paced: the clock does not wait for the follower's set-up
                lead.wait(lambda: any("connected follower" in ln for ln in lines) or proc.poll() is not None,
                          600.0, "the follower connected")
            lead.start_mission()
            lead.idle = None
            replan_at = REPLAN_S if gate is not None else lead.clock() + REPLAN_S
            replanned = None
            deadline = time.monotonic() + timeout_s
            while proc.poll() is None and time.monotonic() < deadline:
                if not lead.pump():
                    conn.select(0.05)      # the next datagram (a pump with a timeout reads it all out)
                    continue
                now = lead.clock()
                if replanned is None and now >= replan_at and (gate is None or lead.tm.time_boot_ms > answered[0]):
                    # at this instant, the clock held: the announcement, then the new mission
                    send_announcement(conn.mav, announcement_for(POPUP, frame, threat_id=1))
                    if ap.partial_mission_write:
                        start = lead.tm.mission_current + 1
                        new = [replace(it, seq=start + k) for k, it in enumerate(mission_b.for_flavour("px4"))]
                        write_partial(PymavlinkMissionClient(conn, 1), new, len(items_a))
                        conn.mav.mission_set_current_send(1, 1, start)
                    else:
                        upload(conn, mission_b.for_flavour(flavour), 1)
                        conn.mav.mission_set_current_send(1, 1, 0)
                    replanned = now
                answer()
                if replanned is not None and now - replanned >= after_s:
                    break
            if gate is not None:
                conn.mav.system_time_send(0, 0xFFFFFFFF)      # leave: the follower's own --duration ends it
            err = proc.communicate(timeout=60)[1]
            reader.join(timeout=10)
            out = "".join(lines)
        finally:
            if proc.poll() is None:
                proc.kill()
            conn.close()
    assert proc.returncode == 0, err[-3000:]
    assert replanned is not None, out[-2000:]
    events = [(float(m.group(1)), m.group(2)) for m in re.finditer(r"^event t=([0-9.]+) (.*)$", out, re.M)]
    rows = [r for r in csv.DictReader(open(log)) if float(r["t_s"]) >= replanned]
    t = np.array([float(r["t_s"]) for r in rows])
    err_m = np.array([float(r["slot_error_m"]) for r in rows])
    p = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows])
    win = t <= replanned + after_s
    return {"events": events, "replanned_s": replanned, "t": t, "slot_error": err_m,
            "rms_m": float(np.sqrt(np.mean(err_m[win] ** 2))), "max_m": float(err_m[win].max()),
            "min_popup_m": float(POPUP.signed_distance(p[win]).min()), "wall_s": time.monotonic() - wall0}


@pytest.mark.sitl
@pytest.mark.slow
def test_follower_reads_the_replanned_mission_and_previews_the_new_path(tmp_path):
    r = fly(tmp_path)
    t0 = r["replanned_s"]
    said = [(t, e) for t, e in r["events"] if "leader's plan" in e]
    # the doubt at the announcement or the change (same instant, the clock held; the follower's
    # own clock may stand one tick behind the leader's there), the read within the settle time
    # of it (+ one tick), and it is mission B
    doubt = [t for t, e in said if "in doubt" in e]
    assert doubt and t0 - 0.15 <= doubt[0] <= t0 + 0.3, said
    reads = [(t, e) for t, e in said if "read from its autopilot" in e]
    assert reads, said
    t_read, text = reads[-1]
    assert t0 + 0.8 <= t_read <= t0 + 1.5 and " of 5 items" in text, said   # B: 4 waypoints + the loiter
    # on the new plan the slot is held along B's straight leg; on A's the follower slowed for A's
    # right turn and fell ~100 m behind (the figures: the module doc)
    assert r["max_m"] < 50.0, (r["rms_m"], r["max_m"])
    assert r["min_popup_m"] > 1000.0


if __name__ == "__main__":  # python tests/test_popup_preview_sitl.py [px4|ardupilot [SPEEDUP]]
    import os
    import tempfile

    keep = os.environ.get("POPUP_PREVIEW_OUT")       # a folder to keep the follower's log in
    flavour = sys.argv[1] if len(sys.argv) > 1 else "px4"
    paced = float(sys.argv[2]) if len(sys.argv) > 2 else None     # a speed-up: paced, not lock-step
    with tempfile.TemporaryDirectory() as d:
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
        res = fly(Path(keep or d), paced=paced, flavour=flavour)
    for t, e in res["events"]:
        if "plan" in e or "threat" in e or "joined" in e:
            print(f"  t={t:.1f} {e}")
    print(f"replan at {res['replanned_s']:.1f} s; over the {AFTER_S:g} s after it: slot error RMS "
          f"{res['rms_m']:.1f} m, max {res['max_m']:.1f} m; nearest the pop-up's surface {res['min_popup_m']:.0f} m "
          f"(wall {res['wall_s']:.1f} s)")


@pytest.mark.sitl
def test_follower_reads_a_partial_write_behind_the_current_item(tmp_path):
    """ArduPilot: B written behind the item being flown (MISSION_WRITE_PARTIAL_LIST), the item
    after it made current -- to a follower's telemetry just the next item, the count grown by one;
    the announcement raised the doubt and the read 1 sim-s later has the new items."""
    r = fly(tmp_path, flavour="ardupilot", after_s=3.0)
    t0 = r["replanned_s"]
    said = [(t, e) for t, e in r["events"] if "leader's plan" in e]
    assert any("in doubt" in e and t0 - 0.15 <= t <= t0 + 0.3 for t, e in said), said
    # home, A's first waypoint (being flown), then B's 4 waypoints and its loiter
    assert any("read from its autopilot: 6 waypoints in 1 run(s) of 7 items" in e and t0 + 0.8 <= t <= t0 + 1.5
               for t, e in said), said
