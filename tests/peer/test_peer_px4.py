"""The follower on the REAL PX4 (1.16, SIH airplane): one boot, one flight, follow then a leader-link cut.

The follower is the real ``mission-planner follow --launch`` process flying a real PX4 SITL; its
leader is our SITL (one aircraft at the SIH airplane's speeds, paced at the same speed-up): what is
tested is the process and the real autopilot, not the leader. One PX4 boot serves both checks
that used to need two PX4s and 40-90 s of wall time each (``test_peer_follow.py``,
``test_peer_linkloss.py``, still there, opt-in):

* **follow**: it launches (the altitude-controller reset, its climb parameters, NAV_TAKEOFF, arm),
  and once it starts to join the leader is placed (it is scenery) 80 m ahead and 80 m left of it at
  its takeoff altitude, heading its way, and sent straight on. Over the second half of
  ``FOLLOW_S`` sim-s the follower is in OFFBOARD >= 80 % of the time and its median distance to the
  slot is <= ``SLOT_MEDIAN_M``: it holds a slot it starts in (closing a gap is slow on this airframe,
  2-3 m/s at best: docs/real-autopilots/guidance.md);
* **link loss**: the leader link is cut (``tests/udp_relay.py``) for ``CUT_S`` sim-s on the
  follower's own clock: it reports the loss and holds within the leader timeout (+ margin), stays
  armed above ``SAFE_REL_ALT_M``, and rejoins (OFFBOARD, telemetry back) within ``REJOIN_WITHIN_S``.

The real PX4 once "stood still" here in about half the runs: a trim change of the follower's
speed loop landed in PX4's parameter autosave, which stops a lock-step PX4's clock for good; the
follower now waits each save out (``mission_planner.autopilots.px4.ParamChanges``,
docs/real-autopilots/guidance.md). ``PEER_PX4_SPEEDUP`` sets the speed-up (``SPEEDUP``). Run directly
(``python tests/peer/test_peer_px4.py``) to print the figures.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import peers  # noqa: E402
from test_peer_linkloss import SCENARIO, _Flight, _observer  # noqa: E402
from udp_relay import UdpRelay  # noqa: E402

from mission_planner.apf import heading_and_pitch, ideal_positions  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from sitl_sim import AircraftParams, Simulator, VehicleConfig  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0)
SPEEDUP = float(os.environ.get("PEER_PX4_SPEEDUP", 8.0))
OFFSET = (80.0, -80.0, 0.0)        # right, forward (behind), up: the scenario's slot
TAKEOFF_ALT = 80.0
FOLLOW_S = 40.0
SLOT_MEDIAN_M = 100.0      # as the two-PX4 formation test (test_peer_follow.py)
CUT_S = 8.0
LEADER_TIMEOUT_S = 3.0
#: sim-s past the timeout the hold may come (on the follower's clock, from the last leader
#: position it got): it decides at its first tick past the timeout, and on a loaded machine its
#: ticks are wall-bound -- up to ~0.5 wall-s apart beside a CPU hog, i.e. 4 sim-s at 8x (measured:
#: 3.0-3.7 sim-s at load 6-14, 6.0 beside a CPU hog)
LOITER_MARGIN_S = max(1.5, 0.5 * SPEEDUP)
REJOIN_WITHIN_S = 4.0
SAFE_REL_ALT_M = 50.0
#: the leader at the SIH airplane's formation speeds (cruise 12 m/s: below its ~13.5 m/s top speed)
LEADER = AircraftParams(cruise_mps=11.5, min_speed_mps=9.5, max_speed_mps=14.0, max_bank_deg=30.0,
                        max_climb_mps=4.0, max_sink_mps=4.0)


def _scenario(folder: Path) -> Path:
    """The link-loss scenario at the SIH airplane's speeds; its climb is the airframe's default
    FW_T_CLMB_MAX (5 m/s), which the follower sets as its climb parameters."""
    text = SCENARIO.format(lat=HOME[0], lon=HOME[1], alt=HOME[2])
    for a, b in (("cruise_mps = 20", "cruise_mps = 12"), ("min_speed_mps = 14", "min_speed_mps = 10"),
                 ("max_speed_mps = 28", "max_speed_mps = 14"), ("max_climb_mps = 4", "max_climb_mps = 5")):
        text = text.replace(a, b)
    p = folder / "px4.toml"
    p.write_text(text)
    return p


def _place_leader(sim: Simulator, frame: LocalFrame, fp: np.ndarray, fv: np.ndarray) -> None:
    """Our SITL's leader put where the follower at ``fp`` (ENU m) flying ``fv`` (ENU m/s) is in its
    slot, at the takeoff altitude, and sent straight on along that course."""
    course = float(np.arctan2(fv[0], fv[1])) if np.hypot(fv[0], fv[1]) > 1.0 else 0.0   # from north
    fwd = np.array([np.sin(course), np.cos(course)])
    right = np.array([np.cos(course), -np.sin(course)])
    lead_en = fp[:2] - right * OFFSET[0] - fwd * OFFSET[1]
    far_en = lead_en + fwd * 8000.0
    with sim._lock:
        ap = sim.vehicles[0].ap
        ap.state = replace(ap.state, n=float(lead_en[1]), e=float(lead_en[0]), d=-TAKEOFF_ALT, heading=course,
                           bank=0.0, climb=0.0, airspeed=LEADER.cruise_mps)
        ap.reposition(float(far_en[1]), float(far_en[0]), TAKEOFF_ALT, None, None, True)


def fly(workdir: Path, start) -> dict:
    """Launch the follower on a real PX4, follow, cut the leader link once; the figures."""
    wall0 = time.monotonic()
    sc_path = _scenario(workdir)
    frame = LocalFrame(GeoPoint(*HOME))
    sim = Simulator([VehicleConfig(flavour="ardupilot", home=(*HOME, 0.0), aircraft=LEADER, airborne=(150.0, 0.0),
                                   spawn_offset=(800.0, 800.0), gps_ready_s=0.0, mission_ready_s=0.0)],
                    speedup=SPEEDUP, base_port=0)
    sim.start()
    relay = UdpRelay(("127.0.0.1", sim.ports[0])).start()
    try:
        return _fly(workdir, start, sc_path, frame, sim, relay, wall0)
    finally:
        relay.close()
        sim.close()


def _fly(workdir: Path, start, sc_path: Path, frame: LocalFrame, sim: Simulator, relay: UdpRelay,
         wall0: float) -> dict:
    foll_sitl = start(speedup=SPEEDUP, home=HOME)
    foll_sys = foll_sitl.sysid
    # the follower process starts while PX4 boots: on a loaded machine its start-up (imports, the
    # links) took 30-40 wall-s, which PX4 spends flying its clock on at the speed-up
    argv = [sys.executable, "-m", "mission_planner.commands.follow_cmd", "--leader", relay.url,
            "--follower", f"udpin://0.0.0.0:{14540 + foll_sitl.instance}", "--leader-sysid", "1",
            "--follower-sysid", str(foll_sys), "--scenario", str(sc_path), "--speedup", f"{SPEEDUP:g}",
            "--launch", "--takeoff-alt", f"{TAKEOFF_ALT:g}", "--join-alt", "60",
            "--leader-timeout", f"{LEADER_TIMEOUT_S:g}", "--connect-timeout", "60",
            "--log", str(workdir / "follower.csv")]
    err = open(workdir / "follower.err", "w")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
    reader = peers.LineReader(proc)
    reader.start()
    marks: dict[str, float] = {"started": time.monotonic() - wall0}
    try:
        peers.quiet_px4_gcs_link(foll_sitl)          # real-aircraft rates on the observer's link
        foll = _observer(f"udpin://0.0.0.0:{foll_sitl.extra['gcs_port']}", foll_sys, proc, workdir / "follower.err")
        fl = _Flight(foll, proc, reader, frame)
        fl.until(lambda: reader.has("connected"), 300.0, "the follower process connected")
        marks["connected"] = time.monotonic() - wall0
        fl.until(lambda: reader.count("joining") > 0 and foll.tm.lla is not None, 150.0, "launch and join")
        marks["joining"] = time.monotonic() - wall0
        launched_t = reader.last_t("launched")
        airborne_t = reader.last_t("joining")
        _place_leader(sim, frame, frame.to_enu(foll.tm.lla), foll.velocity_enu())
        # follow: the slot from our leader's own state (the same frame: both homes are HOME)
        t0 = fl.clock()
        samples = []
        while fl.clock() - t0 < FOLLOW_S:
            fl.until(lambda: fl.clock() - (samples[-1][0] if samples else t0) >= 0.2, 5.0, "a position")
            with sim._lock:
                s = sim.vehicles[0].ap.state
                lv_ned = sim.vehicles[0].ap.velocity_ned()
            lp = np.array([s.e, s.n, -s.d])
            lv = np.array([lv_ned[1], lv_ned[0], -lv_ned[2]])
            az, pitch = heading_and_pitch(lv)
            ideal = ideal_positions(lp, float(az[0]), float(pitch[0]), np.array([OFFSET]))[0]
            fp = frame.to_enu(foll.tm.lla)
            samples.append((fl.clock(), float(np.linalg.norm(fp - ideal)), foll.in_mode("offboard")))
        arr = np.array(samples, dtype=float)
        second = arr[arr[:, 0] >= t0 + FOLLOW_S / 2]
        marks["followed"] = time.monotonic() - wall0
        # one cut of the leader link, decided on the follower's own clock
        lost0, hold0, back0 = (reader.count(s) for s in ("leader telemetry lost", "holding", "leader telemetry back"))
        fl.drain()
        relay.cut()
        t_cut = fl.clock()
        fl.until(lambda: reader.count("leader telemetry lost") > lost0 and (
            reader.count("holding") > hold0 or foll.in_mode("loiter")), LEADER_TIMEOUT_S + 10.0, "hold")
        lost_line = [ln for ln in reader.lines if "leader telemetry lost" in ln][-1]
        loiter_after = reader.last_t("leader telemetry lost") - float(lost_line.rsplit("t=", 1)[1].rstrip(")"))
        fl.until(lambda: fl.clock() - t_cut >= CUT_S, CUT_S + 5.0, f"{CUT_S:g} sim-s of the cut")
        fl.drain()
        t_back = fl.clock()
        relay.restore()
        fl.until(lambda: foll.in_mode("offboard") and reader.count("leader telemetry back") > back0,
                 REJOIN_WITHIN_S + 10.0, "rejoin (OFFBOARD, leader telemetry back)")
        w = fl.window(reader.last_t("leader telemetry lost"), t_back)
        return {
            "speedup": SPEEDUP,
            "airborne_after_launch_s": round(airborne_t - launched_t, 1),
            "slot_error_median_m": round(float(np.median(second[:, 1])), 1),
            "slot_error_rms_m": round(float(np.sqrt(np.mean(second[:, 1] ** 2))), 1),
            "slot_error_start_m": round(float(arr[0, 1]), 1),
            "offboard_pct": round(float(100.0 * second[:, 2].mean()), 1),
            "follow_samples": len(second),
            "loiter_after_s": round(loiter_after, 2),
            "rejoin_after_s": round(reader.last_t("leader telemetry back") - t_back, 2),
            "cut_samples": len(w),
            "cut_min_rel_alt_m": round(float(w[:, 3].min()), 1) if len(w) else None,
            "cut_armed_pct": round(float(100.0 * w[:, 4].mean()), 1) if len(w) else None,
            "follower_alive": proc.poll() is None,
            # PX4's parameter autosave failing its read-back: what stopped its clock
            "px4_param_save_errors": [ln for ln in foll_sitl.log_tail(400).splitlines()
                                      if "parameter export" in ln or "verify:" in ln],
            "wall_s": round(time.monotonic() - wall0, 1),
            "wall_marks_s": {k: round(v, 1) for k, v in marks.items()},
            "events": [ln for ln in reader.lines if ln.startswith("event")][-14:],
        }
    except AssertionError as e:
        raise AssertionError(f"{e}\nwall marks {marks}, at {time.monotonic() - wall0:.1f} s\n--- follower stderr:\n"
                             + (workdir / "follower.err").read_text()[-2000:]
                             + f"\n--- PX4 console:\n{foll_sitl.log_tail(15)}") from None
    finally:
        peers.stop_process(proc)
        err.close()


def check(r: dict) -> None:
    print({k: v for k, v in r.items() if k != "events"})
    why = "\n".join([str(r)] + r["events"])
    assert r["follower_alive"], why
    assert not r["px4_param_save_errors"], why
    assert r["offboard_pct"] >= 80.0, why
    assert r["slot_error_median_m"] <= SLOT_MEDIAN_M, why
    assert r["loiter_after_s"] <= LEADER_TIMEOUT_S + LOITER_MARGIN_S, why
    assert r["cut_samples"] >= 2 and r["cut_armed_pct"] == 100.0, why
    assert r["cut_min_rel_alt_m"] >= SAFE_REL_ALT_M, why
    assert r["rejoin_after_s"] <= REJOIN_WITHIN_S, why


@pytest.mark.slow
def test_follower_on_real_px4_follows_then_holds_and_rejoins_on_leader_link_loss(px4_sitl, tmp_path):
    check(fly(tmp_path, px4_sitl))


if __name__ == "__main__":
    started = []

    def _start(**kw):
        p = peers.start_px4(**kw)
        started.append(p)
        return p
    try:
        res = fly(Path(tempfile.mkdtemp()), _start)
        for k, v in res.items():
            print(f"{k}: {v}")
        check(res)
    finally:
        for p in started:
            p.stop()
