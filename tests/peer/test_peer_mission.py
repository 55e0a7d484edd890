"""Missions on the real autopilots: a freshly planned scenario mission uploaded and verified
(``mission-planner upload``'s ``upload_file``) via pymavlink and via mavsdk, read back by a third party
(pymavlink's own waypoint protocol and ``mavwp``); a freshly planned mission for the real aircraft
flown in AUTO / MISSION past its takeoff; what PX4 refuses refused before anything is sent.

One booted simulator per autopilot serves the whole module (each test uploads its own mission).
Flight progress is judged on the vehicle's own clock (``time_boot_ms``): a loaded machine runs the
simulators below their nominal speed-up, so wall-clock limits are hang guards only.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

import peers
from mission_planner.autopilots import ArduPilot, PX4, for_heartbeat
from mission_planner.mavlink.vehicle import Vehicle, mavlink
from mission_planner.mavlink.session import upload_file
from mission_planner.mission_files import read_mission, write_mission
from mission_planner.mission import mission_for_scenario
from mission_planner.planning import plan_path
from mission_planner.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
CLI = str(Path(sys.executable).with_name("mission-planner"))
SPEEDUP = 10
#: the slowest climb we accept (sim m/s): the SIH airplane climbs out at ~2.6 m/s, ArduPlane's
#: plane model faster; a takeoff item of altitude h gets h / MIN_CLIMB + FLY_MARGIN_S sim-s
MIN_CLIMB_MPS = 1.5
FLY_MARGIN_S = 60.0
ARM_WITHIN_S = 60.0        # sim-s from the first arm request (PX4 refuses while its checks settle)
# PX4 runs its mission-protocol timeouts in sim time: at 10x a client on a loaded machine had
# ~0.5 s wall per item and PX4 answered MAV_MISSION_ERROR mid-upload (measured); 4x leaves room.
SPEEDUP_PX4 = 4

pytestmark = [pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def planned(tmp_path_factory) -> Path:
    """scenario1 (its home is the harness' home) planned afresh with a short budget."""
    sc = load_scenario(REPO / "missions" / "scenario1.toml")
    plan = plan_path(sc, "improved", seed=int(time.time()) % 1000, budget_s=0.5)
    path = tmp_path_factory.mktemp("peer") / "fresh.plan"
    write_mission(mission_for_scenario(plan.waypoints, sc), path)
    return path


def _upload(path: Path, url: str, via: str) -> tuple[float, str]:
    """``mission-planner upload``'s library call (the CLI's own exit codes are covered by the
    SITL tests; a subprocess here would add a Python start-up per stack on a loaded machine)."""
    t0 = time.monotonic()
    notes: list[str] = []
    mission, got, autopilot = upload_file(path, url, via=via, timeout=30, progress=notes.append)
    assert any("as its storage model predicts" in n for n in notes), notes
    return time.monotonic() - t0, f"{len(got)} items verified, {autopilot.name} layout"


def _third_party_readback(conn, sysid: int, attempts: int = 3) -> list:
    """The vehicle's mission as pymavlink's own client reads it (legacy float MISSION_ITEMs,
    collected by ``mavwp.MAVWPLoader``). A transfer the vehicle gave up on (its own timeout,
    while a loaded machine reads a busy link) is started again, up to ``attempts`` times."""
    from pymavlink import mavwp
    conn.target_system, conn.target_component = sysid, 1
    for attempt in range(attempts):
        while conn.recv_match(blocking=False) is not None:     # what queued up meanwhile
            pass
        loader = mavwp.MAVWPLoader(target_system=sysid, target_component=1)
        m = None
        for _ in range(5):
            conn.waypoint_request_list_send()
            m = conn.recv_match(type="MISSION_COUNT", blocking=True, timeout=2)
            if m is not None and m.get_srcSystem() == sysid:
                break
        assert m is not None, "no MISSION_COUNT"
        for seq in range(m.count):
            it = None
            for _ in range(5):
                conn.waypoint_request_send(seq)
                end = time.monotonic() + 1.0
                while time.monotonic() < end:
                    it = conn.recv_match(type=["MISSION_ITEM", "MISSION_ITEM_INT"], blocking=True,
                                         timeout=max(0.01, end - time.monotonic()))
                    if it is not None and it.seq == seq and it.get_srcSystem() == sysid:
                        break
                    it = None
                if it is not None:
                    break
            if it is None:
                break
            loader.add(it)
        else:
            conn.mav.mission_ack_send(sysid, 1, 0, 0)
            return [loader.wp(i) for i in range(loader.count())]
    raise AssertionError(f"no complete readback in {attempts} attempts (stopped at item {seq})")


FLOAT_FRAME = {5: 0, 6: 3, 11: 10}


def _same_as_model(readback: list, expected: list, home_at_seq0: bool) -> list[str]:
    """Differences between a float readback and the normalised items (lat/lon travel as float32
    degrees in MISSION_ITEM, which the vehicle computes in float32 too: 3e-5 deg)."""
    out = []
    if len(readback) != len(expected):
        return [f"{len(readback)} items read back, {len(expected)} expected"]
    for i, (r, e) in enumerate(zip(readback, expected)):
        if home_at_seq0 and i == 0:
            continue
        legacy = r.get_type() == "MISSION_ITEM"
        lat, lon = (r.x, r.y) if legacy else (r.x * 1e-7, r.y * 1e-7)
        # a float MISSION_ITEM names the float frame of an INT frame (PX4: 6 -> 3, 5 -> 0)
        fr, fe = (FLOAT_FRAME.get(r.frame, r.frame), FLOAT_FRAME.get(e.frame, e.frame)) if legacy \
            else (r.frame, e.frame)
        for name, a, b, tol in (("command", r.command, e.command, 0), ("frame", fr, fe, 0),
                                ("p1", r.param1, e.param1, 1e-4), ("p2", r.param2, e.param2, 1e-4),
                                ("p3", r.param3, e.param3, 1e-4), ("p4", r.param4, e.param4, 1e-4),
                                ("lat", lat, e.lat, 3e-5), ("lon", lon, e.lon, 3e-5),
                                ("alt", r.z, e.z, 1e-3)):
            if not (a == b or abs(a - b) <= tol):
                out.append(f"item {i} {name}: read {a}, model {b}")
    return out


def _fly(conn, sysid: int, autopilot, items: list, speedup: float, report: list[str]) -> None:
    """Arm in AUTO / MISSION and fly until MISSION_CURRENT reaches the first waypoint after the
    takeoff item, judged on the vehicle's clock; AssertionError with its STATUSTEXTs otherwise."""
    C = mavlink
    v = Vehicle(conn, sysid, speedup=speedup, autopilot=autopilot)
    takeoff = next(i for i, it in enumerate(items) if it.command == C.MAV_CMD_NAV_TAKEOFF)
    target = next(i for i, it in enumerate(items) if i > takeoff and it.command == C.MAV_CMD_NAV_WAYPOINT)
    budget = float(items[takeoff].z) / MIN_CLIMB_MPS + FLY_MARGIN_S
    conn.mav.request_data_stream_send(sysid, 1, C.MAV_DATA_STREAM_ALL, 4, 1)      # ArduPlane
    for mid, us in ((C.MAVLINK_MSG_ID_MISSION_CURRENT, 5e5), (C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e5),
                    (C.MAVLINK_MSG_ID_HEARTBEAT, 5e5),
                    # PX4's API link streams these at up to 50 sim-Hz: off, they only cost parsing
                    *((m, -1) for m in (C.MAVLINK_MSG_ID_LOCAL_POSITION_NED, C.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                                        C.MAVLINK_MSG_ID_ATTITUDE_TARGET, C.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                        C.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED))):
        conn.mav.command_long_send(sysid, 1, C.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, us, 0, 0, 0, 0, 0)
    t_armed = peers.start_mission(v, within_sim_s=ARM_WITHIN_S)
    report.append(f"armed in mission mode at {t_armed:.1f} sim-s")
    # wall clock only as a hang guard: four times the nominal duration, plus a minute
    wall0 = time.monotonic()
    guard = budget / speedup * 4 + 60.0
    best = -1

    def fail(why: str) -> None:
        raise AssertionError(
            f"{why}: MISSION_CURRENT {best} (want {target}, takeoff item {takeoff} to {items[takeoff].z:g} m), "
            f"mode {autopilot.mode_name(v.tm.custom_mode)}, armed {v.tm.armed}, alt {v.tm.relative_alt:.0f} m, "
            f"sim {v.clock():.1f} s, wall {time.monotonic() - wall0:.0f} s\n" + "\n".join(report)
            + "\nSTATUSTEXT:\n" + "\n".join(v.tm.statustext[-20:]))

    while True:
        v.pump(0.05)
        now, wall = v.clock(), time.monotonic()
        if wall - wall0 > guard:
            fail(f"hang guard: {guard:.0f} s wall")
        if not (v.tm.armed and v.in_mode("mission")):
            fail("left mission mode or disarmed")
        best = max(best, v.tm.mission_current)
        if best >= target:
            report.append(f"item {best} after {now - t_armed:.1f} sim-s armed, at "
                          f"{v.tm.relative_alt:.0f} m, {wall - wall0:.1f} s wall")
            return
        if now - t_armed > budget:
            fail(f"not past the takeoff within {budget:.0f} sim-s")


def _flight_plan(kind: str, folder: Path) -> tuple[Path, list]:
    """A mission planned afresh on a layout sized for ``kind``'s aircraft (takeoff to 150 m)."""
    sc = load_scenario(peers.small_scenario(kind, folder))
    plan = plan_path(sc, "improved", seed=int(time.time()) % 1000, budget_s=0.5)
    mission = mission_for_scenario(plan.waypoints, sc)
    path = folder / f"fly-{kind}.plan"
    write_mission(mission, path)
    ap = ArduPilot() if kind == "arduplane" else PX4()
    return path, ap.layout(read_mission(path))


def _check(conn, sysid: int, path: Path, urls: dict, autopilot, report: list, reconnect=None):
    for via, url in urls.items():
        dt, out = _upload(path, url, via)
        report.append(f"{autopilot.name} {via}: {dt:.2f} s wall ({out})")
    if reconnect is not None:
        conn = reconnect()
    expected = autopilot.normalise(autopilot.layout(read_mission(path)))
    back = _third_party_readback(conn, sysid)
    assert _same_as_model(back, expected, autopilot.home_at_seq0) == []
    return conn


def _ap_link(sitl):
    from pymavlink import mavutil
    return mavutil.mavlink_connection(sitl.extra["serial0"], source_system=245)


# ------------------------------------------------------------------ one ArduPlane for its tests
@pytest.fixture(scope="class")
def ap(arduplane_sitl_shared):
    """One booted ArduPlane: SERIAL0 (TCP 5760+10N) for the test's own links, SERIAL1 for the CLI."""
    sitl = arduplane_sitl_shared(speedup=SPEEDUP)
    conn = peers.connect(sitl)          # makes it boot
    sitl.extra["heartbeat"] = peers.wait_heartbeat(conn, sitl.sysid, 30, sitl)
    conn.close()                        # an unread TCP link would fill up meanwhile
    n = sitl.instance
    sitl.extra.update(serial0=f"tcp:127.0.0.1:{5760 + 10 * n}", cli_pymavlink=f"tcp:127.0.0.1:{5762 + 10 * n}",
                      cli_mavsdk=f"tcp://127.0.0.1:{5762 + 10 * n}")
    return sitl


class TestArduPlane:
    """One ArduPlane SITL for these tests (stopped before the PX4 ones start)."""

    def test_arduplane_boots_and_is_ardupilot(self, ap):
        hb = ap.extra["heartbeat"]
        assert for_heartbeat(hb).name == "ardupilot"
        assert hb.type == 1      # MAV_TYPE_FIXED_WING

    def test_arduplane_upload_verify_readback(self, ap, planned):
        report: list[str] = []
        # right after boot ArduPlane answers NO_SPACE: the upload retries it by itself
        conn = _check(None, ap.sysid, planned, {"pymavlink": ap.extra["cli_pymavlink"], "mavsdk": ap.extra["cli_mavsdk"]},
                      ArduPilot(), report, reconnect=lambda: _ap_link(ap))
        conn.close()
        print("\n".join(report))

    def test_arduplane_flies_a_planned_mission(self, ap, tmp_path):
        path, items = _flight_plan("arduplane", tmp_path)
        report = [f"arduplane: {_upload(path, ap.extra['cli_pymavlink'], 'pymavlink')[1]}"]
        conn = _ap_link(ap)
        try:
            # SITL's pre-arm checks keep a fresh plane on the ground a long while (a real one is armed
            # after its pilot's checklist)
            Vehicle(conn, ap.sysid, speedup=SPEEDUP, autopilot="ardupilot").set_param("ARMING_CHECK", 0)
            _fly(conn, ap.sysid, ArduPilot(), items, SPEEDUP, report)
        finally:
            conn.close()
            print("\n".join(report))


# ------------------------------------------------------------------ one PX4 for its tests
@pytest.fixture(scope="class")
def px4(px4_sitl_shared):
    """One booted PX4: its API link is the test's (one socket holds that port for the class),
    the CLI uses its GCS link."""
    sitl = px4_sitl_shared(speedup=SPEEDUP_PX4)
    conn = peers.connect(sitl)
    sitl.extra["heartbeat"] = peers.wait_heartbeat(conn, sitl.sysid, 30, sitl)
    sitl.extra["conn"] = conn
    sitl.extra["cli"] = f"udpin://0.0.0.0:{sitl.extra['gcs_port']}"
    peers.quiet_px4_gcs_link(sitl)      # real-aircraft rates for the CLI (see peers.PX4_GCS_FLOODS)
    yield sitl
    conn.close()


class TestPX4:
    """One PX4 SITL for these tests."""

    def test_px4_boots_and_is_px4(self, px4):
        hb = px4.extra["heartbeat"]
        assert for_heartbeat(hb).name == "px4"
        assert hb.type == 1

    def test_px4_upload_verify_readback(self, px4, planned):
        report: list[str] = []
        cli = px4.extra["cli"]
        _check(px4.extra["conn"], px4.sysid, planned, {"pymavlink": cli, "mavsdk": cli}, PX4(), report)
        print("\n".join(report))

    def test_px4_flies_a_planned_mission(self, px4, tmp_path):
        path, items = _flight_plan("px4", tmp_path)
        report = [f"px4: {_upload(path, px4.extra['cli'], 'pymavlink')[1]}"]
        try:
            _fly(px4.extra["conn"], px4.sysid, PX4(), items, SPEEDUP_PX4, report)
        finally:
            print("\n".join(report))

    def test_px4_loiter_turns_refused_before_anything_is_sent(self, px4, tmp_path):
        """What PX4 refuses is refused client-side (exit 5), and the vehicle's mission is unchanged."""
        conn = px4.extra["conn"]
        before = _third_party_readback(conn, px4.sysid)
        src = read_mission(REPO / "missions" / "scenario1.plan")
        from dataclasses import replace
        items = list(src.items)
        items[-1] = replace(items[-1], command=18, param1=2.0)       # LOITER_TURNS at the goal
        path = tmp_path / "turns.plan"
        write_mission(replace(src, items=tuple(items)), path)
        r = subprocess.run([CLI, "upload", str(path), "--connect", px4.extra["cli"]],
                           capture_output=True, text=True, timeout=200)
        assert r.returncode == 5 and "MAV_MISSION_UNSUPPORTED" in r.stderr and "nothing was sent" in r.stderr, r.stderr
        after = _third_party_readback(conn, px4.sysid)
        assert [(w.seq, w.command, w.x, w.y, w.z) for w in after] == [(w.seq, w.command, w.x, w.y, w.z) for w in before]
