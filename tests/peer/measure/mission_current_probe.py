"""What the real autopilots' MISSION_CURRENT tells another client when a mission is replaced:
``PEERS_DIR=... python tests/peer/measure/mission_current_probe.py [px4|arduplane|px4-flavour|ardupilot-flavour ...]``
(the last two: our SITL's flavours, no peers needed).

For each: the real SITL (``peers.py``), on the ground; a 3-waypoint mission uploaded, then a
5-waypoint one, then (ArduPlane, which serves partial writes) 2 items rewritten in place at
seq 2 with MISSION_WRITE_PARTIAL_LIST. After each step, the (seq, total, mission_state,
mission_mode) of the MISSION_CURRENT messages that came in the next 3 wall seconds, and whether a
MISSION_ACK reached this second, passive client. docs/threat-announce.md ("The follower's plan
after a replan") reports it.
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE.parent.parent)]
import peers  # noqa: E402

from mission_planner.autopilots import by_name  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.mavlink.mission_transfer import PymavlinkMissionClient, write_partial  # noqa: E402
from mission_planner.mission import mission_from_waypoints  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)


def _watch(conn, sysid: int, seconds: float) -> tuple[list[tuple], bool]:
    seen, acked = [], False
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(type=["MISSION_CURRENT", "MISSION_ACK"], blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != sysid:
            continue
        if m.get_type() == "MISSION_ACK":
            acked = True
        else:
            s = (m.seq, m.total, m.mission_state, m.mission_mode)
            if not seen or seen[-1] != s:
                seen.append(s)
    return seen, acked


def probe(kind: str) -> None:
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    ap = by_name("px4" if kind.startswith("px4") else "ardupilot")
    if kind.endswith("-flavour"):                       # our SITL's flavour, the same steps
        from sitl_sim import Simulator, VehicleConfig
        peer = Simulator([VehicleConfig(flavour=ap.name, home=HOME, mission_ready_s=0)], speedup=10, base_port=0)
    elif kind == "px4":
        peer = peers.start_px4(speedup=2.0, home=HOME[:3])
    else:
        peer = peers.start_arduplane(speedup=2.0, home=HOME)
    with peer:
        if kind.endswith("-flavour"):
            url = f"udpout://127.0.0.1:{peer.ports[0]}"
            up, watcher = connect_pymavlink(url), connect_pymavlink(url, source_system=246)
            wait_heartbeat(up, 1, timeout=10)
            peer.sysid = 1
        elif kind == "px4":
            up = peers.connect(peer)                    # its API link (this client uploads)
            watcher = connect_pymavlink(f"udpin://0.0.0.0:{peer.extra['gcs_port']}", source_system=246)
        else:
            up = peers.connect(peer)                    # SERIAL0
            watcher = connect_pymavlink(f"tcp://127.0.0.1:{5762 + 10 * peer.instance}", source_system=246)
        wait_heartbeat(watcher, peer.sysid, timeout=60)
        client = PymavlinkMissionClient(up, peer.sysid, 1)

        def mission(n: int):
            pts = np.array([[0.0, 1000.0 * (k + 1), 300.0] for k in range(n)])
            return ap.layout(mission_from_waypoints(pts, frame, cruise_mps=None, takeoff=True, change_speed=False))

        def step(what: str, act) -> None:
            deadline = time.monotonic() + 120.0
            while True:
                try:
                    act()
                    break
                except Exception as e:                  # noqa: BLE001 -- booting: refused for a while
                    if time.monotonic() > deadline:
                        raise
                    print(f"  ({what}: {e}; again)", flush=True)
                    time.sleep(2.0)
            seen, acked = _watch(watcher, peer.sysid, 3.0)
            print(f"{kind}: {what}: MISSION_CURRENT (seq, total, state, mode) seen {seen}; "
                  f"MISSION_ACK on the other link: {acked}", flush=True)

        first, second = mission(3), mission(5)
        step(f"{len(first)} items uploaded", lambda: client.upload(first))
        step(f"{len(second)} items uploaded", lambda: client.upload(second))
        if ap.partial_mission_write:
            new = [replace(it, seq=2 + k, x=it.x + 1000) for k, it in enumerate(second[2:4])]
            step("2 items rewritten at seq 2 (partial)", lambda: write_partial(client, new, len(second)))
        up.close()
        watcher.close()


if __name__ == "__main__":
    for k in sys.argv[1:] or ["px4", "arduplane", "px4-flavour", "ardupilot-flavour"]:
        probe(k)
