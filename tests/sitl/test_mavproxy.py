"""MAVProxy (subprocess, non-interactive) loads a .waypoints file into the sim and lists it back."""
from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import pytest

from sitl_helpers import HOME, read_waypoints, run_mavproxy, write_waypoints, zigzag_mission
from sitl_sim import VehicleConfig

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(150)]

if not Path(sys.executable).with_name("mavproxy.py").exists() and shutil.which("mavproxy.py") is None:
    pytest.skip("MAVProxy not installed", allow_module_level=True)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_mavproxy_wp_load_and_save(make_sim, tmp_path, flavour):
    sim = make_sim([VehicleConfig(flavour=flavour, home=HOME)], speedup=5.0)
    sim.start()
    v = sim.vehicles[0]
    items, _ = zigzag_mission(flavour, n_waypoints=8)
    src = tmp_path / "in.waypoints"
    write_waypoints(src, items)
    out = run_mavproxy(v.port, f"wp load {src}", r"Loaded \d+ waypoints in|Sent all \d+ waypoints", tmp_path)
    assert f"Loaded {len(items)} waypoints" in out
    # the vehicle committed the whole mission (read its true state)
    deadline = time.monotonic() + 10
    while len(v.mission.stored[0]) != len(items) and time.monotonic() < deadline:
        time.sleep(0.01)
    stored = v.mission.stored[0]
    assert [m.command for m in stored] == [i.command for i in items]
    # MAVProxy truncates deg*1e7 to int: 1e-7 deg (1 cm) tolerance
    assert all(abs(m.x - i.x) <= 1 and abs(m.y - i.y) <= 1 for m, i in zip(stored, items))
    # list it back with a fresh MAVProxy: wp save writes what it downloaded
    dst = tmp_path / "out.waypoints"
    out = run_mavproxy(v.port, f"wp save {dst}", r"Saved \d+ waypoints to", tmp_path)
    rows = read_waypoints(dst)
    want = read_waypoints(src)
    assert len(rows) == len(want) == len(items)
    start = 1 if flavour == "ardupilot" else 0          # ArduPilot reports the real home at seq 0
    # what the vehicle stores of each item (its flavour's storage: rounded params, mapped frames)
    held = [[m.seq, 0, m.frame, m.command, m.param1, m.param2, m.param3, m.param4, m.x * 1e-7, m.y * 1e-7,
             m.z, m.autocontinue] for m in v.mission.download_items(0)]
    for got, exp in zip(rows[start:], held[start:]):
        assert got[0] == exp[0] and got[2:4] == exp[2:4] and got[11] == exp[11]   # seq, frame, command, autocont
        assert all(abs(a - b) < 1e-5 for a, b in zip(got[4:11], exp[4:11])), (got, exp)
    if flavour == "ardupilot":
        assert abs(rows[0][8] - HOME[0]) < 1e-6 and abs(rows[0][10] - HOME[2]) < 0.01
