# ruff: noqa: E402
"""Are SET_MESSAGE_INTERVAL rates per link on the real autopilots? (docs/lockstep.md, SITL and
start-up cost: sitl_sim gives every client address its own stream table on the same grounds.)

Two links to one autopilot; messages per wall second by type on both, then link A asks for
ATTITUDE off and GLOBAL_POSITION_INT at 2 Hz, and both are counted again. ArduPlane: SERIAL0
and SERIAL1 (TCP 5760+10N, 5762+10N); PX4: the API instance (UDP 14540+N) and the GCS instance.

    PEERS_DIR=DIR python tests/peer/measure/streams_per_link.py [arduplane|px4]
"""
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import peers
from pymavlink import mavutil

M = mavutil.mavlink
SPEEDUP = 1.0
WINDOW_S = 6.0
SHOW = ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "VFR_HUD", "GPS_RAW_INT")


def count(links: dict, sysid: int, seconds: float) -> dict[str, Counter]:
    got = {k: Counter() for k in links}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for k, c in links.items():
            while True:
                m = c.recv_match(blocking=False)
                if m is None:
                    break
                if m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
                    got[k][m.get_type()] += 1
        time.sleep(0.005)
    return got


def show(title: str, got: dict[str, Counter]) -> None:
    print(title)
    for k, c in got.items():
        print(f"  {k:>4}: " + "  ".join(f"{t} {c[t] / WINDOW_S:5.1f}/s" for t in SHOW))


def main(kind: str) -> None:
    if kind == "arduplane":
        p = peers.start_arduplane(speedup=SPEEDUP, home=(-35.363261, 149.165230, 584.0, 353.0))
        a = peers.connect(p)
        b = mavutil.mavlink_connection(f"tcp:127.0.0.1:{5762 + 10 * p.instance}", source_system=246,
                                       autoreconnect=False)
        peers.wait_heartbeat(b, p.sysid, 60.0, p)
        # ArduPilot streams only what SRn_ asks per serial port; give both the same start
        for c in (a, b):
            c.mav.request_data_stream_send(p.sysid, 1, M.MAV_DATA_STREAM_ALL, 4, 1)
    else:
        p = peers.start_px4(speedup=SPEEDUP, home=(47.397742, 8.545594, 488.0))
        a = peers.connect(p)
        b = mavutil.mavlink_connection(f"udpin:0.0.0.0:{p.extra['gcs_port']}", source_system=246)
        peers.wait_heartbeat(b, p.sysid, 60.0, p)
    links = {"A": a, "B": b}
    try:
        time.sleep(3.0)
        show(f"{kind}: before (messages per wall s, speed-up {SPEEDUP:g})", count(links, p.sysid, WINDOW_S))
        for mid, us in ((M.MAVLINK_MSG_ID_ATTITUDE, -1), (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500000)):
            a.mav.command_long_send(p.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
        count(links, p.sysid, 1.0)
        show("after A asked: ATTITUDE off, GLOBAL_POSITION_INT 2 Hz", count(links, p.sysid, WINDOW_S))
    finally:
        for c in links.values():
            c.close()
        p.stop()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "arduplane")
