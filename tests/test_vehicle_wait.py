"""``Vehicle.wait``: sim time decides; the wall clock only ends a wait on a silent link.

A fake link (no sockets) hands out GLOBAL_POSITION_INT messages whose ``time_boot_ms`` moves as
slowly as a vehicle starved of CPU: a wait whose wall time runs far past the nominal
``timeout_sim_s / speedup`` must still be judged by the vehicle's clock, and a link that stops
sending must end the wait after the silence guard.
"""
from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import common as mav

from mission_planner.errors import LinkError
from mission_planner.mavlink.vehicle import Vehicle


class SlowClockLink:
    """A pymavlink-like link: one position message per ``every_s`` wall seconds, its clock
    advancing ``sim_per_msg_s``; silent once ``silent_after_s`` wall seconds have passed."""

    def __init__(self, every_s: float, sim_per_msg_s: float, silent_after_s: float = float("inf")) -> None:
        self.m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.every_s, self.sim_per_msg_s = every_s, sim_per_msg_s
        self.t0 = self.next = time.monotonic()
        self.silent_after = self.t0 + silent_after_s
        self.sim_ms = 0

    def recv_match(self, blocking: bool = False, **_):
        now = time.monotonic()
        if now < self.next or now > self.silent_after:
            return None
        self.next = now + self.every_s
        self.sim_ms += int(self.sim_per_msg_s * 1000)
        msg = self.m.global_position_int_encode(self.sim_ms, 0, 0, 0, 0, 0, 0, 0, 0)
        msg.pack(self.m)             # sets the header: source system 1, component 1
        return msg

    def select(self, timeout: float) -> None:
        time.sleep(min(timeout, 0.005))


def test_a_slow_vehicle_is_judged_by_its_clock_not_the_wall():
    # speed-up 20: 2 sim-s is 0.1 s nominal, old guard 0.7 s wall; this vehicle runs at 2x
    # (0.05 sim-s every 25 ms), so 2 sim-s take ~1 s of wall time: no timeout before its clock
    # says so, and the wait ends by the clock (not by the silence guard: that leaves it < 2 s).
    # The link sends by the wall clock, so a loaded machine only makes this wait longer
    v = Vehicle(SlowClockLink(every_s=0.025, sim_per_msg_s=0.05), 1, speedup=20.0)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="timed out after 2 sim-s"):
        v.wait(lambda: False, 2.0, "nothing")
    wall = time.monotonic() - t0
    assert v.clock() >= 2.0
    assert wall > 0.8, wall          # beyond the old wall guard (0.7 s)


def test_a_predicate_met_late_in_wall_time_is_met():
    link = SlowClockLink(every_s=0.025, sim_per_msg_s=0.05)
    v = Vehicle(link, 1, speedup=20.0)
    v.wait(lambda: v.clock() >= 1.5, 2.0, "1.5 sim-s")      # ~0.75 s wall, past the nominal 0.1 s
    assert v.clock() >= 1.5


def test_a_silent_link_ends_the_wait_on_the_wall_guard():
    # sends for 0.2 s, then nothing: the clock stops at ~0.4 sim-s; the guard (2 x nominal + 2 s
    # of silence, nominal 0.5 s) ends the wait ~3 s after the last message
    v = Vehicle(SlowClockLink(every_s=0.025, sim_per_msg_s=0.05, silent_after_s=0.2), 1, speedup=20.0)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="timed out"):
        v.wait(lambda: False, 10.0, "nothing")
    wall = time.monotonic() - t0
    assert v.clock() < 10.0          # ended by the guard, not by the clock
    assert 2.9 < wall < 60.0, wall
