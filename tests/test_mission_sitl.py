"""Missions against the running sitl_sim over real UDP: both client stacks, both flavours, the
bundled planned missions flown in AUTO, MAVSDK's .plan import, MAVProxy's .waypoints load, the
lossy link (tests/udp_relay.py), link loss, no vehicle, rejection, and clean-loopback timing."""
from __future__ import annotations

import math
import os
import select
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import sitl_sim
from mission_planner.autopilots import by_name
from mission_planner.mavlink.session import upload_file
from mission_planner.errors import LinkError, MissionPlannerError
from mission_planner.frames import GeoPoint, LocalFrame, enu_azimuth_to_ned_yaw
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat
from mission_planner.mavlink.mission_transfer import MissionMismatch, differences
from mission_planner.mission import (MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_WAYPOINT, Mission,
                                     MissionItem, mission_from_waypoints)
from mission_planner.mission_files import read_mission, write_mission
from mission_planner.scenario import load_scenario
from udp_relay import LinkProfile, UdpRelay

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "missions"
BIN = Path(sys.executable).parent
HOME = (-35.363261, 149.165230, 584.0, 0.0)
# The lossy-link trials run the vehicle at this speed-up (its re-request timeout is 0.5 sim-s,
# as PX4 scales its own); LOSSY_SPEEDUP=1 reproduces real-time vehicle timing (~2x slower).
LOSSY_SPEEDUP = float(os.environ.get("LOSSY_SPEEDUP", "10"))
FLIGHT_SIM_S = 3000.0   # the bundled missions fly in < 1000 sim-s; past this one is lost


def _url(sim: sitl_sim.Simulator, i: int) -> str:
    return f"udpout://127.0.0.1:{sim.ports[i]}"


def _held(sim: sitl_sim.Simulator, i: int) -> list[MissionItem]:
    """The mission vehicle i really holds (the simulator's own store, not a download)."""
    return [MissionItem(it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1,
                        it.param2, it.param3, it.param4, x=it.x, y=it.y, z=it.z)
            for it in sim.vehicles[i].mission.stored[0]]


def _mp(*args: str) -> subprocess.CompletedProcess:
    """``mission-planner ARGS`` in this process (its ``main``: the same parser, commands, exit
    codes and output): an interpreter start with its imports cost more than the command itself,
    several seconds each on a loaded machine."""
    import contextlib
    import io

    from mission_planner.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as e:          # argparse errors
            code = e.code if isinstance(e.code, int) else 2
    return subprocess.CompletedProcess(["mission-planner", *args], code, out.getvalue(), err.getvalue())


def _command(conn, sysid: int, cmd: int, *params: float, timeout: float = 3.0) -> int:
    """COMMAND_LONG and its COMMAND_ACK result (resent once a second)."""
    p = list(params) + [0.0] * (7 - len(params))
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        conn.mav.command_long_send(sysid, 1, cmd, 0, *p)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        while ack is not None and ack.command != cmd:
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None:
            return ack.result
    raise AssertionError(f"no COMMAND_ACK for command {cmd}")


def _hundred_item_mission() -> Mission:
    rng = np.random.default_rng(100)
    wp = np.column_stack([np.linspace(1000, 9000, 97), np.linspace(2000, 16000, 97),
                          rng.uniform(300, 2000, 97)])
    m = mission_from_waypoints(wp, LocalFrame(GeoPoint(*HOME[:3])), cruise_mps=60.0)
    assert len(m.for_flavour("px4")) == 100
    return m


# ------------------------------------------------------------------ plan -> upload -> fly
# scenario, file, flavour for pymavlink, flavour for mavsdk: every file goes to both flavours,
# each stack meets both flavours.
_FLIGHTS = [(1, ".plan", "px4", "ardupilot"), (2, ".waypoints", "ardupilot", "px4"),
            (3, ".plan", "px4", "ardupilot")]


def test_bundled_missions_upload_verify_and_fly_in_auto():
    cases = []
    for n, suffix, f_pym, f_sdk in _FLIGHTS:
        sc = load_scenario(MISSIONS / f"scenario{n}.toml")
        path = MISSIONS / f"scenario{n}{suffix}"
        m = read_mission(path)
        wp = [it for it in m.items if it.command == MAV_CMD_NAV_WAYPOINT]
        d = sc.world.frame.to_enu(np.array([[wp[1].lat, wp[1].lon, 0.0]]))[0] - \
            sc.world.frame.to_enu(np.array([[wp[0].lat, wp[0].lon, 0.0]]))[0]
        heading = math.degrees(float(enu_azimuth_to_ned_yaw(math.atan2(d[1], d[0])))) % 360
        for via, flavour in (("pymavlink", f_pym), ("mavsdk", f_sdk)):
            cfg = sitl_sim.VehicleConfig(
                flavour=flavour, home=(sc.home.lat, sc.home.lon, sc.home.alt, heading),
                spawn_offset=(float(sc.start[1]), float(sc.start[0])))   # on the ground below start
            cases.append((n, path, via, flavour, m, cfg))
    sim = sitl_sim.Simulator(vehicles=[c[-1] for c in cases], speedup=20, base_port=0)
    with sim:
        for i, (n, path, via, flavour, m, _) in enumerate(cases):
            mission, got, used = upload_file(path, _url(sim, i), via=via, timeout=10)
            assert used.name == flavour
            expected = by_name(flavour).normalise(m.for_flavour(flavour))   # what the vehicle stores
            assert differences(expected, got, home_at_seq0=flavour == "ardupilot") == []
            assert differences(expected, _held(sim, i), home_at_seq0=flavour == "ardupilot") == []
        for i in range(len(cases)):
            conn = connect_pymavlink(_url(sim, i))
            try:
                wait_heartbeat(conn, i + 1, 5)
                assert _command(conn, i + 1, 400, 1.0) == 0             # ARM
                assert _command(conn, i + 1, 300, 0.0, 0.0) == 0        # MISSION_START -> AUTO
            finally:
                conn.close()
        # the flight needs no client: the clock is stepped here, as fast as the CPU allows, and
        # every condition is one of sim time
        sim.stop()
        last_wp = {}
        for i, (n, path, via, flavour, m, _) in enumerate(cases):
            items = m.for_flavour(flavour)
            last_wp[i] = max(it.seq for it in items if it.command == MAV_CMD_NAV_WAYPOINT)
        done: set[int] = set()
        t_end = sim.sim_time + FLIGHT_SIM_S
        while len(done) < len(cases) and sim.sim_time < t_end:
            sim.step(5.0)
            for i in range(len(cases)):
                snap = sim.snapshot(i)
                assert snap["mode"] == "AUTO", (cases[i][:4], snap["mode"])
                if last_wp[i] in sim.vehicles[i].reached:
                    done.add(i)
        assert done == set(range(len(cases))), \
            f"not at the last waypoint after {FLIGHT_SIM_S:g} sim-s: {[cases[i][:4] for i in set(range(len(cases))) - done]}"
        sim.step(20.0)                     # now loitering at the goal, still in AUTO
        for i, (n, path, via, flavour, m, _) in enumerate(cases):
            items = m.for_flavour(flavour)
            reached = sim.vehicles[i].reached
            first = 1 if flavour == "ardupilot" else 0          # skip ArduPilot's home item
            nav = [it.seq for it in items[first:] if it.command in (MAV_CMD_NAV_WAYPOINT, 22)]
            assert [s for s in reached if s in nav] == nav, (cases[i][:4], reached)   # all, in order
            loiter = items[-1]
            assert loiter.command == MAV_CMD_NAV_LOITER_UNLIM
            lat, lon, alt = sim.snapshot(i)["position_geodetic"]
            frame = LocalFrame(GeoPoint(loiter.lat, loiter.lon, 0.0))
            e, nn, _ = frame.to_enu(np.array([lat, lon, 0.0]))
            assert math.hypot(e, nn) < 2.0 * loiter.param3 + 100, (cases[i][:4], math.hypot(e, nn))
            assert sim.snapshot(i)["mode"] == "AUTO"


# ------------------------------------------------------------------ CLI, files, other clients
@pytest.fixture(scope="module")
def two_flavours():
    sim = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="px4", home=HOME),
                                       sitl_sim.VehicleConfig(flavour="ardupilot", home=HOME)],
                             speedup=10, base_port=0)
    with sim:
        yield sim


@pytest.mark.parametrize("via", ["pymavlink", "mavsdk"])
def test_cli_same_file_both_flavours_then_download(two_flavours, tmp_path, via):
    sim = two_flavours
    src = MISSIONS / "scenario2.waypoints"
    m = read_mission(src)
    for i, flavour in enumerate(("px4", "ardupilot")):
        r = _mp("upload", str(src), "--connect", _url(sim, i), "--via", via)
        assert r.returncode == 0, r.stderr
        assert f"{flavour} layout" in r.stdout and "verified" in r.stdout
        assert differences(by_name(flavour).normalise(m.for_flavour(flavour)), _held(sim, i),
                           home_at_seq0=flavour == "ardupilot") == []
        out = tmp_path / f"down_{flavour}.plan"
        r = _mp("download", "--connect", _url(sim, i), "--via", via, "-o", str(out))
        assert r.returncode == 0, r.stderr
        ap = by_name(flavour)          # what the vehicle stores, family-independent again
        assert read_mission(out).items == ap.unlayout(ap.normalise(ap.layout(m))).items


def test_cli_flavour_override_and_sysid(two_flavours):
    sim = two_flavours
    m = read_mission(MISSIONS / "scenario1.plan")
    # --flavour ardupilot against the PX4-flavoured vehicle: home item uploaded at seq 0, and the
    # ArduPilot storage model does not explain what a PX4 stores: a verify failure, not success
    with pytest.raises(MissionMismatch, match="frame sent MAV_FRAME_GLOBAL_RELATIVE_ALT, vehicle holds"):
        upload_file(MISSIONS / "scenario1.plan", _url(sim, 0), flavour="ardupilot", sysid=1)
    assert len(_held(sim, 0)) == len(m) + 1
    with pytest.raises(LinkError, match="no HEARTBEAT from system 7"):
        upload_file(MISSIONS / "scenario1.plan", _url(sim, 0), sysid=7, timeout=1.0)


def test_bad_file_exit_2_and_nothing_sent(two_flavours, tmp_path):
    sim = two_flavours
    v = sim.vehicles[0]
    before = (v.mission.last_result, len(v.mission.stored[0]))
    bad = tmp_path / "bad.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t-35.36\t149.16\t584.0\t1\n"
                   "1\t0\t6\t16\t0\t0\t0\t0\t-35.35\t149.17\t500.0\n")
    r = _mp("upload", str(bad), "--connect", _url(sim, 0))
    assert r.returncode == 2
    assert f"{bad}:3" in r.stderr and "11 columns" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (v.mission.last_result, len(v.mission.stored[0])) == before and not v.mission.uploading


def test_vehicle_rejection_is_exit_5_naming_the_item(two_flavours, tmp_path):
    sim = two_flavours
    m = read_mission(MISSIONS / "scenario1.plan")
    # MAV_CMD_DO_SET_RELAY (181): a real command our storage model does not refuse but the
    # px4-flavoured vehicle does not store: the vehicle refuses item 4
    items = list(m.items)
    items[4] = MissionItem(4, 2, 181, param1=1.0, param2=1.0)
    path = tmp_path / "relay.plan"
    write_mission(Mission(tuple(items), home=m.home), path)
    r = _mp("upload", str(path), "--connect", _url(sim, 0))
    assert r.returncode == 5, r.stderr
    assert "vehicle rejected item 4: MAV_MISSION_UNSUPPORTED" in r.stderr
    # DO_SET_SERVO (183): PX4 refuses it (measured), so the client refuses before sending
    before = _held(sim, 0)
    items[4] = MissionItem(4, 2, 183, param1=9.0, param2=1500.0)
    write_mission(Mission(tuple(items), home=m.home), path)
    r = _mp("upload", str(path), "--connect", _url(sim, 0))
    assert r.returncode == 5 and "MAV_MISSION_UNSUPPORTED for item 4" in r.stderr, r.stderr
    assert "nothing was sent" in r.stderr and _held(sim, 0) == before


@pytest.mark.parametrize("via", ["pymavlink", "mavsdk"])
def test_no_vehicle_exit_4_within_the_bound(via):
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))                 # a port nobody answers on
    port = s.getsockname()[1]
    t0 = time.monotonic()
    r = _mp("upload", str(MISSIONS / "scenario1.plan"), "--connect", f"udpout://127.0.0.1:{port}",
            "--via", via, "--timeout", "2")
    elapsed = time.monotonic() - t0
    s.close()
    assert r.returncode == 4, r.stderr
    assert "no HEARTBEAT" in r.stderr and f"127.0.0.1:{port}" in r.stderr
    assert elapsed < 2 + 8, elapsed          # the timeout plus the command's own work (in-process)


def test_mavsdk_imports_our_plan(two_flavours):
    """A .plan written by us loads in MAVSDK's import_qgroundcontrol_mission (mission_raw)."""
    import asyncio
    from mavsdk.asyncio.mavsdk import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.component_type import ComponentType

    from mission_planner.mavlink.mavsdk_transfer import from_mavsdk_items
    sc = load_scenario(MISSIONS / "scenario3.toml")
    m = read_mission(MISSIONS / "scenario3.plan")

    async def imported(port: int):
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
            await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = await sdk.first_autopilot(timeout_s=5)
            mr = MissionRawAsync(system)
            try:
                return await mr.import_qgroundcontrol_mission(str(MISSIONS / "scenario3.plan"))
            finally:
                mr.destroy()

    for i, flavour in enumerate(("px4", "ardupilot")):
        data = asyncio.run(imported(two_flavours.ports[i]))
        got = from_mavsdk_items(data.mission_items)
        # MAVSDK puts plannedHomePosition at seq 0 for ArduPilot, like our ardupilot layout
        assert differences(m.for_flavour(flavour), got, home_at_seq0=flavour == "ardupilot") == []
        if flavour == "ardupilot":
            assert (got[0].x, got[0].y) == (round(sc.home.lat * 1e7), round(sc.home.lon * 1e7))
        fence = data.geofence_items
        assert len(fence) == len(sc.world.threats)
        assert all(f.command == 5004 for f in fence)               # FENCE_CIRCLE_EXCLUSION
        assert sorted(f.param1 for f in fence) == sorted(t.radius for t in sc.world.threats)


def test_mavproxy_loads_our_waypoints(two_flavours):
    """`wp load` of our .waypoints in MAVProxy puts exactly our items on the vehicle.

    ``--cmd`` races vehicle detection unless the target is given, so it is (docs/mavlink.md)."""
    sim = two_flavours
    src = MISSIONS / "scenario3.waypoints"
    m = read_mission(src)
    expected = by_name("ardupilot").normalise(m.for_flavour("ardupilot"))
    i = 1
    proc = subprocess.Popen(
        [str(BIN / "mavproxy.py"), f"--master=udpout:127.0.0.1:{sim.ports[i]}",
         f"--target-system={i + 1}", "--target-component=1", "--non-interactive", "--no-state",
         "--cmd", f"wp load {src}"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, cwd=str(ROOT))
    out = ""
    try:
        os.set_blocking(proc.stdout.fileno(), False)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            if select.select([proc.stdout], [], [], 0.2)[0]:
                out += proc.stdout.read() or ""
            if "MISSION_ACK" in out and len(_held(sim, i)) == len(expected):
                break
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert f"Loaded {len(expected)} waypoints from" in out, out
    assert "ACCEPTED" in out, out
    assert differences(expected, _held(sim, i), home_at_seq0=True) == []   # lat/lon to the 1e-7


# ------------------------------------------------------------------ lossy link
def test_lossy_link_100_items_19_of_20(capsys):
    """20 % drop each way, 5 % duplicates, 5 % reordered: 20 seeded trials (in parallel, one
    vehicle and relay each) of upload + verify of 100 items. >= 19 verified; every failure a
    clear LinkError/VehicleError; a success always means the vehicle holds exactly the mission."""
    m = _hundred_item_mission()
    path_dir = Path(os.environ.get("TMPDIR", "/tmp"))
    path = path_dir / f"lossy100_{os.getpid()}.plan"
    write_mission(m, path)
    profile = LinkProfile(drop=0.2, duplicate=0.05, reorder=0.05, reorder_delay_s=0.005)
    n = 20
    results: dict[int, tuple] = {}
    sim = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="px4", home=HOME)] * n,
                             speedup=LOSSY_SPEEDUP, base_port=0)
    try:
        with sim:
            def trial(i: int) -> None:
                with UdpRelay(("127.0.0.1", sim.ports[i]), up=profile, down=profile, seed=i) as relay:
                    t0 = time.monotonic()
                    try:
                        _, got, _ = upload_file(path, relay.url, timeout=10, attempts=3)
                        results[i] = ("ok", time.monotonic() - t0, got, relay.stats)
                    except MissionPlannerError as e:
                        results[i] = (f"exit {e.exit_code}", time.monotonic() - t0, str(e), relay.stats)

            threads = [threading.Thread(target=trial, args=(i,)) for i in range(n)]
            t_all = time.monotonic()
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=180)
            wall = time.monotonic() - t_all
            held = {i: _held(sim, i) for i in range(n)}
    finally:
        path.unlink(missing_ok=True)
    assert len(results) == n
    expected = by_name("px4").normalise(m.for_flavour("px4"))
    ok = [i for i, r in results.items() if r[0] == "ok"]
    for i in ok:
        assert differences(expected, results[i][2]) == [] and differences(expected, held[i]) == []
    for i, r in results.items():
        if r[0] != "ok":
            assert r[0] in ("exit 4", "exit 5") and ("timed out" in r[2] or "cancelled" in r[2]
                                                     or "verify failed" in r[2]), r
    times = [r[1] for r in results.values()]
    up_drop = sum(r[3]["up"].dropped for r in results.values()) / max(1, sum(r[3]["up"].received for r in results.values()))
    with capsys.disabled():
        print(f"\nlossy link (drop 20 %/20 %, dup 5 %, reorder 5 %; vehicle speed-up {LOSSY_SPEEDUP:g}): "
              f"{len(ok)}/{n} verified; upload+verify s min {min(times):.1f} median "
              f"{statistics.median(times):.1f} max {max(times):.1f}; {wall:.1f} s wall for all "
              f"(parallel); measured up-link drop {up_drop:.1%}")
        for i, r in sorted(results.items()):
            if r[0] != "ok":
                print(f"  trial {i}: {r[0]}: {r[2]}")
    assert len(ok) >= 19, {i: r[:3] for i, r in results.items() if r[0] != "ok"}


def test_link_cut_mid_upload_is_never_success(two_flavours):
    """The link dies part way: exit 4 naming how far it got; the vehicle keeps its old mission."""
    sim = two_flavours
    old = read_mission(MISSIONS / "scenario1.plan")
    upload_file(MISSIONS / "scenario1.plan", _url(sim, 0))
    m = _hundred_item_mission()
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"cut100_{os.getpid()}.plan"
    write_mission(m, path)
    try:
        # the relay cuts after 40 datagrams from the client: mid-transfer, on any load
        with UdpRelay(("127.0.0.1", sim.ports[0]), cut_after_up=40) as relay:
            with pytest.raises(LinkError) as ei:
                upload_file(path, relay.url, timeout=5, attempts=2)
            assert relay.is_cut
    finally:
        path.unlink(missing_ok=True)
    msg = str(ei.value)
    assert "incomplete: the vehicle requested" in msg and "gave up after 2 attempts" in msg, msg
    assert ei.value.exit_code == 4
    # the vehicle's own upload timeout (sim time) passes; the half transfer never commits
    t0 = sim.sim_time
    deadline = time.monotonic() + 120            # hang guard only
    while sim.vehicles[0].mission.uploading:
        assert sim.sim_time - t0 < 30.0 and time.monotonic() < deadline
        time.sleep(0.01)
    assert differences(by_name("px4").normalise(old.for_flavour("px4")), _held(sim, 0)) == []


# ------------------------------------------------------------------ timing
def _free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_timing_100_items_clean_loopback(capsys):
    """Upload + download + verify of 100 items on clean loopback, each stack side by side,
    against ``sitl-sim`` in its own process at real time (speed-up 1), as a vehicle would be."""
    from mission_planner.procs import Children
    m = _hundred_item_mission()
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"timing100_{os.getpid()}.plan"
    write_mission(m, path)
    reps = 5
    table = {}
    try:
        with Children() as kids:
            urls = {}
            for flavour in ("px4", "ardupilot"):
                port = _free_udp_port()
                child = kids.start(f"sitl-{flavour}", [str(BIN / "sitl-sim"), "--base-port", str(port),
                                                      "--flavour", flavour, "--speedup", "1"])
                child.wait_for_line("ready", 15)
                urls[flavour] = f"udpout://127.0.0.1:{port}"
            for via in ("pymavlink", "mavsdk"):
                for flavour, url in urls.items():
                    ts = []
                    for _ in range(reps):
                        t0 = time.perf_counter()
                        _, got, _ = upload_file(path, url, via=via)
                        ts.append(time.perf_counter() - t0)
                        assert len(got) == len(m.for_flavour(flavour))
                    table[(via, flavour)] = ts
    finally:
        path.unlink(missing_ok=True)
    with capsys.disabled():
        print(f"\n100-item upload + verify, clean loopback, sitl-sim process at speed-up 1, {reps} runs "
              f"(connect + heartbeat + upload + download + compare), seconds:")
        print(f"  {'stack':10s} {'flavour':10s} {'median':>7s} {'min':>7s} {'max':>7s}")
        for (via, flavour), ts in table.items():
            print(f"  {via:10s} {flavour:10s} {statistics.median(ts):7.3f} {min(ts):7.3f} {max(ts):7.3f}")
    assert all(statistics.median(ts) < 3.0 for ts in table.values())
