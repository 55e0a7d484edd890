"""The follower's leader link drops, on the REAL ArduPlane (and PX4): loiter within the timeout, rejoin.

The follower is a real ArduPlane SITL (instance 40-49, system id 2) flown by the real
``mission-planner follow --launch`` process. Its leader is our SITL (an airborne aircraft
loitering nearby, paced at the same speed-up): what is tested is what the follower process and
the real autopilot do when the leader's telemetry stops, not the leader. The follower's leader
link runs through ``tests/udp_relay.py``; the test cuts it three times, each decided by the
follower's own sim clock (its ``time_boot_ms``, read on a separate link, ArduPlane's SERIAL1):

* 5 sim-s: the follower must report the loss and command its hold within the leader timeout
  (+ margin) of the cut, and rejoin (GUIDED, setpoints again) soon after the link returns;
* 30 sim-s: the same, and it circles where it was (no fly-away) at a safe height;
* for good: it holds and keeps holding, circling at a safe height near where it was.

The hold is the follower's own (``Follower._hold``): with threats in the world, a GUIDED loiter
circle (DO_REPOSITION with radius and direction) at a centre clear of every threat; without,
plain LOITER. Both count as loitering here; what is measured is the aircraft's track: it stays
within ``LOITER_DRIFT_M`` of where the cut found it, turns (circles), and keeps its height.

The same on the real PX4 (SIH airplane, ``kind="px4"``: its API link for the process, its quieted
GCS link for the test): opt-in with ``PEER_PX4_LINKLOSS=1`` (it costs more than its budget); its
circles are slower, so it is held to 180 degrees turned in 30 s. ``PEER_LINKLOSS_SPEEDUP`` sets the
speed-up (5; at 8 the PX4 follower process did not get airborne on a loaded machine).

Run directly (``python tests/peer/test_peer_linkloss.py [arduplane|px4]``) to print the figures.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import peers  # noqa: E402
from udp_relay import UdpRelay  # noqa: E402

from mission_planner.errors import LinkError  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.mavlink.vehicle import Vehicle, mavlink  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0)
#: the follower loop's tick rate is wall-bound on a loaded machine (about 10 wall Hz seen: 1 tick
#: per sim-s at 10x); at 5x a late tick costs half the sim time
SPEEDUP = float(os.environ.get("PEER_LINKLOSS_SPEEDUP", 5.0))
INSTANCES = (40, 49)              # ArduPlane instances this test may use
LEADER_TIMEOUT_S = 3.0
#: sim seconds past the timeout the follower may take to decide (on its own clock, from the last
#: leader position it received): it checks at every 10 Hz tick; the rest is its own telemetry
#: arriving late on a loaded machine (the real autopilot runs on at its speed-up meanwhile)
LOITER_MARGIN_S = 1.5
REJOIN_WITHIN_S = 4.0
SAFE_REL_ALT_M = 50.0             # takeoff is to 100 m; a loiter must not sink towards the ground
#: a loiter stays near where it began: ArduPlane's WP_LOITER_RAD is 80 m; flying on straight
#: for 30 sim-s at 22 m/s would be 660 m
LOITER_DRIFT_M = 400.0
CUTS = (5.0, 30.0, None)          # None: cut for good (watched for FOREVER_WATCH_S)
FOREVER_WATCH_S = 30.0
OBSERVER_SYSTEM_ID = 255

SCENARIO = """
name = "peer-linkloss"
[world]
size_m = [6000, 6000, 1500]
home = {{ lat = {lat}, lon = {lon}, alt_amsl_m = {alt} }}
[mission]
start_m = [0, 300, 150]
goal_m = [300, 3000, 150]
[aircraft]
cruise_mps = 20
min_speed_mps = 14
max_speed_mps = 28
max_bank_deg = 40
max_climb_mps = 4
max_sink_mps = 4
[formation]
offsets_m = [[80, -80, 0]]
# far off: the loss tested here is the link, not a threat (and a scenario needs one)
[[threats]]
kind = "radar"
name = "far"
center_m = [-2800, -2800, 0]
radius_m = 100
"""


def _observer(url: str, sysid: int, proc: subprocess.Popen, err_path: Path) -> Vehicle:
    """The follower aircraft on its second link, position at 10 Hz of sim time."""
    deadline = time.monotonic() + 60.0
    while True:
        try:
            conn = connect_pymavlink(url, source_system=OBSERVER_SYSTEM_ID)
            break
        except LinkError:           # the TCP server is not listening yet
            if proc.poll() is not None:     # the autopilot boots once the process connects
                raise AssertionError("follower process exited:\n" + err_path.read_text()[-2000:]) from None
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)
    v = Vehicle(conn, sysid, speedup=SPEEDUP)
    v.handle(wait_heartbeat(conn, sysid, timeout=60.0))
    conn.mav.request_data_stream_send(sysid, 1, mavlink.MAV_DATA_STREAM_ALL, 2, 1)
    conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                               mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5, 0, 0, 0, 0, 0)
    return v


class _Flight:
    """The follower observed on its own clock; every wait is in its sim time."""

    def __init__(self, foll: Vehicle, proc: subprocess.Popen, reader: peers.LineReader, frame: LocalFrame) -> None:
        self.foll, self.proc, self.reader, self.frame = foll, proc, reader, frame
        self.track: list[tuple[float, float, float, float, bool]] = []   # t, e, n, rel alt, armed

    def clock(self) -> float:
        return self.foll.clock()

    def pump(self) -> None:
        self.foll.pump(0.02)
        if self.proc.poll() is not None:
            raise AssertionError("follower process exited:\n" + "\n".join(self.reader.lines[-20:]))
        tm = self.foll.tm
        if tm.lla is not None and (not self.track or self.clock() - self.track[-1][0] >= 0.1):
            e, n, _ = self.frame.to_enu(tm.lla)
            self.track.append((self.clock(), float(e), float(n), tm.relative_alt, tm.armed))

    def drain(self) -> None:
        """Read what the link holds, so that ``clock`` is the autopilot's time now."""
        end = time.monotonic() + 2.0
        while self.foll.pump() and time.monotonic() < end:
            pass
        self.pump()

    def until(self, pred, sim_s: float, what: str) -> float:
        """Pump until ``pred()``; the follower's sim time it took. The wall guard only ends a
        hang (a loaded machine runs the real autopilot well below its nominal speed-up)."""
        t0 = self.clock()
        wall_end = time.monotonic() + sim_s / SPEEDUP * 6 + 30.0
        while not pred():
            if self.clock() - t0 > sim_s or time.monotonic() > wall_end:
                raise AssertionError(f"no {what} within {sim_s:g} sim-s (waited {self.clock() - t0:.1f}); "
                                     "events:\n" + "\n".join(self.reader.lines[-15:]))
            self.pump()
        return self.clock() - t0

    def window(self, t0: float, t1: float) -> np.ndarray:
        arr = np.array(self.track, dtype=float)
        return arr[(arr[:, 0] >= t0) & (arr[:, 0] <= t1)]


def fly_linkloss(workdir: Path, start, kind: str = "arduplane") -> dict:
    """Launch the follower on a real ArduPlane (``kind`` 'arduplane') or PX4 ('px4'), cut its
    leader link per ``CUTS``; the figures."""
    wall0 = time.monotonic()
    sc_path = workdir / "linkloss.toml"
    text = SCENARIO.format(lat=HOME[0], lon=HOME[1], alt=HOME[2])
    if kind == "px4":       # the SIH airplane's speeds (tests/peer/test_peer_follow.py)
        text = text.replace("cruise_mps = 20", "cruise_mps = 12").replace("min_speed_mps = 14", "min_speed_mps = 10") \
            .replace("max_speed_mps = 28", "max_speed_mps = 14")
    sc_path.write_text(text)
    if kind == "arduplane":
        dist = peers.stage(peers.find("arduplane"))
        parm = workdir / "linkloss.parm"
        parm.write_text("ARMING_CHECK 0\n")     # SITL's pre-arm checks would keep it on the ground a while
        n = peers._pick_instance("arduplane", *INSTANCES)
        foll_sitl = start(speedup=SPEEDUP, home=(*HOME, 0.0), instance=n,
                          extra_args=("--defaults", f"{dist / 'plane.parm'},{parm}", "--sysid", "2"))
        foll_sys, port = 2, 5760 + 10 * n
        foll_url, watch_url = f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 2}"
    else:
        foll_sitl = start(speedup=SPEEDUP, home=HOME)
        peers.quiet_px4_gcs_link(foll_sitl)      # real-aircraft rates on the observer's link
        foll_sys = foll_sitl.sysid
        foll_url = f"udpin://0.0.0.0:{14540 + foll_sitl.instance}"
        watch_url = f"udpin://0.0.0.0:{foll_sitl.extra['gcs_port']}"
    frame = LocalFrame(GeoPoint(*HOME))
    lead_home = frame.to_geodetic(np.array([0.0, 500.0, 0.0]))
    sim = Simulator([VehicleConfig(flavour="ardupilot", home=(lead_home[0], lead_home[1], HOME[2], 0.0),
                                   airborne=(150.0, 0.0), gps_ready_s=0.0, mission_ready_s=0.0)],
                    speedup=SPEEDUP, base_port=0)
    sim.start()
    relay = UdpRelay(("127.0.0.1", sim.ports[0])).start()
    argv = [sys.executable, "-m", "mission_planner.commands.follow_cmd", "--leader", relay.url,
            "--follower", foll_url, "--leader-sysid", "1", "--follower-sysid", str(foll_sys),
            "--scenario", str(sc_path), "--speedup", f"{SPEEDUP:g}", "--launch", "--takeoff-alt", "100",
            "--join-alt", "80", "--leader-timeout", f"{LEADER_TIMEOUT_S:g}", "--connect-timeout", "60",
            "--log", str(workdir / "follower.csv")]
    err = open(workdir / "follower.err", "w")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
    reader = peers.LineReader(proc)
    reader.start()
    try:
        foll = _observer(watch_url, foll_sys, proc, workdir / "follower.err")
        fl = _Flight(foll, proc, reader, frame)
        fl.until(lambda: reader.count("joining") > 0 and foll.in_mode("offboard"), 240.0,
                 "launch and join (GUIDED)")
        t = fl.clock()
        fl.until(lambda: fl.clock() - t >= 3.0, 10.0, "3 sim-s of following")
        cuts = []
        for k, dur in enumerate(CUTS):
            lost0, hold0 = reader.count("leader telemetry lost"), reader.count("holding")
            back0 = reader.count("leader telemetry back")
            fl.drain()
            relay.cut()
            t_cut = fl.clock()
            p_cut = np.array(fl.track[-1][1:3])
            fl.until(lambda: reader.count("leader telemetry lost") > lost0 and (
                reader.count("holding") > hold0 or foll.in_mode("loiter")), LEADER_TIMEOUT_S + 10.0, "hold")
            lost_line = [ln for ln in reader.lines if "leader telemetry lost" in ln][-1]
            # on the follower's own clock: from the last leader position it got to its decision
            loiter_after = reader.last_t("leader telemetry lost") - float(lost_line.rsplit("t=", 1)[1].rstrip(")"))
            hold = FOREVER_WATCH_S if dur is None else dur
            fl.until(lambda: fl.clock() - t_cut >= hold, hold + 5.0, f"{hold:g} sim-s of the cut")
            rec = {"cut_s": dur, "loiter_after_s": round(loiter_after, 2)}
            fl.drain()
            t_back = fl.clock()
            if dur is not None:
                relay.restore()
                fl.until(lambda: foll.in_mode("offboard") and reader.count("leader telemetry back") > back0,
                         REJOIN_WITHIN_S + 10.0, "rejoin (GUIDED, leader telemetry back)")
                rec["rejoin_after_s"] = round(reader.last_t("leader telemetry back") - t_back, 2)
                rec["setpoints_after_s"] = round(fl.clock() - t_back, 2)
            w = fl.window(reader.last_t("leader telemetry lost"), t_back)
            rec["samples"] = len(w)
            rec["min_rel_alt_m"] = round(float(w[:, 3].min()), 1)
            rec["armed_pct"] = round(float(100.0 * w[:, 4].mean()), 1)
            rec["max_drift_m"] = round(float(np.max(np.linalg.norm(w[:, 1:3] - p_cut, axis=1))), 1)
            d = np.diff(w[:, 1:3], axis=0)
            d = d[np.linalg.norm(d, axis=1) > 0.5]
            rec["turned_deg"] = round(float(np.degrees(abs(np.unwrap(np.arctan2(d[:, 1], d[:, 0]))[-1]
                                                           - np.unwrap(np.arctan2(d[:, 1], d[:, 0]))[0])))
                                      if len(d) > 1 else 0.0, 0)
            rec["hold"] = [ln for ln in reader.lines[-6:] if "holding" in ln or "loiter" in ln][-1:]
            cuts.append(rec)
            if dur is not None and k + 1 < len(CUTS):
                t = fl.clock()
                fl.until(lambda: fl.clock() - t >= 3.0, 10.0, "3 sim-s of following")
        return {"cuts": cuts, "relay": {k: vars(v) for k, v in relay.stats.items()},
                "follower_alive": proc.poll() is None, "wall_s": round(time.monotonic() - wall0, 1), "kind": kind,
                "events": [ln for ln in reader.lines if ln.startswith("event")][-12:]}
    finally:
        peers.stop_process(proc)
        err.close()
        relay.close()
        sim.close()


def check(r: dict) -> None:
    """The acceptance bounds of every cut."""
    print(r)
    assert r["follower_alive"], r
    for c in r["cuts"]:
        assert c["loiter_after_s"] <= LEADER_TIMEOUT_S + LOITER_MARGIN_S, c
        assert c["samples"] >= 2 and c["armed_pct"] == 100.0, c      # watched, and never disarmed
        assert c["min_rel_alt_m"] >= SAFE_REL_ALT_M, c
        assert c["max_drift_m"] <= LOITER_DRIFT_M, c                   # circling, not flying away
        if c["cut_s"] is None or c["cut_s"] >= 30:
            # a circle, not a straight line: ArduPlane (22 m/s) turns 270 deg and more in 30 s on its
            # 80 m circle; the SIH airplane (11 m/s on NAV_LOITER_RAD 80) about 235 deg
            assert c["turned_deg"] >= (270.0 if r.get("kind", "arduplane") == "arduplane" else 180.0), c
        if c["cut_s"] is not None:
            assert c["rejoin_after_s"] <= REJOIN_WITHIN_S, c


@pytest.mark.slow
def test_follower_loiters_and_rejoins_when_the_leader_link_drops_real_arduplane(arduplane_sitl, tmp_path):
    check(fly_linkloss(tmp_path, arduplane_sitl))


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("PEER_PX4_LINKLOSS") != "1", reason=(
    "the real PX4 takes 60-90 s of wall time here (boot, takeoff, join, three cuts at a 5x "
    "speed-up); CI cuts a PX4 follower's leader link in tests/peer/test_peer_px4.py: "
    "PEER_PX4_LINKLOSS=1 runs this one"))
def test_follower_loiters_and_rejoins_when_the_leader_link_drops_real_px4(px4_sitl, tmp_path):
    check(fly_linkloss(tmp_path, px4_sitl, "px4"))


if __name__ == "__main__":
    kind = sys.argv[1] if len(sys.argv) > 1 else "arduplane"
    started = []

    def _start(**kw):
        p = (peers.start_arduplane if kind == "arduplane" else peers.start_px4)(**kw)
        started.append(p)
        return p
    try:
        res = fly_linkloss(Path(tempfile.mkdtemp()), _start, kind)
        check(res)
    finally:
        for p in started:
            p.stop()
