"""The follower's hold on PX4 (our px4 flavour over real UDP, paced; every condition in sim time):
the DO_REPOSITION that starts the hold leaves OFFBOARD at once when it arrives, but a lost one is
resent only after its 5 sim-s timeout, and OFFBOARD without setpoints for COM_OF_LOSS_T (1 sim-s
on the real PX4 SITL; set so here) is PX4's offboard-loss failsafe: a loiter where the aircraft
happens to be, not at the hold's centre clear of the threats. The follower keeps streaming a
setpoint at the hold's centre while it waits for the answer (``Follower._streaming_to``)."""
from __future__ import annotations

import io

import numpy as np
import pytest

from mission_planner.follower import Follower, FollowerConfig
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.vehicle import Vehicle, mavlink
from mission_planner.world import AAA, World
from sitl_sim import Simulator, VehicleConfig

HOME = (47.397742, 8.545594, 488.0, 0.0)
SPEEDUP = 20.0
OF_LOSS_S = 1.0


@pytest.mark.sitl
def test_a_lost_hold_command_does_not_start_the_offboard_loss_failsafe():
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    cfg = VehicleConfig(flavour="px4", home=HOME, airborne=(600.0, 0.0), fs_timeout_s=OF_LOSS_S)
    with Simulator([cfg], speedup=SPEEDUP, base_port=0) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        own = Vehicle(conn, 1, speedup=SPEEDUP)
        own.handle(wait_heartbeat(conn, 1, timeout=10))
        own.wait_position()
        # OFFBOARD the way the follower's PX4 guidance enters it: streaming first, asked meanwhile
        ahead = lambda: frame.to_geodetic(own.position_enu(frame) + np.array([0.0, 600.0, 0.0]))  # noqa: E731
        t0 = own.clock()
        next_sp = [t0]

        def stream() -> None:
            if own.clock() >= next_sp[0]:
                next_sp[0] = own.clock() + 0.1
                own.send_position_target(ahead(), None)
                if own.clock() - t0 > 1.0 and not own.in_mode("offboard"):
                    own.request_mode("offboard")

        own.idle = stream
        own.wait(lambda: own.in_mode("offboard") and own.clock() - t0 > 2.0, 20.0, "OFFBOARD")
        own.idle = None
        # a threat beside the aircraft: the hold's centre moves off it, a DO_REPOSITION
        p = own.position_enu(frame)
        world = World((1e5, 1e5, 1e4), (AAA("T", (float(p[0]) + 900.0, float(p[1]), 0.0), 500.0, 3000.0),),
                      frame.origin, 0.0)
        f = Follower(FollowerConfig("udpout://127.0.0.1:9", "udpout://127.0.0.1:9", np.zeros(3), world=world,
                                    speedup=SPEEDUP), out=io.StringIO(), progress=None)
        f.own, f.frame = own, frame
        sent = conn.mav.command_int_send
        lost = []

        def lossy(*args, **kw):
            if args[3] == mavlink.MAV_CMD_DO_REPOSITION and not lost:
                lost.append(own.clock())             # the first copy never arrives
                return None
            return sent(*args, **kw)

        conn.mav.command_int_send = lossy
        n_texts = len(own.tm.statustext)
        f._hold()
        assert lost and f._hold_at is not None, f.events
        # the resend landed: PX4's hold (LOITER; its HEARTBEAT may come just after the ACK), after
        # more than the loss timeout
        own.wait(lambda: own.in_mode("loiter"), 1.0, "LOITER")
        assert own.clock() - lost[0] > OF_LOSS_S
        texts = own.tm.statustext[n_texts:]
        assert not any("ailsafe" in t for t in texts), texts
        conn.close()
