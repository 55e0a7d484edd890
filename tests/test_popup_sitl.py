"""Pop-up threats over real UDP: the SITL forwards an announcement to every other client, the
`threat announce` command reaches a listener on another vehicle's link and writes the fence, and
the closed loop in lock-step: `demo` with a pop-up on the route (3 followers) and one over the
goal (the leader holds)."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

import sitl_sim
from mission_planner.mavlink.link import connect_pymavlink
from mission_planner.mavlink.threats import PAYLOAD_TYPE, ThreatListener, announcement_for, send_announcement
from mission_planner.procs import free_udp_port_block
from mission_planner.scenario import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from demo_runs import LockstepRuns  # noqa: E402
from popup_cases import popup_scenario  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0)
FENCE = 1


@pytest.fixture(scope="module")
def sim():
    s = sitl_sim.Simulator(vehicles=[sitl_sim.VehicleConfig(flavour="px4", home=HOME),
                                     sitl_sim.VehicleConfig(flavour="ardupilot", home=HOME)],
                           speedup=10, base_port=0)
    with s:
        yield s


def _link(port: int, sysid: int = 255):
    c = connect_pymavlink(f"udpout://127.0.0.1:{port}", source_system=sysid)
    c.mav.heartbeat_send(6, 8, 0, 0, 0)          # the vehicle learns of us from a first datagram
    c.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
    return c


def _hear(conn, listener: ThreatListener, timeout_s: float = 5.0) -> list:
    got = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not listener.known:
        m = conn.recv_match(type="TUNNEL", blocking=True, timeout=0.2)
        if m is not None:
            got.append(m)
            listener.offer(m)
    return got


def test_sitl_forwards_a_broadcast_announcement_to_every_other_client(sim):
    sc = load_scenario("scenario1")
    sender, same, other = _link(sim.ports[0], 250), _link(sim.ports[0]), _link(sim.ports[1])
    try:
        a = announcement_for(sc.world.threats[0], sc.world.frame, threat_id=77)
        send_announcement(sender.mav, a)
        for conn in (same, other):                  # the sender's vehicle and another one
            lis = ThreatListener()
            msgs = _hear(conn, lis)
            assert lis.known and lis.known[77].name == sc.world.threats[0].name, msgs
            assert msgs[0].get_srcSystem() == 250 and msgs[0].payload_type == PAYLOAD_TYPE
        assert sender.recv_match(type="TUNNEL", blocking=True, timeout=0.3) is None   # not echoed
    finally:
        for c in (sender, same, other):
            c.close()


def test_threat_announce_command_reaches_a_listener_and_writes_the_fence(sim, tmp_path, capsys):
    listener_conn = _link(sim.ports[1])
    try:
        proc = subprocess.Popen([sys.executable, "-m", "mission_planner.cli", "threat", "announce",
                                 "--connect", f"udpout://127.0.0.1:{sim.ports[0]}", "--kind", "aaa",
                                 "--center-m", "4000,6000,0", "--radius-m", "800", "--height-m", "2500",
                                 "--scenario", "scenario1", "--name", "POP1", "--repeat", "3",
                                 "--interval-s", "0.05", "--fence", "1"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lis = ThreatListener()
        end = time.monotonic() + 120.0               # hang guard
        while proc.poll() is None and time.monotonic() < end:
            _hear(listener_conn, lis, 0.2)             # keep reading: the telemetry would fill the socket
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        _hear(listener_conn, lis)
        (a,) = lis.known.values()
        t = a.to_threat(load_scenario("scenario1").world.frame)
        assert t.name == "POP1" and t.kind == "aaa" and abs(t.center[0] - 4000) < 0.5 and t.height == 2500
        fence = sim.vehicle(1).mission.stored[FENCE]
        assert len(fence) == 1 and fence[0].command == 5004 and fence[0].param1 == 800
        from mission_planner.cli import main      # bad input: refused before any connection
        assert main(["threat", "announce", "--connect", "udpout://127.0.0.1:9", "--kind", "aaa",
                     "--center-m", "1,2,0", "--radius-m", "800", "--scenario", "scenario1"]) == 2
        assert "--height-m" in capsys.readouterr().err
    finally:
        listener_conn.close()


def _follower_sees(log: Path, threat, after_s: float) -> bool:
    """From the follower's log: after ``after_s`` its nearest threat is ``threat`` whenever that
    is the nearest one (the APF's world holds the announced threat)."""
    import csv

    import numpy as np

    rows = [r for r in csv.DictReader(open(log)) if float(r["t_s"]) >= after_s]
    assert rows, log
    for r in rows:
        p = np.array([float(r["x"]), float(r["y"]), float(r["z"])])
        if float(r["nearest_threat_m"]) > float(threat.signed_distance(p)) + 1.0:
            return False
    return True


@pytest.fixture(scope="module")
def popup_demo(request, tmp_path_factory):
    """The AAA pop-up closed loop (`demo`, 3 followers, lock-step), started in the background by
    the first test that asks: the `lead` test below runs its own lock-step loop meanwhile (each
    on its own sim clock, so neither result depends on the other's load). Not started when its
    test is not selected."""
    runs = LockstepRuns(tmp_path_factory.mktemp("popup-demo"), workers=1)
    folder = runs.root / "case"
    folder.mkdir()
    path = popup_scenario(folder, "aaa", 1000.0)
    if any(it.module is request.module and it.originalname == "test_closed_loop_aaa_popup_on_the_route_three_followers"
           for it in request.session.items):
        runs.submit("aaa-1000", lambda: [sys.executable, "-m", "mission_planner.cli", "demo", str(path),
                                         "--followers", "3", "--out", str(runs.out("aaa-1000")),
                                         "--base-port", str(free_udp_port_block(4)), "--no-plots"], timeout_s=900)
    yield runs, path
    runs.close()


@pytest.mark.sitl
@pytest.mark.slow
def test_lead_command_holds_when_an_announced_threat_covers_the_goal(tmp_path, popup_demo):
    """`mission-planner lead --lockstep` on sitl-sim, a radar over the goal injected with
    `mission-planner threat announce`: no safe path, so the leader holds clear of it (exit 1).
    (``popup_demo`` only starts the next test's closed loop beside this one.)"""
    import numpy as np

    from mission_planner.procs import Children

    path = popup_scenario(tmp_path, "radar", 2500.0, block=True)
    sc = load_scenario(path)
    pop = sc.popups[0].threat
    # the popup is announced by hand here: the scenario without it is what `lead` knows
    known = tmp_path / "known.toml"
    known.write_text(path.read_text().split("\n[[threats]]\nkind = \"radar\"\nname = \"P1\"")[0])
    lat, lon, _ = sc.world.frame.to_geodetic(np.array([sc.start[0], sc.start[1], 0.0]))
    port = free_udp_port_block(1)
    url = f"udpout://127.0.0.1:{port}"
    with Children() as kids:
        sim = kids.start("sitl-sim", [sys.executable, "-m", "sitl_sim.cli", "--vehicles", "1", "--base-port", str(port),
                                      "--flavour", "px4", f"--home={lat:.9f},{lon:.9f},{HOME[2]:.3f},0",
                                      "--lockstep", "1:1", "--boot-ready"])
        sim.wait_for_line("ready", timeout_s=120.0)
        # copies for a long while from before `lead` is up: it acts on one once airborne
        ann = kids.start("announce", [sys.executable, "-m", "mission_planner.cli", "threat", "announce",
                                      "--connect", url, "--kind", "radar",
                                      f"--center-m={pop.center[0]:g},{pop.center[1]:g},0",
                                      "--radius-m", f"{pop.radius:g}", "--scenario", str(known), "--name", "P1",
                                      "--repeat", "600", "--interval-s", "0.1"])
        lead = subprocess.run([sys.executable, "-m", "mission_planner.cli", "lead", "--connect", url,
                               "--scenario", str(known), "--lockstep", "--max-sim-s", "600"],
                              capture_output=True, text=True, timeout=300)
        kids.stop(ann)
    out, err = lead.stdout, lead.stderr
    assert lead.returncode == 1, err
    rep = json.loads(out.strip().splitlines()[-1])
    assert rep["holding"] and not rep["completed"]
    (rp,) = rep["replans"]
    assert not rp["ok"] and "goal within" in rp["reason"] and rp["threat"] == "P1"


@pytest.mark.sitl
@pytest.mark.slow
def test_closed_loop_aaa_popup_on_the_route_three_followers(popup_demo):
    """The formation forms up before the pop-up appears (the demo's default form-up, which a
    replan ends if it comes first), so every follower is in its slot when it has to avoid it."""
    runs, path = popup_demo
    _, rep = runs.take("aaa-1000")               # exit 0, no SITL handler error, no process left
    assert rep["mission_completed"] and not rep["holding"]
    assert rep["form_up"] is not None
    assert rep["threat_entries"] == 0
    (rp,) = rep["replans"]
    assert rp["ok"] and rp["threat"] == "P1" and rp["items"] >= 3
    assert rp["upload_sim_s"] <= 1.0               # lock-step: the clock waits for the replan
    # CPU time: a loaded machine inflates the wall figure (reported as plan_ms), not this one
    (rt,) = rep["timing"]["replans"]              # wall-clock figures: under timing
    assert 0 < rt["plan_cpu_ms"] < 1000 and rt["plan_ms"] > 0 and rt["upload_ms"] > 0
    (pop,) = rep["popups"]
    assert pop["known_sim_s"] - pop["appears_sim_s"] <= 1.0
    for ac in pop["aircraft"]:
        assert ac["entries"] == 0
    for f in pop["aircraft"][1:]:
        assert f["ok"] or "could_not" in f, f
    assert all(f["joined"] for f in rep["followers"])
    # ... and joined before the pop-up was known: the form-up came first
    assert all(f["join_time_s"] <= pop["known_sim_s"] for f in rep["followers"]), rep["followers"]
    # every follower took the announced threat into its field at once (by its next tick)
    threat = load_scenario(path).popups[0].threat
    for i in range(3):
        assert _follower_sees(runs.out("aaa-1000") / f"follower{i + 1}.csv", threat, pop["known_sim_s"] + 0.2), i
