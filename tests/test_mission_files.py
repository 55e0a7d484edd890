"""The mission model, the two file formats and the URL translation (no network)."""
from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_planner.errors import InputError
from mission_planner.frames import GeoPoint, LocalFrame
from mission_planner.mavlink.link import parse_url, to_mavsdk, to_pymavlink
from mission_planner.mission import (MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_LAND,
                                     MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_RETURN_TO_LAUNCH,
                                     MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT,
                                     MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, Mission, MissionItem,
                                     mission_for_scenario, mission_from_waypoints)
from mission_planner.mission_files import (_e7_text, read_mission, waypoints_text,
                                           write_mission)
from mission_planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
HOME = GeoPoint(-35.363261, 149.165230, 584.0)
FRAME = LocalFrame(HOME)
WP = np.array([[1500.0, 2000.0, 800.0], [4000.0, 8000.0, 1200.0], [9210.0, 16200.0, 1500.0]])


# ------------------------------------------------------------------ model
def test_mission_from_waypoints_structure_and_altitudes():
    m = mission_from_waypoints(WP, FRAME, cruise_mps=60.0)
    cmds = [it.command for it in m.items]
    assert cmds == [MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_CHANGE_SPEED] + [MAV_CMD_NAV_WAYPOINT] * 3 + \
        [MAV_CMD_NAV_LOITER_UNLIM]
    assert m.items[1].param2 == 60.0
    lla = FRAME.to_geodetic(WP)
    for it, p in zip(m.items[2:5], lla):
        assert it.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        assert it.x == round(p[0] * 1e7) and it.y == round(p[1] * 1e7)
        assert it.z == pytest.approx(p[2] - HOME.alt, abs=1e-3)     # relative to home
    # takeoff at the first waypoint, heading along the first leg (NED yaw: clockwise from north)
    to = m.items[0]
    d = WP[1] - WP[0]
    assert to.param4 == pytest.approx(math.degrees(math.atan2(d[0], d[1])) % 360, abs=1e-3)
    assert (to.x, to.y, to.z) == (m.items[2].x, m.items[2].y, m.items[2].z)
    assert (m.items[-1].x, m.items[-1].y) == (m.items[4].x, m.items[4].y)   # loiter at the goal
    assert m.home == HOME


@pytest.mark.parametrize("end,cmd", [("rtl", MAV_CMD_NAV_RETURN_TO_LAUNCH), ("land", MAV_CMD_NAV_LAND)])
def test_mission_end_options(end, cmd):
    m = mission_from_waypoints(WP, FRAME, cruise_mps=60.0, end=end, change_speed=False,
                               takeoff=False)
    assert [it.command for it in m.items] == [MAV_CMD_NAV_WAYPOINT] * 3 + [cmd]
    if end == "land":
        assert m.items[-1].z == 0.0 and m.items[-1].x == m.items[2].x


def test_for_flavour_home_and_current():
    m = mission_from_waypoints(WP, FRAME, cruise_mps=60.0)
    ap, px4 = m.for_flavour("ardupilot"), m.for_flavour("px4")
    assert len(ap) == len(px4) + 1
    assert [it.seq for it in ap] == list(range(len(ap)))
    assert ap[0].command == MAV_CMD_NAV_WAYPOINT and ap[0].frame == 0
    assert (ap[0].lat, ap[0].lon, ap[0].z) == pytest.approx((HOME.lat, HOME.lon, HOME.alt), abs=1e-5)
    for items in (ap, px4):
        assert [it.current for it in items].count(1) == 1 and items[0].current == 1
    assert [it.command for it in ap[1:]] == [it.command for it in px4]
    back = Mission.from_flavour(ap, "ardupilot")
    assert back.items == m.items
    with pytest.raises(ValueError):
        m.for_flavour("inav")


def test_items_hold_wire_values():
    it = MissionItem(0, 6, 16, param1=0.1, z=123.456789)
    assert it.z == float(np.float32(123.456789)) and it.param1 == float(np.float32(0.1))


def test_scenario_mission_carries_fence_and_flyable_loiter():
    sc = load_scenario(ROOT / "missions" / "scenario1.toml")
    m = mission_for_scenario(np.array([sc.start, sc.goal]), sc)
    assert len(m.fence) == len(sc.world.threats)
    assert m.items[-1].param3 >= 1.0 / sc.aircraft.kappa_max
    assert m.cruise_mps == sc.aircraft.cruise_mps


# ------------------------------------------------------------------ files
@pytest.mark.parametrize("suffix", [".waypoints", ".plan"])
@pytest.mark.parametrize("end", ["loiter", "rtl", "land"])
def test_file_round_trip_identical(tmp_path, suffix, end):
    sc = load_scenario(ROOT / "missions" / "scenario2.toml")
    m = mission_from_waypoints(WP, sc.world, cruise_mps=55.0, end=end)
    p = tmp_path / f"m{suffix}"
    write_mission(m, p)
    back = read_mission(p)
    assert back.items == m.items
    if suffix == ".plan":
        assert back.home == m.home and back.cruise_mps == 55.0 and back.fence == m.fence
    else:
        assert back.home.lat == pytest.approx(m.home.lat, abs=1e-7)


@settings(max_examples=300, deadline=None)
@given(st.integers(-1_800_000_000, 1_800_000_000))
def test_degrees_text_recovers_the_integer_by_rounding_and_by_truncation(v):
    s = _e7_text(v)
    assert round(float(s) * 1e7) == v
    assert int(float(s) * 1e7) == v          # MAVProxy's reader truncates


def test_plan_json_shape(tmp_path):
    sc = load_scenario(ROOT / "missions" / "scenario1.toml")
    m = mission_for_scenario(WP, sc)
    p = tmp_path / "m.plan"
    write_mission(m, p)
    doc = json.loads(p.read_text())
    assert doc["fileType"] == "Plan" and doc["mission"]["version"] == 2
    assert doc["mission"]["cruiseSpeed"] == sc.aircraft.cruise_mps
    assert doc["mission"]["plannedHomePosition"] == [sc.home.lat, sc.home.lon, sc.home.alt]
    circles = doc["geoFence"]["circles"]
    assert len(circles) == len(sc.world.threats) and not any(c["inclusion"] for c in circles)
    assert {c["circle"]["radius"] for c in circles} == {t.radius for t in sc.world.threats}
    assert all(len(i["params"]) == 7 for i in doc["mission"]["items"])


def _wpl(rows: list[str]) -> str:
    return "QGC WPL 110\n" + "\n".join(rows) + "\n"


_HOME_ROW = "0\t1\t0\t16\t0\t0\t0\t0\t-35.3632610\t149.1652300\t584.0\t1"
_WP_ROW = "1\t0\t6\t16\t0\t0\t0\t0\t-35.3500000\t149.1700000\t500.0\t1"


@pytest.mark.parametrize("text,match,line", [
    ("", "empty file, not a mission", None),
    ("hello world\n", "not a mission file", 1),
    ('{"fileType": "Plan"', "not valid JSON", 1),
    ('{"fileType": "KML"}', "not a QGroundControl plan", None),
    ("QGC WPL 120\n", "wrong header 'QGC WPL 120'", 1),
    (_wpl([_HOME_ROW, "1\t0\t6\t16\t0\t0\t0\t0\t-35.35\t149.17\t500.0"]), "row has 11 columns", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("\t16\t", "\t54321\t")]), "unknown command number 54321", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("-35.3500000", "-95.0")]), "latitude -95.0 out of range", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("149.1700000", "181.5")]), "longitude 181.5 out of range", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("1\t0\t6", "3\t0\t6", 1)]), "INDEX 3 out of sequence", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("500.0", "abc")]), "'abc' is not a number", 3),
    (_wpl([_HOME_ROW, _WP_ROW.replace("\t6\t", "\t99\t", 1)]), "unknown frame number 99", 3),
    ("QGC WPL 110\n", "no home row", 1),
])
def test_bad_files_name_file_and_line(tmp_path, text, match, line):
    p = tmp_path / "bad.waypoints"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as ei:
        read_mission(p)
    assert ei.value.exit_code == 2
    assert str(p) in str(ei.value)
    if line is not None:
        assert ei.value.line == line and f"{p}:{line}" in str(ei.value)


def test_bad_plan_items_name_the_field(tmp_path):
    m = mission_from_waypoints(WP, FRAME, cruise_mps=60.0)
    p = tmp_path / "m.plan"
    write_mission(m, p)
    doc = json.loads(p.read_text())
    doc["mission"]["items"][3]["command"] = 54321
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"mission.items\[3\].command: unknown command number 54321"):
        read_mission(p)
    doc["mission"]["items"][3]["command"] = 16
    doc["mission"]["items"][2]["params"][4] = 123.0
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"items\[2\].params\[4\]: latitude 123.0 out of range"):
        read_mission(p)


def test_binary_and_missing_files(tmp_path):
    p = tmp_path / "x.waypoints"
    p.write_bytes(bytes(random.Random(1).getrandbits(8) for _ in range(200)) + b"\xff\xfe")
    with pytest.raises(InputError, match="not a mission file"):
        read_mission(p)
    with pytest.raises(InputError, match="no such file"):
        read_mission(tmp_path / "nope.plan")
    with pytest.raises(InputError, match="unknown mission file type"):
        write_mission(Mission(()), tmp_path / "m.kml")


def test_write_is_atomic_on_error(tmp_path):
    p = tmp_path / "m.waypoints"
    p.write_text("old")
    with pytest.raises(InputError):
        write_mission(Mission(()), tmp_path / "m.txt")
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["m.waypoints"]


def test_waypoints_text_is_tab_separated_twelve_columns():
    text = waypoints_text(mission_from_waypoints(WP, FRAME, cruise_mps=60.0))
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110"
    assert all(len(ln.split("\t")) == 12 for ln in lines[1:])


# ------------------------------------------------------------------ URLs
@pytest.mark.parametrize("url,pym,sdk", [
    ("udpout://127.0.0.1:14560", "udpout:127.0.0.1:14560", "udpout://127.0.0.1:14560"),
    ("udpin://0.0.0.0:14540", "udpin:0.0.0.0:14540", "udpin://0.0.0.0:14540"),
    ("udpin://:14540", "udpin:0.0.0.0:14540", "udpin://0.0.0.0:14540"),
    ("udp://:14540", "udpin:0.0.0.0:14540", "udpin://0.0.0.0:14540"),
    ("tcp://127.0.0.1:5760", "tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5760"),
    ("tcpout://127.0.0.1:5760", "tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5760"),
    ("serial:///dev/ttyUSB0:115200", "/dev/ttyUSB0,115200", "serial:///dev/ttyUSB0:115200"),
    ("serial:///dev/ttyACM0", "/dev/ttyACM0,57600", "serial:///dev/ttyACM0:57600"),
    ("udpout:127.0.0.1:14560", "udpout:127.0.0.1:14560", "udpout://127.0.0.1:14560"),
    ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550", "udpin://0.0.0.0:14550"),
    ("udp:0.0.0.0:14550", "udpin:0.0.0.0:14550", "udpin://0.0.0.0:14550"),
    ("tcp:localhost:5760", "tcp:localhost:5760", "tcpout://localhost:5760"),
    ("/dev/ttyUSB0,921600", "/dev/ttyUSB0,921600", "serial:///dev/ttyUSB0:921600"),
])
def test_url_translation(url, pym, sdk):
    assert to_pymavlink(url) == pym
    assert to_mavsdk(url) == sdk
    assert to_pymavlink(sdk) == pym and to_mavsdk(pym) == sdk      # each style maps to the other


@pytest.mark.parametrize("url", ["udpout://0.0.0.0:14560", "udpout://:14560", "http://x:1",
                                 "udpin://0.0.0.0:99999", "udpout://127.0.0.1", "localhost",
                                 "serial://ttyUSB0:57600", "serial:///dev/ttyUSB0:fast"])
def test_bad_urls_are_input_errors(url):
    with pytest.raises(InputError, match="--connect") as ei:
        parse_url(url)
    assert ei.value.exit_code == 2
