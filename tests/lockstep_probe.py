"""The test process as a lock-step participant, to look at a simulator at exact sim times.

    sim = Simulator(configs, speedup=math.inf, base_port=0, gate=LockstepGate({1: 0.1, 2: 0.1}))
    probe = ClockProbe(sim, sysid=1, period_s=0.1)   # answers on vehicle 1's link
    t = probe.hold()          # the clock stands at t until ...
    sample(sim.snapshot(0))
    probe.release()           # ... we send the tick-done marker for t

Waiting is on a sim-time condition (the clock reaching our boundary, where the gate holds it),
never a wall-clock sleep standing in for a sim-time interval.
"""
from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator
from sitl_sim.simulator import LEAVE_MS


class ClockProbe:
    """A tick-done marker sender on vehicle ``sysid``'s link, gating every ``period_s``."""

    def __init__(self, sim: Simulator, sysid: int, period_s: float, wall_timeout_s: float = 60.0) -> None:
        self.sim, self.period_s, self.wall_timeout_s = sim, period_s, wall_timeout_s
        self.addr = ("127.0.0.1", sim.vehicle(sysid).port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        self.k = 0

    @property
    def t(self) -> float:
        """Our next boundary, sim seconds."""
        return self.k * self.period_s

    def hold(self) -> float:
        """Wait until the clock stands at our next boundary; returns its sim time."""
        deadline = time.monotonic() + self.wall_timeout_s
        while self.sim.sim_time < self.t - 1e-9:
            if time.monotonic() > deadline:
                raise AssertionError(f"clock stuck at {self.sim.sim_time:.2f} before {self.t:.2f}")
            time.sleep(0.0002)
        return self.t

    def release(self) -> None:
        """The tick-done marker for the boundary we hold: the clock may go on to the next one."""
        self._send(int(round(self.t * 1000)))
        self.k += 1

    def step(self) -> float:
        """release() then hold(): one period on."""
        self.release()
        return self.hold()

    def leave(self) -> None:
        self._send(LEAVE_MS)
        self.sock.close()

    def _send(self, ms: int) -> None:
        self.sock.sendto(mavlink.MAVLink_system_time_message(0, ms).pack(self.mav), self.addr)


def answer_positions(vehicle, until=None) -> None:
    """Make a ``mission_planner`` ``Vehicle`` client a lock-step participant on its own link:
    every GLOBAL_POSITION_INT of its vehicle read on that connection is answered with a tick-done
    marker, so the clock never runs ahead of what the client has read (no message lost in a socket
    buffer, every wait in sim time). Also the ones another reader of the connection takes (a
    mission upload's ``recv_match``): unanswered, the gate would hold the clock until its wall
    timeout dropped the client, and the rest of the test would run ungated. Once ``until()`` is
    true the client stops answering: the clock then stands at the next boundary, however long the
    test takes to look (a fast simulator otherwise runs on while a read loop still drains)."""
    previous = vehicle.on_message
    mav = vehicle.conn.mav
    last = [-1]

    def answer(msg) -> None:
        if (msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == vehicle.sysid
                and msg.time_boot_ms > last[0] and not (until is not None and until())):
            last[0] = msg.time_boot_ms
            mav.system_time_send(0, msg.time_boot_ms)

    def on_message(msg) -> None:        # Vehicle.pump's own UDP path skips pymavlink's hooks
        answer(msg)
        if previous is not None:
            previous(msg)

    vehicle.on_message = on_message
    vehicle.conn.message_hooks.append(lambda _conn, msg: answer(msg))
