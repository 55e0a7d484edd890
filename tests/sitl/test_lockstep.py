"""The lock-step gate over real UDP: the clock waits for tick-done markers, serves everything
else while it waits, and never hangs on a silent participant.

A participant here is a plain pymavlink link sending SYSTEM_TIME(time_unix_usec=0,
time_boot_ms=T) markers, exactly what `mission-planner follow --lockstep` sends.
"""
from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim import Simulator, VehicleConfig
from sitl_sim.simulator import LEAVE_MS, LockstepGate

pytestmark = pytest.mark.sitl


def _link(sim: Simulator, index: int):
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.ports[index]}", source_system=255,
                                   source_component=190)
    c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return c


def _held(sim: Simulator, wall_s: float = 0.3) -> float:
    """Sim time after ``wall_s`` wall seconds, asserting it did not move meanwhile."""
    t = sim.sim_time
    time.sleep(wall_s)
    assert sim.sim_time == t, f"clock moved from {t} to {sim.sim_time} without a marker"
    return t


def _wait_sim(sim: Simulator, pred, wall_s: float = 10.0) -> None:
    deadline = time.monotonic() + wall_s
    while not pred(sim.sim_time):
        assert time.monotonic() < deadline, f"sim time stuck at {sim.sim_time}"
        time.sleep(0.001)


def _gated(participants, first: VehicleConfig | None = None, **kw) -> Simulator:
    gate = LockstepGate(participants, **kw)
    sim = Simulator([first or VehicleConfig(airborne=(300.0, 0.0)), VehicleConfig(airborne=(300.0, 90.0))],
                    speedup=math.inf, base_port=0, gate=gate)
    sim.start()
    return sim


def test_clock_advances_one_period_per_marker_and_sends_the_boundary_position():
    sim = _gated({2: 0.1})
    try:
        c = _link(sim, 1)
        first = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
        assert first is not None and first.time_boot_ms == 0      # where it is now, at once
        assert _held(sim) == 0.0
        stamps = [0]
        while sim.sim_time < 2.0 - 1e-9:
            c.mav.system_time_send(0, stamps[-1])
            m = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
            assert m is not None
            stamps.append(m.time_boot_ms)
            # never more than one period ahead of the last answer
            assert sim.sim_time <= (stamps[-2] + 1) / 1000.0 + 0.1 + 1e-9, (sim.sim_time, stamps[-2])
        # a position at every boundary, stamped with the boundary's time (ms, truncated)
        for k in range(1, 21):
            assert any(abs(s - 100 * k) <= 1 for s in stamps), (k, stamps)
        last = round(stamps[-2] / 100.0) / 10.0 + 0.1       # one period after the last answer
        _wait_sim(sim, lambda t: t >= last - 1e-9)
        assert _held(sim) == pytest.approx(last)
        # a ground station's SYSTEM_TIME (its wall clock in time_unix_usec) is not a marker
        c.mav.system_time_send(int(time.time() * 1e6), 0xFFFFFFF0)
        assert _held(sim) == pytest.approx(last)
        c.close()
    finally:
        sim.close()


def test_silent_participant_is_dropped_with_a_statustext_and_the_clock_runs_on():
    sim = _gated({2: 0.1}, timeout_s=0.3, join_timeout_s=0.5)
    try:
        c = _link(sim, 1)
        time.sleep(0.2)
        assert sim.sim_time == 0.0          # still within the join timeout
        c.mav.system_time_send(0, 0)        # joins, then falls silent
        m = c.recv_match(type="STATUSTEXT", blocking=True, timeout=10,
                         condition="'silent' in STATUSTEXT.text")
        assert m is not None and "Lockstep: companion silent, dropped" in m.text
        _wait_sim(sim, lambda t: t > 5.0)   # no participant left: as fast as it goes
        assert sim.gate.dropped == [2]
        c.close()
    finally:
        sim.close()


def test_join_by_marker_then_leave():
    sim = _gated({}, timeout_s=30.0)
    try:
        c = _link(sim, 0)
        _wait_sim(sim, lambda t: t > 1.0)   # nobody registered: the clock runs
        c.mav.system_time_send(0, 0)
        m = c.recv_match(type="STATUSTEXT", blocking=True, timeout=5, condition="'joined' in STATUSTEXT.text")
        assert m is not None
        # now it waits for us at the next boundary
        _wait_sim(sim, lambda t: abs(t / 0.1 - round(t / 0.1)) < 1e-6)
        t_held = _held(sim, 0.5)
        c.mav.system_time_send(0, LEAVE_MS)
        _wait_sim(sim, lambda t: t > t_held + 1.0)
        assert not sim.gate.members
        c.close()
    finally:
        sim.close()


def test_commands_and_missions_are_served_while_the_clock_waits():
    """Arming (confirmed by HEARTBEAT at once) and a mission upload complete at
    sim t=0 while participant 2 has not answered: nothing else gates."""
    sim = _gated({2: 0.1}, first=VehicleConfig())      # vehicle 1 on the ground, disarmed
    try:
        c = _link(sim, 0)
        assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        c.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=5,
                          condition="HEARTBEAT.base_mode & 128")
        assert hb is not None, "arming not confirmed by HEARTBEAT while the clock waits"
        c.mav.mission_count_send(1, 1, 2, mavlink.MAV_MISSION_TYPE_MISSION)
        for _ in range(2):
            req = c.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST"], blocking=True, timeout=5)
            assert req is not None
            c.mav.mission_item_int_send(1, 1, req.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                        mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan,
                                        int(47.40e7) + req.seq * 10000, int(8.545e7), 300.0)
        ack = c.recv_match(type="MISSION_ACK", blocking=True, timeout=5)
        assert ack.type == mavlink.MAV_MISSION_ACCEPTED
        assert sim.sim_time == 0.0
        c.close()
    finally:
        sim.close()


def test_gate_rejects_bad_periods_and_sysids():
    with pytest.raises(ValueError, match="whole number"):
        Simulator([VehicleConfig()], speedup=math.inf, base_port=0, gate=LockstepGate({1: 0.05}))
    with pytest.raises(ValueError, match="no such vehicle"):
        Simulator([VehicleConfig()], speedup=math.inf, base_port=0, gate=LockstepGate([3]))


@pytest.mark.parametrize("argv, needle", [
    (["--lockstep", "0"], "sysid 1..255"),
    (["--lockstep", "2,x"], "SYSID[:PERIOD_S]"),
    (["--lockstep", "3", "--vehicles", "2"], "no such vehicle"),
    (["--lockstep", "2:0.05", "--vehicles", "2"], "whole number"),
    (["--lockstep", "--speedup", "5"], "exclude each other"),
])
def test_cli_rejects_bad_lockstep_arguments(argv, needle, capsys):
    """In-process through ``sitl_sim.cli.main`` (every check comes before a socket is bound;
    tests/sitl/test_cli.py runs the real process for the console path)."""
    from sitl_sim.cli import main
    try:
        code = main(["--base-port", "30000", *argv])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert needle in err and err.count("\n") == 1, err


def test_boundary_reaches_the_participants_own_link_after_every_other_vehicles():
    """The follower's one wake-up per boundary relies on this: when its own vehicle's telemetry
    of an instant arrives, the other vehicles' telemetry of that instant is already waiting.
    The participant gates on vehicle 1, whose physics and telemetry come first in a step."""
    sim = _gated({1: 0.1})
    try:
        own, other = _link(sim, 0), _link(sim, 1)
        for c in (own, other):
            assert c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5) is not None
        answered = 0
        for _ in range(10):
            own.mav.system_time_send(0, answered)
            boundary = answered + 100
            while True:      # the stream may also send one between boundaries
                m = own.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
                assert m is not None
                if m.time_boot_ms >= boundary - 1:
                    break
            answered = m.time_boot_ms
            # no waiting: the other vehicle's message of the same instant is in the buffer
            seen = []
            while True:
                o = other.recv_match(type="GLOBAL_POSITION_INT", blocking=False)
                if o is None:
                    break
                seen.append(o.time_boot_ms)
            assert seen and abs(seen[-1] - answered) <= 1, (answered, seen)
        own.close()
        other.close()
    finally:
        sim.close()
