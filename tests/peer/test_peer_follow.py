"""One follower holds formation on the REAL autopilots (ArduPlane 4.7 SITL, PX4 1.16 SIH airplane).

Two instances of the same autopilot: the leader flies a mission planned by our planner in
AUTO / MISSION, the follower is the real ``mission-planner follow --launch`` process (it takes
off the family's way and flies its guidance strategy). The test watches both vehicles on
separate links (ArduPlane: the second serial port; PX4: the GCS link) and measures, over the
second half of a 120 sim-s window that starts when the follower begins to join:

* the follower is in GUIDED / OFFBOARD >= 80 % of the time,
* its median distance to the slot (computed here from the leader's reported position and
  course) is <= 100 m,
* it stays >= 100 m from every threat surface.

PX4's formation flies at 12 m/s (``PX4_FORMATION_AIRCRAFT``): below the SIH airplane's top speed,
so that the follower has a margin to close with. Both PX4s have their altitude controller
re-initialised before their takeoff (``PX4.before_takeoff``: without it they sank to the ground
after the climb-out). A failure message holds both vehicles' mode history, their STATUSTEXTs,
the follower process's last lines and each simulator's console tail. ``PEER_PX4_SPEEDUP`` sets
PX4's speed-up (5 by default: at 6-8 the follower process was starved on a loaded machine).

Run directly (``python tests/peer/test_peer_follow.py arduplane|px4``) to print the figures.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import peers
from mission_planner.apf import heading_and_pitch, ideal_positions
from mission_planner.autopilots import by_name
from mission_planner.errors import LinkError
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import upload
from mission_planner.mavlink.vehicle import Vehicle, mavlink
from mission_planner.mission import mission_for_scenario
from mission_planner.planning import plan_path
from mission_planner.scenario import load_scenario

HOME = (-35.363261, 149.165230, 584.0)
#: PX4 streams its API link at sim-time rates (thousands of messages a wall second at 10x): at 5x
#: the two instances, the follower and this test keep up on a 2-core machine
SPEEDUPS = {"arduplane": 10.0, "px4": float(os.environ.get("PEER_PX4_SPEEDUP", 5.0))}
WINDOW_S = 120.0
OFFSET = (80.0, -80.0, 0.0)          # right, behind, level: the follower takes off to 100 m
TAKEOFF_ALT = 100.0
#: a system id of its own, not the follower process's 255: MAVLink routes replies by (system,
#: component), and two clients with one identity on two links of one autopilot make that ambiguous
OBSERVER_SYSTEM_ID = 250
AIRCRAFT = peers.AIRCRAFT


#: PX4's formation flies below the SIH airplane's top speed: it tops out at ~13.5 m/s airspeed
#: (full throttle; FW_AIRSPD_MAX 20 is beyond it), so a leader at the stock trim of 15 flies as
#: fast as its follower can, and the follower held a steady lag of 134 m behind its slot. With a
#: cruise of 12 the leader flew 10.4-11.1 m/s airspeed over the window (its TECS settles slowly
#: below its setpoint), between the follower's minimum and its top speed
#: (docs/real-autopilots/guidance.md).
PX4_FORMATION_AIRCRAFT = (12.0, 10.0, 14.0)      # cruise, min, max (m/s)


def _scenario(kind: str, folder: Path) -> Path:
    if kind != "px4":
        return peers.small_scenario(kind, folder, offset=OFFSET)
    cruise, vmin, vmax = PX4_FORMATION_AIRCRAFT
    p = folder / "peer-px4-formation.toml"
    p.write_text(peers.SMALL_SCENARIO.format(kind=kind, lat=HOME[0], lon=HOME[1], alt=HOME[2], cruise=cruise,
                                             vmin=vmin, vmax=vmax, ox=OFFSET[0], oy=OFFSET[1], oz=OFFSET[2]))
    return p


def _arduplane_defaults(folder: Path) -> Path:
    """plane.parm plus ARMING_CHECK 0: SITL's pre-arm checks would keep a fresh plane on the
    ground for a long while (a real aircraft is armed by its pilot's checklist instead)."""
    dist = peers.stage(peers.find("arduplane"))
    extra = folder / "peer-follow.parm"
    extra.write_text("ARMING_CHECK 0\n")
    return Path(f"{dist / 'plane.parm'},{extra}")


def _observer(url: str, sysid: int, speedup: float, source_system: int = OBSERVER_SYSTEM_ID) -> Vehicle:
    deadline = time.monotonic() + 60.0
    while True:
        try:
            conn = connect_pymavlink(url, source_system=source_system)
            break
        except LinkError:           # a TCP server that is not listening yet
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)
    v = Vehicle(conn, sysid, speedup=speedup)
    v.handle(wait_heartbeat(conn, sysid, timeout=60.0))
    conn.mav.request_data_stream_send(sysid, 1, mavlink.MAV_DATA_STREAM_ALL, 2, 1)
    for mid, us in ((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5), (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1e6),
                    # PX4 streams these at up to 50 Hz of sim time: 500 Hz at a 10x speed-up
                    *((m, -1) for m in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                                        mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE))):
        conn.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
    return v


class _Modes:
    """A vehicle's HEARTBEAT mode history (on PX4 its navigation state: a failsafe shows there) and
    its STATUSTEXTs with the time they came, for a failure message (hooked on ``on_message``)."""

    def __init__(self, v: Vehicle) -> None:
        self.v, self.modes, self.texts = v, [], []
        v.on_message = self

    def __call__(self, msg) -> None:
        t, v = msg.get_type(), self.v
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            state = (msg.custom_mode, bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
            if not self.modes or self.modes[-1][1:] != state:
                self.modes.append((v.clock(), *state))
        elif t == "STATUSTEXT":
            self.texts.append(f"[{v.clock():.1f}] {msg.text}")

    def summary(self) -> str:
        ap = self.v.autopilot
        hist = ", ".join(f"{t:.1f} {(ap.mode_name(cm) if ap else None) or hex(cm)}{'' if armed else ' (disarmed)'}"
                         for t, cm, armed in self.modes[-30:])
        return f"modes: {hist}\nSTATUSTEXT:\n  " + "\n  ".join(self.texts[-25:])


def _wait_claimed(sitl) -> None:
    """Until ``sitl`` holds its instance's ports (the next start would pick the same instance);
    a hang guard of 90 wall-s (PX4 took more than 20 to boot at load average 25)."""
    deadline = time.monotonic() + 90.0
    while time.monotonic() < deadline and sitl.alive():
        if sitl.kind == "px4" and Path(f"/tmp/px4_lock-{sitl.instance}").exists() \
                and not peers._udp_free(14580 + sitl.instance):
            return
        if sitl.kind == "arduplane" and not peers._tcp_free(5760 + 10 * sitl.instance):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{sitl.kind} instance {sitl.instance} did not start:\n{sitl.log_tail()}")


def fly_formation(kind: str, workdir: Path, start) -> dict:
    """Start leader + follower of ``kind`` ('arduplane' | 'px4'), fly, return the figures."""
    sc_path = _scenario(kind, workdir)
    sc = load_scenario(sc_path)
    frame = sc.world.frame
    speedup = SPEEDUPS[kind]
    wall0 = time.monotonic()
    # planned before the simulators start: they run their clocks meanwhile
    plan = plan_path(sc, "improved", seed=1, iterations=3000)
    mission = mission_for_scenario(plan.waypoints, sc, end="loiter", launch_below_start=True)
    if kind == "arduplane":
        defaults = _arduplane_defaults(workdir)
        lead_sitl = start(speedup=speedup, home=(*HOME, 0.0), extra_args=("--defaults", str(defaults)))
        _wait_claimed(lead_sitl)
        foll_home = LocalFrame(GeoPoint(*HOME)).to_geodetic(np.array([300.0, 0.0, 0.0]))
        foll_sitl = start(speedup=speedup, home=(foll_home[0], foll_home[1], HOME[2], 0.0),
                          extra_args=("--defaults", str(defaults), "--sysid", "2"))
        _wait_claimed(foll_sitl)
        lead_sys, foll_sys = 1, 2
        lead_port, foll_port = 5760 + 10 * lead_sitl.instance, 5760 + 10 * foll_sitl.instance
        # the test on SERIAL0 of the leader (boots it) and SERIAL1 of the follower, the process
        # on SERIAL1 of the leader and SERIAL0 of the follower (boots it)
        watch_lead_url, proc_lead_url = f"tcp://127.0.0.1:{lead_port}", f"tcp://127.0.0.1:{lead_port + 2}"
        proc_foll_url, watch_foll_url = f"tcp://127.0.0.1:{foll_port}", f"tcp://127.0.0.1:{foll_port + 2}"
    else:
        lead_sitl = start(speedup=speedup, home=HOME)
        _wait_claimed(lead_sitl)
        foll_home = LocalFrame(GeoPoint(*HOME)).to_geodetic(np.array([300.0, 0.0, 0.0]))
        foll_sitl = start(speedup=speedup, home=(foll_home[0], foll_home[1], HOME[2]))
        _wait_claimed(foll_sitl)
        lead_sys, foll_sys = lead_sitl.sysid, foll_sitl.sysid
        for p in (lead_sitl, foll_sitl):       # real-aircraft rates (see peers.PX4_GCS_FLOODS)
            peers.quiet_px4_gcs_link(p)
        # the test commands the leader on its API link and watches the follower on its GCS link;
        # the process reads the leader on its GCS link and flies the follower on its API link
        watch_lead_url = f"udpin://0.0.0.0:{14540 + lead_sitl.instance}"
        proc_foll_url = f"udpin://0.0.0.0:{14540 + foll_sitl.instance}"
        proc_lead_url = f"udpin://0.0.0.0:{lead_sitl.extra['gcs_port']}"
        watch_foll_url = f"udpin://0.0.0.0:{foll_sitl.extra['gcs_port']}"

    argv = [sys.executable, "-m", "mission_planner.cli", "follow", "--leader", proc_lead_url,
            "--follower", proc_foll_url, "--leader-sysid", str(lead_sys), "--follower-sysid", str(foll_sys),
            "--scenario", str(sc_path), "--speedup", f"{speedup:g}", "--launch",
            "--takeoff-alt", f"{TAKEOFF_ALT:g}", "--join-alt", "80", "--connect-timeout", "60",
            "--log", str(workdir / "follower.csv")]
    err = open(workdir / "follower.err", "w")
    lead = proc = None
    if kind == "arduplane":
        # the test's link on SERIAL0 boots the leader; the process's SERIAL1 comes up with it
        lead = _observer(watch_lead_url, lead_sys, speedup)
    # PX4: the follower process first (it waits for its vehicle's position itself): its start-up
    # (a Python process, its links, the stream requests) is the longest wall-clock wait here
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
    reader = peers.LineReader(proc)
    seen: dict[str, _Modes] = {}

    def diagnostics() -> str:
        """What a failure message needs: both vehicles' mode history and STATUSTEXTs, the follower
        process's last lines, each simulator's console tail."""
        out = []
        for name, sitl in (("leader", lead_sitl), ("follower", foll_sitl)):
            if name in seen:
                out.append(f"--- {name} {seen[name].summary()}")
            out.append(f"--- {name} console:\n{sitl.log_tail(15)}")
        return "\n".join(out + ["--- follower process:", *reader.lines[-15:], *_tail(workdir / "follower.err", 8)])
    try:
        return _fly(kind, sc, frame, speedup, wall0, mission, proc, reader, lead, seen,
                    watch_lead_url, watch_foll_url, lead_sys, foll_sys, lead_sitl, diagnostics)
    except AssertionError as e:
        raise AssertionError(f"{e}\n{diagnostics()}") from None
    finally:
        peers.stop_process(proc)
        err.close()


def _tail(path: Path, n: int) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def _fly(kind, sc, frame, speedup, wall0, mission, proc, reader, lead, seen, watch_lead_url, watch_foll_url,
         lead_sys, foll_sys, lead_sitl, diagnostics) -> dict:
    """``fly_formation`` once both simulators and the follower process run."""
    reader.start()
    if lead is None:
        lead = _observer(watch_lead_url, lead_sys, speedup)
    seen["leader"] = _Modes(lead)
    try:
        lead.wait_valid_position(120.0)
    except LinkError as e:
        raise AssertionError(f"{e}: fix {lead.tm.fix_type}, home {lead.tm.home}, position {lead.tm.lla}, "
                             f"clock {lead.clock():.1f}\n{lead_sitl.log_tail()}") from None
    marks = {"leader position valid": time.monotonic() - wall0}
    foll = _observer(watch_foll_url, foll_sys, speedup)
    foll.clock = lead.clock
    seen["follower"] = _Modes(foll)
    # the follower launches meanwhile and circles clear of threats until the leader is up
    items = lead.autopilot.layout(mission)
    for attempt in range(10):      # ArduPlane answers NO_SPACE to an upload right after boot
        try:
            upload(lead.conn, items, lead_sys)
            break
        except Exception:
            if attempt == 9:
                raise
            t = lead.clock()
            lead.wait(lambda: lead.clock() - t >= 3.0, 30.0, "3 sim-s")
    # the leader takes off once the follower is on its way up: they launch together, however
    # long the follower process took to connect on a loaded machine (a leader 110 sim-s ahead
    # was 1.8 km away at the join, out of reach at the follower's 5 m/s speed margin)
    launch_guard = time.monotonic() + 300.0
    while not reader.has("launched"):
        if proc.poll() is not None or time.monotonic() > launch_guard:
            raise AssertionError("the follower did not launch:\n" + "\n".join(reader.lines[-20:]))
        lead.pump(0.05)
        foll.pump()
    marks["follower launched"] = time.monotonic() - wall0
    # (PX4: start_mission re-initialises its altitude controller first, ``PX4.before_takeoff``;
    # without it the leader sinks after its climb-out)
    t_lead_armed = peers.start_mission(lead, within_sim_s=60.0,
                                       climb_limits=(sc.aircraft.max_climb_mps, sc.aircraft.max_sink_mps))
    # the follower: launched, airborne, joining
    airborne_at = join_at = None
    samples = []
    deadline = time.monotonic() + 600.0 / speedup * 3
    while time.monotonic() < deadline:
        lead.pump(0.02)
        foll.pump()
        now = lead.clock()
        if proc.poll() is not None:
            raise AssertionError("follower process exited:\n" + "\n".join(reader.lines[-20:]))
        if airborne_at is None and reader.has("launched") and foll.tm.relative_alt > 0.8 * TAKEOFF_ALT:
            airborne_at = foll.tm.time_boot_ms / 1000.0      # the follower's clock, as its events
        if join_at is None and reader.has("joining"):
            join_at = now
            marks["joining"] = time.monotonic() - wall0
        if join_at is None or foll.tm.lla is None or lead.tm.lla is None:
            continue
        if samples and now - samples[-1][0] < 0.2:
            continue
        lp, fp = frame.to_enu(lead.tm.lla), frame.to_enu(foll.tm.lla)
        lv = lead.velocity_enu()
        az, pitch = heading_and_pitch(lv)
        ideal = ideal_positions(lp, float(az[0]), float(pitch[0]), np.array([OFFSET]))[0]
        samples.append((now, float(np.linalg.norm(fp - ideal)), float(sc.world.clearance(fp)[0]),
                        foll.in_mode("offboard")))
        if now - join_at >= WINDOW_S:
            break
    assert join_at is not None, "the follower never started to join:\n" + "\n".join(reader.lines[-20:])
    assert samples and samples[-1][0] - join_at >= WINDOW_S, "window not completed"
    arr = np.array([(t, e, c, m) for t, e, c, m in samples], dtype=float)
    second = arr[arr[:, 0] >= join_at + WINDOW_S / 2]
    first_launch = [ln for ln in reader.lines if "launched" in ln]
    return {
        "kind": kind,
        "autopilot": by_name("ardupilot" if kind == "arduplane" else "px4").name,
        "airborne_after_launch_s": None if airborne_at is None else airborne_at - _event_t(first_launch),
        "leader_armed_at_s": t_lead_armed,
        "slot_error_median_m": float(np.median(second[:, 1])),
        "slot_error_rms_m": float(np.sqrt(np.mean(second[:, 1] ** 2))),
        "guided_pct": float(100.0 * second[:, 3].mean()),
        "min_threat_m": float(arr[:, 2].min()),
        "samples": len(second),
        "wall_s": time.monotonic() - wall0,
        "wall_marks_s": {k: round(v, 1) for k, v in marks.items()},
        "events": [ln for ln in reader.lines if ln.startswith("event")][:12],
        "diagnostics": diagnostics(),
    }


def _event_t(lines: list[str]) -> float:
    """The t= of the first event line (the follower's sim clock)."""
    for ln in lines:
        for tok in ln.split():
            if tok.startswith("t="):
                return float(tok[2:])
    return math.nan


def _check(r: dict) -> None:
    figures = {k: v for k, v in r.items() if k != "diagnostics"}
    print(figures)
    why = f"{figures}\n{r.get('diagnostics', '')}"
    assert r["guided_pct"] >= 80.0, why
    assert r["slot_error_median_m"] <= 100.0, why
    assert r["min_threat_m"] >= 100.0, why


@pytest.mark.slow
def test_follower_holds_formation_on_real_arduplane(arduplane_sitl, tmp_path):
    _check(fly_formation("arduplane", tmp_path, arduplane_sitl))


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("PEER_PX4_FOLLOW") != "1", reason=(
    "two PX4s and a planned mission: 40 s (idle) to 85 s (load 15) of wall time; CI flies the PX4 "
    "follower in tests/peer/test_peer_px4.py (one PX4, follow and a link cut): PEER_PX4_FOLLOW=1 runs it"))
def test_follower_holds_formation_on_real_px4(px4_sitl, tmp_path):
    _check(fly_formation("px4", tmp_path, px4_sitl))


if __name__ == "__main__":
    kind = sys.argv[1]
    started = []

    def _start(**kw):
        p = (peers.start_arduplane if kind == "arduplane" else peers.start_px4)(**kw)
        started.append(p)
        return p
    try:
        work = Path(tempfile.mkdtemp())
        print("workdir", work, flush=True)
        res = fly_formation(kind, work, _start)
        for k, v in res.items():
            print(f"{k}: {v}")
    finally:
        for p in started:
            p.stop()
