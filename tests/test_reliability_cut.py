"""A failed or cancelled upload leaves the previous mission intact and flyable.

The real ``mission-planner upload`` process sends a 100-item mission through the relay; part way
(after ``CUT_AFTER`` datagrams from the client) the link is cut for good, or the client is
killed. Then: exit 4 with a one-line error (cut), the vehicle cancels the half transfer on its own
timeout, ``mission-planner download`` over a clean link gives back exactly the old mission, and
the vehicle flies it (AUTO, MISSION_ITEM_REACHED for its first items).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from udp_relay import UdpRelay  # noqa: E402

from mission_planner.autopilots import PX4  # noqa: E402
from mission_planner.mavlink.session import upload_file  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.mavlink.mission_transfer import differences  # noqa: E402
from mission_planner.mavlink.vehicle import Vehicle  # noqa: E402
from mission_planner.mission import mission_from_waypoints  # noqa: E402
from mission_planner.mission_files import read_mission, write_mission  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)
SPEEDUP = 30.0
FLY_SPEEDUP = 150.0     # the flight after the download, timed by sim time alone
CUT_AFTER = 40
MP = [sys.executable, "-m", "mission_planner.cli"]
pytestmark = pytest.mark.sitl


def _missions(tmp: Path) -> tuple[Path, Path]:
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    old = mission_from_waypoints(np.array([[0, 1500, 150], [600, 3000, 160], [0, 4500, 170],
                                           [-600, 6000, 160]], float), frame, cruise_mps=60.0)
    n = 97
    new = mission_from_waypoints(np.column_stack([np.linspace(-3000, 3000, n), np.linspace(1000, 15000, n),
                                                  np.full(n, 400.0)]), frame, cruise_mps=60.0)
    assert len(new) == 100
    po, pn = tmp / "old.plan", tmp / "new.plan"
    write_mission(old, po)
    write_mission(new, pn)
    return po, pn


@pytest.mark.parametrize("how", ["cut", "kill"])
def test_interrupted_upload_keeps_old_mission_flyable(tmp_path, how):
    old_path, new_path = _missions(tmp_path)
    with Simulator([VehicleConfig(home=HOME)], speedup=SPEEDUP, base_port=0) as sim:
        v = sim.vehicles[0]
        direct = f"udpout://127.0.0.1:{v.port}"
        upload_file(old_path, direct)
        # the relay itself cuts after CUT_AFTER client datagrams (mid-transfer on any load);
        # "kill" then kills the client, so the vehicle sees it stop at the same point
        with UdpRelay(("127.0.0.1", v.port), cut_after_up=CUT_AFTER) as relay:
            # --timeout 3: after the cut each of the 2 attempts waits that long (wall: a client
            # cannot tell a dead link by anything else), not the default 10
            proc = subprocess.Popen(MP + ["upload", str(new_path), "--connect", relay.url, "--attempts", "2",
                                          "--timeout", "3"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            deadline = time.monotonic() + 600            # hang guard only (interpreter start-up)
            while not relay.is_cut and proc.poll() is None:
                assert time.monotonic() < deadline
                time.sleep(0.005)
            assert relay.is_cut and v.mission.uploading, "the cut must land mid-transfer"
            if how == "kill":
                proc.send_signal(signal.SIGKILL)
            out, err = proc.communicate(timeout=600)
        if how == "cut":
            assert proc.returncode == 4, err
            last = err.strip().splitlines()[-1]
            assert last.startswith("mission-planner upload: error: ") and "incomplete" in last, err
            assert "Traceback" not in err
        else:
            assert proc.returncode == -signal.SIGKILL
        assert "uploaded and verified" not in out
        t0 = sim.sim_time
        while v.mission.uploading:                 # the vehicle's own timeout (sim time)
            assert sim.sim_time - t0 < 10.0
            time.sleep(0.01)
        back = tmp_path / "back.plan"
        # the download in this process (the CLI's main): no interpreter start to wait for
        from mission_planner.cli import main
        assert main(["download", "--connect", direct, "-o", str(back)]) == 0
        old = PX4().normalise(read_mission(old_path).for_flavour("px4"))   # as the vehicle stores it
        assert differences(old, read_mission(back).for_flavour("px4")) == []
        # and it flies: AUTO, the first items reached (timed by sim time alone: fly it faster)
        sim.set_speedup(FLY_SPEEDUP)
        conn = connect_pymavlink(direct)
        try:
            own = Vehicle(conn, 1, speedup=FLY_SPEEDUP)
            own.handle(wait_heartbeat(conn, 1, timeout=5.0))
            own.wait_position()
            # the PX4 altitude controller's reset, as every launch of ours does before arming: its
            # reference starts at 0 m AMSL at boot and sank the aircraft into the ground when the
            # arming came soon after the boot (the waits' rounds once took 20 ms each, 3 sim-s at
            # this speed-up, and hid it)
            own.autopilot.before_takeoff(own)
            own.arm()
            own.start_mission()
            own.wait(lambda: {0, 2, 3} <= set(own.tm.reached), 400.0, "MISSION_ITEM_REACHED 0..3")
            assert v.mode == "AUTO" and len(v.ap.mission) == len(old)
        finally:
            conn.close()
