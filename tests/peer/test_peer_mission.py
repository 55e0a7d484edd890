"""Missions on the real autopilots: a freshly planned scenario mission uploaded and verified
(``mission-planner upload``'s ``upload_file``) via pymavlink and via mavsdk, read back by a third party (pymavlink's
own waypoint protocol and ``mavwp``), then flown in AUTO / MISSION past its first items."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

import peers
from mission_planner.autopilots import ArduPilot, PX4
from mission_planner.mavlink.session import upload_file
from mission_planner.mission_files import read_mission, write_mission
from mission_planner.mission import mission_for_scenario
from mission_planner.planning import plan_path
from mission_planner.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
CLI = str(Path(sys.executable).with_name("mission-planner"))
SPEEDUP = 10
# PX4 runs its mission-protocol timeouts in sim time: at 10x a client on a loaded machine had
# ~0.5 s wall per item and PX4 answered MAV_MISSION_ERROR mid-upload (measured); 4x leaves room.
SPEEDUP_PX4 = 4

pytestmark = [pytest.mark.timeout(400)]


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


def _mission_current(conn, sysid: int, timeout: float = 2.0):
    m = conn.recv_match(type="MISSION_CURRENT", blocking=True, timeout=timeout)
    return None if m is None or m.get_srcSystem() != sysid else m.seq


def _fly_to_item(conn, sysid: int, autopilot, seq: int, wall_s: float) -> int:
    """Arm in AUTO/MISSION; the highest MISSION_CURRENT seen (stops at ``seq``)."""
    from pymavlink import mavutil
    C = mavutil.mavlink
    conn.mav.request_data_stream_send(sysid, 1, C.MAV_DATA_STREAM_ALL, 4, 1)
    p1, p2, p3 = autopilot.set_mode_params("mission")
    best, deadline = -1, time.monotonic() + wall_s
    armed = False
    while time.monotonic() < deadline and best < seq:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if hb is not None and hb.get_srcSystem() == sysid and hb.get_srcComponent() == 1:
            armed = bool(hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)
            if not autopilot.in_mode(hb.custom_mode, "mission"):
                conn.mav.command_long_send(sysid, 1, C.MAV_CMD_DO_SET_MODE, 0, p1, p2, p3, 0, 0, 0, 0)
            elif not armed:
                conn.mav.command_long_send(sysid, 1, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            elif autopilot.home_at_seq0 and best < 1:
                conn.mav.command_long_send(sysid, 1, C.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        cur = _mission_current(conn, sysid, 0.2)
        if cur is not None and armed:
            best = max(best, cur)
    return best


def _wait_fix(conn, sysid: int, wall_s: float = 60.0) -> float:
    """Wall seconds until GPS_RAW_INT reports a 3D fix (positions are garbage before)."""
    from pymavlink import mavutil
    conn.mav.request_data_stream_send(sysid, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 4, 1)
    t0 = time.monotonic()
    while time.monotonic() - t0 < wall_s:
        m = conn.recv_match(type="GPS_RAW_INT", blocking=True, timeout=1)
        if m is not None and m.get_srcSystem() == sysid and m.fix_type >= 3:
            return time.monotonic() - t0
    raise TimeoutError("no GPS fix")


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


def test_arduplane_upload_verify_readback_and_fly(arduplane_sitl, planned):
    from pymavlink import mavutil
    sitl = arduplane_sitl(speedup=SPEEDUP)
    conn = peers.connect(sitl)          # makes it boot
    conn.close()                        # an unread TCP link would fill up meanwhile
    report: list[str] = []
    n = sitl.instance
    try:
        # right after boot ArduPlane answers NO_SPACE: the upload retries it by itself
        conn = _check(None, sitl.sysid, planned, {"pymavlink": f"tcp:127.0.0.1:{5762 + 10 * n}",
                                                  "mavsdk": f"tcp://127.0.0.1:{5762 + 10 * n}"},
                      ArduPilot(), report,
                      reconnect=lambda: mavutil.mavlink_connection(f"tcp:127.0.0.1:{5760 + 10 * n}",
                                                                   source_system=245))
        conn.mav.param_set_send(sitl.sysid, 1, b"ARMING_CHECK", 0, 2)
        report.append(f"gps fix after {_wait_fix(conn, sitl.sysid):.1f} s wall")
        best = _fly_to_item(conn, sitl.sysid, ArduPilot(), 3, 90)
        report.append(f"reached item {best}")
        assert best >= 2, report
    finally:
        if conn is not None:
            conn.close()
        print("\n".join(report))


def test_px4_upload_verify_readback_and_fly(px4_sitl, planned):
    sitl = px4_sitl(speedup=SPEEDUP_PX4)
    conn = peers.connect(sitl)
    report: list[str] = []
    try:
        gcs = sitl.extra["gcs_port"]          # the API link is ours: the CLI uses the GCS link
        conn = _check(conn, sitl.sysid, planned, {"pymavlink": f"udpin://0.0.0.0:{gcs}",
                                                  "mavsdk": f"udpin://0.0.0.0:{gcs}"}, PX4(), report)
        report.append(f"gps fix after {_wait_fix(conn, sitl.sysid):.1f} s wall")
        best = _fly_to_item(conn, sitl.sysid, PX4(), 2, 90)
        report.append(f"reached item {best}")
        assert best >= 2, report
    finally:
        conn.close()
        print("\n".join(report))


def test_px4_loiter_turns_refused_before_anything_is_sent(px4_sitl, tmp_path):
    """What PX4 refuses is refused client-side (exit 5), and the vehicle's mission is unchanged."""
    sitl = px4_sitl(speedup=SPEEDUP_PX4)
    conn = peers.connect(sitl)
    try:
        src = read_mission(REPO / "missions" / "scenario1.plan")
        from dataclasses import replace
        items = list(src.items)
        items[-1] = replace(items[-1], command=18, param1=2.0)       # LOITER_TURNS at the goal
        path = tmp_path / "turns.plan"
        write_mission(replace(src, items=tuple(items)), path)
        gcs = sitl.extra["gcs_port"]
        r = subprocess.run([CLI, "upload", str(path), "--connect", f"udpin://0.0.0.0:{gcs}"],
                           capture_output=True, text=True, timeout=200)
        assert r.returncode == 5 and "MAV_MISSION_UNSUPPORTED" in r.stderr and "nothing was sent" in r.stderr
        assert _third_party_readback(conn, sitl.sysid) == []
    finally:
        conn.close()
