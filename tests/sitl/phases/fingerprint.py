"""A digest of everything a scripted lock-step run of the simulator produces (a measuring tool).

    python tests/sitl/phases/fingerprint.py [FLAVOUR] [BOUNDARIES]
    PYTHONPATH=PREV python tests/sitl/phases/fingerprint.py ...      # another tree's sitl_sim

Four vehicles in one process (the leader taking off, three in GUIDED on setpoint streams),
four clients with a socket per vehicle (per-client stream tables as the demo's ask for), the
boundary output of the gate (``force_due``, hold, both ``release`` rounds) every 0.1 s, each
follower answering with its setpoint and tick-done marker in one datagram, now and then a trim
PARAM_SET and a REQUEST_MESSAGE. The SHA-256 covers every datagram each client received (the
SYSTEM_TIME's wall-clock field left out) and every vehicle's state and mode after every
boundary: two trees whose digests are equal produced the same bytes and states, bit for bit.
``measure_pair.py --fingerprint`` runs it in both trees.
"""
from __future__ import annotations

import hashlib
import math
import socket
import sys

from pymavlink.dialects.v20 import common as C

from sitl_sim.simulator import Simulator
from sitl_sim.vehicle import DEFAULT_HOME, VehicleConfig, spaced_home

N = 4
_GATED = (C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, C.MAVLINK_MSG_ID_ATTITUDE)


def run(flavour: str = "px4", boundaries: int = 1200) -> str:
    """The hex digest of one scripted run."""
    configs = [VehicleConfig(flavour=flavour, home=spaced_home(DEFAULT_HOME, i, 200.0),
                             airborne=(150.0, 30.0 * i) if i else None, gps_ready_s=2.0 if i == 0 else 0,
                             mission_ready_s=0) for i in range(N)]
    sim = Simulator(configs, lockstep=True, base_port=0, dt=0.02)
    digest = hashlib.sha256()
    clients: list[list[tuple[socket.socket, C.MAVLink]]] = []
    try:
        for c in range(4):
            row = []
            for v in sim.vehicles:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                s.setblocking(False)
                mav = C.MAVLink(None, srcSystem=250 - c, srcComponent=190)
                s.sendto(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav), ("127.0.0.1", v.port))
                row.append((s, mav))
            clients.append(row)

        def send(c: int, i: int, msg) -> None:
            s, mav = clients[c][i]
            s.sendto(msg.pack(mav), ("127.0.0.1", sim.vehicles[i].port))

        def drain() -> None:
            for ci, row in enumerate(clients):
                for vi, (s, _) in enumerate(row):
                    while True:
                        try:
                            d = s.recv(65535)
                        except BlockingIOError:
                            break
                        digest.update(bytes((ci, vi)))
                        i = 0
                        while i < len(d):        # frame by frame: SYSTEM_TIME's unix time is wall clock
                            ln = 12 + d[i + 1] + (13 if d[i + 2] & 1 else 0)
                            mid = d[i + 7] | d[i + 8] << 8 | d[i + 9] << 16
                            digest.update(d[i + 18:i + ln - 2] if mid == C.MAVLINK_MSG_ID_SYSTEM_TIME
                                          else d[i:i + ln])
                            i += ln

        def setpoint(i: int, t_ms: int, course: float):
            v = sim.vehicles[i]
            n, e, d = v.position_ned
            lat, lon, alt = v.frame.ned_to_geodetic(n + 300 * math.cos(course), e + 300 * math.sin(course), d)
            return C.MAVLink_set_position_target_global_int_message(
                t_ms, i + 1, 1, C.MAV_FRAME_GLOBAL_INT, 0b0000110111000000, int(lat * 1e7), int(lon * 1e7),
                alt + 5, 20.0 * math.cos(course), 20.0 * math.sin(course), 0.5, 0, 0, 0, 0, 0)

        sim.poll()
        drain()
        for i in range(N):      # the observer asks for GLOBAL_POSITION_INT at 5 Hz, the followers SYS_STATUS off
            send(0, i, C.MAVLink_command_long_message(i + 1, 1, C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 200000,
                                                      0, 0, 0, 0, 0))
            for c in (1, 2, 3):
                send(c, i, C.MAVLink_command_long_message(i + 1, 1, C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 1, -1,
                                                          0, 0, 0, 0, 0))
        sim.poll()
        drain()
        for i in (1, 2, 3):
            send(i, i, setpoint(i, 0, 0.3 * i))
        sim.poll()
        drain()
        trim = b"FW_AIRSPD_TRIM" if flavour == "px4" else b"TRIM_ARSPD_CM"
        for i in (1, 2, 3):
            mode = (1, 6) if flavour == "px4" else (1, 15)      # OFFBOARD / GUIDED
            send(i, i, C.MAVLink_command_long_message(i + 1, 1, C.MAV_CMD_DO_SET_MODE, 0, *mode, 0, 0, 0, 0, 0))
            send(i, i, C.MAVLink_param_set_message(i + 1, 1, trim, 55.0, 9))
        send(0, 0, C.MAVLink_command_long_message(1, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        sim.poll()
        drain()
        sim.vehicles[0].ap.set_mode("TAKEOFF")
        ticks = 0
        for b in range(boundaries):
            for _ in range(5):
                vs = sim.vehicles
                if ticks % 5 == 4:            # the step that ends on the boundary, as the gate runs it
                    for v in vs:
                        v.force_due(_GATED, (ticks + 1) * 0.02)
                        v.endpoint.hold = True
                    for v in vs:
                        v.tick(ticks * 0.02, 0.02)
                    for v in vs:
                        v.endpoint.release(False)
                    for v in vs:
                        v.endpoint.release(True)
                else:
                    for v in vs:
                        v.tick(ticks * 0.02, 0.02)
                ticks += 1
            sim.sim_time = ticks * 0.02
            drain()
            ms = int(round(ticks * 20))
            for i in (1, 2, 3):
                s, mav = clients[i][i]
                d = setpoint(i, ms, 0.3 * i + b * 0.01).pack(mav) + C.MAVLink_system_time_message(0, ms).pack(mav)
                if b % 37 == 0:
                    d += C.MAVLink_param_set_message(i + 1, 1, trim, 55.0 + b % 3, 9).pack(mav)
                s.sendto(d, ("127.0.0.1", sim.vehicles[i].port))
            if b % 50 == 7:
                send(0, 0, C.MAVLink_command_long_message(1, 1, C.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0))
            for v in sim.vehicles:
                v.on_readable(sim.sim_time)
            drain()
            for v in sim.vehicles:
                digest.update(repr(v.ap.state).encode())
                digest.update(v.mode.encode())
    finally:
        for row in clients:
            for s, _ in row:
                s.close()
        sim.close()
    return digest.hexdigest()


if __name__ == "__main__":
    print(run(sys.argv[1] if len(sys.argv) > 1 else "px4", int(sys.argv[2]) if len(sys.argv) > 2 else 1200))
