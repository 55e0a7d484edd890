"""``PX4.before_takeoff``: the altitude-controller reset before a PX4 takeoff.

PX4 1.16's fixed-wing TECS starts its altitude reference at 0 m AMSL at boot and only re-initialises
it after more than 1 s without running, which an attitude-only OFFBOARD gives
(docs/real-autopilots/guidance.md). The sequence is checked against a fake vehicle that switches
modes the way the real one did (a unit test: no link); the whole sequence against our SITL's px4
flavour, which models the reference and takes such an OFFBOARD (real UDP, a free-running
simulator at 20x).
"""
from __future__ import annotations

import pytest

from mission_planner.autopilots.px4 import PX4, TECS_RESET_GAP_S
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig


class _FakeMav:
    def __init__(self, log: list) -> None:
        self.log = log

    def set_attitude_target_send(self, t_ms, sysid, compid, mask, q, r, p, y, thrust) -> None:
        self.log.append(("attitude", mask, tuple(q), thrust))


class _FakePX4:
    """Mode switches as measured: OFFBOARD 0.3 s after the request once setpoints stream, hold at once."""

    def __init__(self, armed: bool = False) -> None:
        self.autopilot = PX4()
        self.log: list = []
        self.conn = type("C", (), {})()
        self.conn.mav = _FakeMav(self.log)
        self.sysid, self.compid, self.on_message = 1, 1, None
        self.tm = type("T", (), {"armed": armed, "time_boot_ms": 0})()
        self.t, self.mode, self._pending = 0.0, "loiter", None
        self.modes: list[tuple[float, str]] = []

    def clock(self) -> float:
        return self.t

    def request_mode(self, name: str) -> None:
        self.log.append(("mode", name, self.t))
        streaming = any(e[0] == "attitude" for e in self.log)
        if name == "offboard" and streaming:
            self._pending = (self.t + 0.3, "offboard")
        elif name == "loiter":
            self._pending = (self.t, "loiter")

    def in_mode(self, name: str) -> bool:
        return self.mode == name

    def wait(self, predicate, timeout_sim_s, what, error=Exception, poke=None, poke_every_sim_s=1.0) -> None:
        start, next_poke = self.t, self.t
        while not predicate():
            if self.t - start > timeout_sim_s:
                raise error(f"timed out waiting for {what}")
            if poke is not None and self.t >= next_poke - 1e-9:
                poke()
                next_poke = self.t + poke_every_sim_s
            self.t = round(self.t + 0.05, 6)
            if self._pending is not None and self.t >= self._pending[0]:
                self.mode, self._pending = self._pending[1], None
                self.modes.append((self.t, self.mode))


def test_before_takeoff_holds_an_attitude_offboard_past_the_tecs_gap_then_hold():
    v = _FakePX4()
    assert PX4().before_takeoff(v) is True
    assert v.mode == "loiter"
    t_off = next(t for t, m in v.modes if m == "offboard")
    t_back = next(t for t, m in v.modes if m == "loiter" and t > t_off)
    assert t_back - t_off >= TECS_RESET_GAP_S > 1.0          # more than TECS's 1 s without running
    att = [e for e in v.log if e[0] == "attitude"]
    assert att and all(e[1] == 0b111 and e[2] == (1.0, 0.0, 0.0, 0.0) and e[3] == 0.0 for e in att)
    # streamed before the OFFBOARD request and still while hold was asked for
    first_req = next(i for i, e in enumerate(v.log) if e[:2] == ("mode", "offboard"))
    hold_req = next(i for i, e in enumerate(v.log) if e[:2] == ("mode", "loiter"))
    assert any(e[0] == "attitude" for e in v.log[:first_req])
    assert v.log[hold_req - 1][0] == "attitude"
    assert v.on_message is None                                  # its COMMAND_ACK hook removed


def test_before_takeoff_does_nothing_when_armed():
    v = _FakePX4(armed=True)
    assert PX4().before_takeoff(v) is False
    assert v.log == []


@pytest.mark.sitl
def test_before_takeoff_reinitialises_the_sitl_px4_altitude_reference():
    cfg = VehicleConfig(flavour="px4", home=(-35.363261, 149.165230, 584.0), gps_ready_s=0.0, mission_ready_s=0.0,
                        tecs_model=True)
    with Simulator([cfg], speedup=20.0, base_port=0) as sim:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        v = Vehicle(conn, 1, speedup=20.0)
        v.handle(wait_heartbeat(conn, 1, timeout=10))
        v.wait_valid_position(30.0)
        ap = sim.vehicles[0].ap
        assert ap.tecs_reference_m < -500.0               # from 0 m AMSL at boot, 3 m/s since
        t0 = v.clock()
        assert PX4().before_takeoff(v) is True            # OFFBOARD (attitude) > 1 s, then hold
        assert v.clock() - t0 < 6.0
        assert sim.vehicles[0].mode == "LOITER" and not v.tm.armed
        # the controller re-initialises on its next run in hold: a physics step after the mode's
        # HEARTBEAT, which the wait may see first
        t1 = v.clock()
        v.wait(lambda: v.clock() >= t1 + 0.2, 5.0, "two physics steps in hold")
        assert abs(ap.tecs_reference_m) < 1.0             # re-initialised at the field
        conn.close()


#: a field well above sea level: without the reset the reference is ~-580 m (above home) for minutes
FIELD = (-35.363261, 149.165230, 584.0, 0.0)


@pytest.mark.sitl
def test_demo_observer_answers_the_lockstep_clock_during_the_reset():
    """The demo's leader launch in lock-step: the observer gates the leader's clock (every 1 sim-s)
    and answers it only in its own pump. ``Leader.start``'s reset waits for sim time on the
    leader's link; with ``_Observer.answer`` as the vehicle's ``idle`` hook the clock runs and the
    reset succeeds (without it the clock stood, the wait's wall guard gave up after ~2 s wall and
    the reset failed silently)."""
    from mission_planner.demo import _Observer
    from mission_planner.frames import GeoPoint, LocalFrame
    from sitl_sim.simulator import LockstepGate

    cfg = VehicleConfig(flavour="px4", home=FIELD, gps_ready_s=0.0, mission_ready_s=0.0)
    gate = LockstepGate({1: 1.0}, timeout_s=60.0, join_timeout_s=60.0)
    with Simulator([cfg], speedup=float("inf"), base_port=0, gate=gate) as sim:
        frame = LocalFrame(GeoPoint(*FIELD[:3]))
        obs = _Observer([f"udpout://127.0.0.1:{sim.ports[0]}"], None, 20.0, frame, lockstep=True)
        try:
            ap = sim.vehicles[0].ap
            assert ap.tecs_reference_m < -500.0
            t0 = sim.sim_time
            obs.lead.idle = obs.answer
            assert PX4().before_takeoff(obs.lead) is True
            assert sim.sim_time - t0 >= 1.0 + TECS_RESET_GAP_S     # the clock ran through the reset
            assert abs(ap.tecs_reference_m) < 1.0                   # re-initialised at the field
            assert sim.vehicles[0].mode == "LOITER" and not ap.armed
            assert gate.dropped == []
        finally:
            obs.close()


@pytest.mark.sitl
def test_follower_launch_in_lockstep_resets_px4_altitude_controller():
    """`follow --lockstep --launch` on a px4 vehicle: the launch's reset answers the follower's own
    gate (``_LockstepSchedule.answer_only`` as ``Vehicle.idle``), so the clock runs through it and
    the vehicle arms with its reference at the field; without it the clock stood at 0 until the
    wait's wall guard gave up, and the vehicle armed with the reference 584 m below."""
    import re
    import subprocess
    import sys
    import time

    from sitl_sim.simulator import LockstepGate

    configs = [VehicleConfig(flavour="px4", home=FIELD, airborne=(300.0, 0.0)),
               VehicleConfig(flavour="px4", home=FIELD, spawn_offset=(0.0, 150.0))]
    gate = LockstepGate({2: 0.1}, timeout_s=60.0, join_timeout_s=60.0)
    armed_refs = []
    with Simulator(configs, speedup=float("inf"), base_port=0, gate=gate) as sim:
        ap = sim.vehicles[1].ap
        p = subprocess.Popen(
            [sys.executable, "-m", "mission_planner.commands.follow_cmd",
             "--leader", f"udpout://127.0.0.1:{sim.ports[0]}", "--follower", f"udpout://127.0.0.1:{sim.ports[1]}",
             "--profile", "px4", "--lockstep", "--launch", "--takeoff-alt", "100", "--duration", "2"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        wall0 = time.monotonic()
        # while the follower gates the clock (it leaves at its exit, the clock then runs free)
        while p.poll() is None and time.monotonic() - wall0 < 120.0:
            if ap.armed:
                armed_refs.append(ap.tecs_reference_m - ap.state.alt)
            time.sleep(0.02)
        out = p.communicate(timeout=30)[0]
        dropped = list(gate.dropped)
    assert p.returncode == 0, out[-3000:]
    m = re.search(r"event t=([0-9.]+) launched", out)
    assert m, out
    assert float(m.group(1)) >= 1.0 + TECS_RESET_GAP_S, out      # the clock ran through the reset
    assert armed_refs and min(armed_refs) > -50.0, armed_refs[:5]  # armed with the reference at the field
    assert dropped == []
