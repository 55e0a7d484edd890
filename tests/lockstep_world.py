"""A lock-stepped ``Simulator`` driven from the test's own thread, and a pymavlink connection
whose blocking waits move that world on: a client's timeouts become sim seconds, so a protocol
exchange gives the same result on an idle machine and on a loaded one.

    sim = Simulator(configs, lockstep=True, base_port=0)
    world = World(sim)                       # add UdpRelay(..., clock=world.clock) to world.relays
    lc = LockstepConn(connect_pymavlink(url), world)
    client = PymavlinkMissionClient(lc, sysid, clock=world.clock)

Loopback UDP delivers synchronously, so "nothing in flight" (``World.settle`` moved nothing) is
the moment the world may take one physics step.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from sitl_sim import Simulator

if TYPE_CHECKING:
    from udp_relay import UdpRelay


class World:
    """A lock-stepped simulator and the relays in front of it, advanced from one thread."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.relays: list[UdpRelay] = []

    def clock(self) -> float:
        return self.sim.sim_time

    def settle(self) -> bool:
        """Move every datagram in flight without letting time pass; True if any moved."""
        moved = sum(r.pump() for r in self.relays)
        self.sim.poll()
        moved += sum(r.pump() for r in self.relays)
        return moved > 0

    def step(self) -> None:
        self.sim.step(self.sim.dt)
        self.settle()

    def run_for(self, seconds: float) -> None:
        end = self.clock() + seconds
        while self.clock() < end:
            self.step()


class LockstepConn:
    """A pymavlink connection whose blocking waits advance the ``World`` (sim-second timeouts)."""

    def __init__(self, conn, world: World) -> None:
        self._conn, self._world = conn, world

    def __getattr__(self, name):
        return getattr(self._conn, name)

    def recv_match(self, condition=None, type=None, blocking=False, timeout=None):
        w = self._world
        deadline = None if timeout is None else w.clock() + timeout
        while True:
            m = self._conn.recv_match(condition=condition, type=type, blocking=False)
            if m is not None or not blocking:
                return m
            if w.settle():
                continue
            if deadline is not None and w.clock() >= deadline:
                return None
            w.step()
