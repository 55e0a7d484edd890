"""PX4's parameter autosave: a change in the middle of a save stops a lock-step PX4's clock.

The real PX4 SITL writes its parameter file after a change and reads it back; a change landing in
between fails the check, and the retry sleeps on a thread the lock-step clock waits for, so the
vehicle stops for good: no telemetry, no physics, only PARAM_SET still answered
(docs/real-autopilots/guidance.md, "PX4 in lock-step: a parameter change in its autosave"). The
px4 flavour models it (``sitl_sim.flavours.AutosaveModel``); the follower's PX4 guidance sends a
changed value only when no save can be under way (``ParamChanges``). Everything here is
lock-step (the test moves the clock) over real UDP.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

import mission_planner.autopilots.px4 as px4  # noqa: E402
from mission_planner.autopilots.px4 import (PX4, TRIM_PARAM, ParamChanges, PX4Guidance,
                                           set_params_paced)
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.vehicle import Vehicle
from sitl_sim import Simulator, VehicleConfig
from sitl_sim.flavours import PX4 as PX4_FLAVOUR, AutosaveModel

sys.path.insert(0, str(Path(__file__).resolve().parent / "sitl"))
from sitl_helpers import Link  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0, 0.0)


def test_param_changes_keep_every_change_clear_of_the_predicted_saves():
    """PX4's schedule: the first change after a save schedules the next one 0.3 s later or 2 s
    after the last, whichever is later; changes before it ride along. A change may go out
    when no echo is outstanding and it is taken (within the largest lag seen) clear of the
    pending save's window."""
    pc = ParamChanges(guard_s=0.25, save_s=0.05)
    assert pc.may_change(0.0)
    pc.sent(10.0, {TRIM_PARAM: 12.3})                  # schedules a save at 10.3 .. (echo) + 0.3
    assert not pc.may_change(10.0) and pc.waiting() == {TRIM_PARAM: float(np.float32(12.3))}
    pc.observe(10.1, {})                                # no answer yet (the sender drops the cache entry)
    assert pc.waiting() and not pc.may_change(10.1)
    pc.observe(10.2, {TRIM_PARAM: float(np.float32(12.3))})    # the echo (float32 on the wire)
    assert not pc.waiting() and not pc.refused and not pc.may_change(10.2)  # PX4's clock after it not seen yet
    pc.observe(10.3, {TRIM_PARAM: 12.3})                # taken by 10.3: the save at 10.3 .. 10.6
    # no room to ride along (the save is due 0.3 s after the change); free after it and a guard
    assert not pc.may_change(10.3) and not pc.may_change(10.8)
    pc.observe(10.91, {TRIM_PARAM: 12.3})
    assert pc.may_change(10.91)
    pc.sent(11.0, {TRIM_PARAM: 13.0})                  # within 2 s of the last: the save at 12.3 ..
    pc.observe(11.1, {TRIM_PARAM: float(np.float32(13.0))})
    pc.observe(11.2, {TRIM_PARAM: 13.0})
    # changes ride along until lag (0.3 s seen: 10.0 -> 10.3) + guard before the save's earliest
    assert pc.may_change(11.2) and pc.may_change(12.3 - 0.25 - 0.3 - 1e-6)
    assert not pc.may_change(12.3 - 0.25 - 0.3 + 1e-6)
    pc.sent(11.5, {TRIM_PARAM: 13.5})                  # rides along: the pending save is unchanged
    pc.observe(11.6, {TRIM_PARAM: float(np.float32(13.5))})
    pc.observe(11.7, {TRIM_PARAM: 13.5})
    assert pc.may_change(11.7) and not pc.may_change(12.0)
    for t in (12.3, 12.6, 12.9):                         # inside the save and its guard: no
        pc.observe(t, {TRIM_PARAM: 13.5})
        assert not pc.may_change(t)
    pc.observe(13.0, {TRIM_PARAM: 13.5})                # past the latest (11.2 + 0.3 or 12.3) + save + guard
    assert pc.may_change(13.0)


def _sim(save_s: float | None = None, dt: float = 0.02) -> Simulator:
    sim = Simulator([VehicleConfig(flavour="px4", home=HOME, airborne=(300.0, 0.0))],
                    speedup=math.inf, base_port=0, lockstep=True, dt=dt)
    if save_s is not None:
        sim.vehicles[0].params.autosave = AutosaveModel(save_s=save_s)
    return sim


def _positions_in(link: Link, sim_s: float) -> int:
    return sum(m.get_type() == "GLOBAL_POSITION_INT" for m in link.run_for(sim_s))


@pytest.mark.sitl
def test_px4_flavour_stops_its_clock_when_a_change_lands_in_a_save():
    assert PX4_FLAVOUR.autosave == AutosaveModel()          # the px4 flavour saves; ardupilot does not
    sim = _sim()
    try:
        link = Link(sim)
        v = sim.vehicles[0]
        a = v.params.autosave
        c = v.ap.params.cruise_mps
        link.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        link.run_for(1.0)
        t0 = sim.sim_time
        assert link.set_param(TRIM_PARAM, c + 1.0) == pytest.approx(c + 1.0)
        # a second change before the save's instant (delay_s after the first) is harmless
        link.run_for(a.delay_s / 2)
        assert link.set_param(TRIM_PARAM, c + 1.5) == pytest.approx(c + 1.5)
        assert not v.params.stalled
        # the same value again is no change, even at the save's instant
        link.run_for(t0 + a.delay_s - sim.sim_time + sim.dt / 2)
        assert link.set_param(TRIM_PARAM, c + 1.5) == pytest.approx(c + 1.5) and not v.params.stalled
        # a changed value there stops the clock: no telemetry, no commands; PARAM_SET still answered
        assert link.set_param(TRIM_PARAM, c + 2.0) == pytest.approx(c + 2.0)
        assert v.params.stalled
        stopped = v.t
        assert _positions_in(link, 1.0) == 0 and v.t == stopped
        link.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
        assert not any(m.get_type() == "COMMAND_ACK" for m in link.run_for(1.0))
        assert link.set_param(TRIM_PARAM, c - 1.0) == pytest.approx(c - 1.0)
        link.close()
    finally:
        sim.close()


@pytest.mark.sitl
def test_px4_flavour_saves_at_most_every_two_seconds():
    sim = _sim()
    try:
        link = Link(sim)
        v = sim.vehicles[0]
        a = v.params.autosave
        c = v.ap.params.cruise_mps
        t0 = sim.sim_time
        for k in range(7):         # a change every sim second, none in a save
            link.set_param(TRIM_PARAM, c + 0.5 * (k + 1))
            link.run_for(t0 + k + 1.0 - sim.sim_time)
        assert not v.params.stalled
        # the first save delay_s after the first change, the next ones min_interval_s apart
        assert v.params.saves == [pytest.approx(t0 + a.delay_s + 2.0 * k, abs=0.03) for k in range(3)]
        link.close()
    finally:
        sim.close()


@pytest.mark.sitl
def test_set_params_paced_waits_out_the_save_of_the_last_change():
    sim = _sim(save_s=1.0)         # a slow save: an unpaced second change would land in it
    try:
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        own = Vehicle(conn, 1, speedup=1e6)
        px4._CHANGES[own] = ParamChanges(save_s=1.0)     # this flavour's slow save
        own.clock = lambda: sim.sim_time
        own.idle = lambda: sim.step(0.25)         # the waits move the lock-step clock
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        sim.step(0.5)
        set_params_paced(own, {"FW_T_CLMB_MAX": 5.0, "FW_T_CLMB_R_SP": 5.0})
        t1 = sim.sim_time
        c = sim.vehicles[0].ap.params.cruise_mps
        set_params_paced(own, {TRIM_PARAM: c + 1.0})
        t2 = sim.sim_time
        assert own.tm.params[TRIM_PARAM] == pytest.approx(c + 1.0)
        assert not sim.vehicles[0].params.stalled
        # the second one waited for the first one's save (0.3 s after it, 1 s long) and a margin
        assert t2 - t1 >= 0.3 + 1.0                 # the save's delay and duration at least
        saves = sim.vehicles[0].params.saves
        assert len(saves) == 1 and saves[0] <= t1 + 0.3 and saves[0] + 1.0 < t2
        conn.close()
    finally:
        sim.close()


def _fly_guidance(duration_s: float = 20.0) -> tuple[bool, int]:
    """PX4Guidance holding a slot that speeds up and slows down (the trim changes all the time),
    on a px4 flavour whose saves take 1 sim-s; (stalled, trim changes sent)."""
    sim = _sim(save_s=1.0, dt=0.1)
    try:
        frame = LocalFrame(GeoPoint(*HOME[:3]))
        conn = connect_pymavlink(f"udpout://127.0.0.1:{sim.ports[0]}")
        own = Vehicle(conn, 1, speedup=1e6)
        px4._CHANGES[own] = ParamChanges(save_s=1.0)     # this flavour's slow save
        g = PX4Guidance(PX4(), own, frame, 5.0, lambda: True)
        ac = sim.vehicles[0].ap.params
        g.speed_limits, g.cruise = (ac.min_speed_mps, ac.max_speed_mps), ac.cruise_mps
        sent = []
        real_set = own.set_param
        own.set_param = lambda name, value, **kw: (sent.append(value), real_set(name, value, **kw))[1]
        u = np.array([0.0, 1.0, 0.0])
        n, e_, d_ = sim.vehicles[0].position_ned
        slot = np.array([e_, n, -d_])
        t = 0.0
        while t < duration_s and not sim.vehicles[0].params.stalled:
            sim.step(0.2)
            t = sim.sim_time
            own.pump()
            v_slot = ac.cruise_mps + 3.0 * math.sin(t / 3.0)
            slot = slot + u * v_slot * 0.2
            n, e_, d_ = sim.vehicles[0].position_ned
            p = np.array([e_, n, -d_])
            g.set_slot(slot, u * v_slot)
            g.send(t, p, u * v_slot + 0.08 * (slot - p))
        return sim.vehicles[0].params.stalled, len(set(round(s, 3) for s in sent))
    finally:
        sim.close()


@pytest.mark.sitl
def test_px4_guidance_never_changes_the_trim_during_a_save():
    stalled, changes = _fly_guidance()
    print(f"trim values sent in 20 sim-s: {changes}; stalled: {stalled}")
    assert not stalled
    assert changes >= 4                   # the speed loop still moves the trim, every few seconds


@pytest.mark.sitl
def test_the_px4_flavour_stalls_the_guidance_without_the_pacing(monkeypatch):
    # the guidance as it was (a changed trim every 0.2 sim-s): the flavour stops, as the real PX4 did
    monkeypatch.setattr(ParamChanges, "may_change", lambda self, now: True)
    stalled, changes = _fly_guidance()
    print(f"unpaced: stalled {stalled} after {changes} trim values")
    assert stalled and changes <= 6


def test_a_refused_change_is_an_answer_too():
    """PX4 answers a PARAM_SET it refuses with the value it keeps: the pacing must not wait for
    the sent value for ever (a follower whose trim went over the aircraft's limit stopped changing
    its speed and fell behind at 12 m/s: generated layouts with faster airframes)."""
    pc = ParamChanges()
    pc.sent(5.0, {TRIM_PARAM: 30.0})
    pc.observe(5.1, {TRIM_PARAM: 25.0})
    assert not pc.waiting() and pc.refused == {TRIM_PARAM: 30.0}
    pc.observe(5.2, {TRIM_PARAM: 25.0})
    t = 5.2
    while not pc.may_change(t) and t < 10.0:
        t += 0.1
        pc.observe(t, {TRIM_PARAM: 25.0})
    assert t < 6.0, t                                  # free again once the save is past
