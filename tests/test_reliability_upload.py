"""Mission upload under faults, through the lossy relay (tests/udp_relay.py) against sitl_sim.

Each trial: a fresh relay (30 % loss each way, 5 % duplication, 5 % reordering, seeded), a fresh
pymavlink connection through it, ``upload_and_verify`` of a 100-item mission -- the pieces the
``upload`` command is made of -- then a download over a clean link (straight to the vehicle's
port) to judge the outcome:

* success: the client said "verified" and the clean download equals what was sent;
* false success: the client said "verified" and the vehicle holds anything else (must be 0);
* failure: a ``MissionPlannerError`` with a one-line message and exit code 4 or 5, and the vehicle
  holds exactly its previous mission or exactly the new one -- never a mix, never a prefix.

Every trial uploads a mission different from the one the vehicle holds (altitudes shifted by the
seed), so "previous" and "new" can be told apart.

Two clients are compared: ``default`` (``TransferConfig()``, what ``mission-planner upload``,
``download`` and the demo use: timeouts from the measured round trip, retries sized to the
measured loss, partial-download resume) and ``guide`` (``GUIDE_FIXED``: the MAVLink guide's fixed
250 ms / 5 resends / 1.5 s, the client's default before).

Determinism and speed: the simulator is lock-stepped and everything runs in one thread. The
client's protocol clock is the simulator's clock, and whenever the client would block
(``LockstepConn.recv_match``) the world moves on: relay pump, vehicle poll, relay pump, and only
when nothing is in flight one physics step. Loopback UDP delivers synchronously, so the counts
below depend only on the seeds, not on the machine's load. Times are sim seconds.

``--cli N`` instead runs N real ``mission-planner upload`` processes in parallel, each through
its own threaded relay to its own vehicle of a free-running ``Simulator`` (``--speedup``), in
wall-clock time as a user would, and judges each the same way.

Run the full table by hand::

    python -m tests.test_reliability_upload --trials 100
    python -m tests.test_reliability_upload --cli 5 --speedup 1
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lockstep_world import LockstepConn, World  # noqa: E402,F401  (World: also used by other tests)
from udp_relay import LinkProfile, UdpRelay  # noqa: E402

from mission_planner.errors import MissionPlannerError  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.autopilots import PX4  # noqa: E402
from mission_planner.mavlink.mission_transfer import (GUIDE_FIXED,  # noqa: E402
                                                      PymavlinkMissionClient, TransferConfig,
                                                      differences, upload_and_verify)
from mission_planner.mission import MissionItem, mission_from_waypoints  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402

HOME = (47.397742, 8.545594, 488.0, 0.0)
DT = 0.05                 # physics step (sim s): the protocol clock's resolution
LOSS = LinkProfile(drop=0.30, duplicate=0.05, reorder=0.05, reorder_delay_s=0.05)
#: What ``mission-planner upload`` uses.
DEFAULT = TransferConfig()
#: The MAVLink guide's fixed timing (the default before link adaptation), for comparison.
GUIDE = GUIDE_FIXED
CONFIGS = {"default": DEFAULT, "guide": GUIDE}
_STREAMS_OFF = ("SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE",
                "VFR_HUD", "HOME_POSITION", "MISSION_CURRENT", "EXTENDED_SYS_STATE")


def mission_items(variant: int, n_items: int = 100) -> list[MissionItem]:
    """A ``n_items`` PX4-layout mission (takeoff, speed, waypoints, loiter); ``variant`` shifts
    every altitude so that two variants never compare equal."""
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    n_wp = n_items - 3
    rng = np.random.default_rng(1)
    wp = np.column_stack([np.linspace(1000, 9000, n_wp), np.linspace(2000, 16000, n_wp),
                          rng.uniform(300, 2000, n_wp) + 0.5 * variant])
    items = mission_from_waypoints(wp, frame, cruise_mps=60.0).for_flavour("px4")
    assert len(items) == n_items
    return items


@dataclass
class Trial:
    seed: int
    outcome: str                   # success | false-success | failure
    sim_s: float
    wall_s: float
    error: str = ""
    exit_code: int = 0
    vehicle_holds: str = ""        # new | previous | other (after a failure)
    dropped: int = 0
    duplicated: int = 0


@dataclass
class Summary:
    config: str
    trials: list[Trial] = field(default_factory=list)
    items: int = 100

    def count(self, outcome: str) -> int:
        return sum(t.outcome == outcome for t in self.trials)

    def table(self) -> str:
        ok = [t.sim_s for t in self.trials if t.outcome == "success"]
        q = (lambda p: np.percentile(ok, p)) if ok else (lambda p: float("nan"))
        held = {k: sum(t.vehicle_holds == k for t in self.trials if t.outcome == "failure")
                for k in ("previous", "new", "other")}
        codes = sorted({t.exit_code for t in self.trials if t.outcome == "failure"})
        lines = [
            f"config {self.config}: {len(self.trials)} trials, {self.items} items, loss {LOSS.drop:.0%} each "
            f"way, dup {LOSS.duplicate:.0%}, reorder {LOSS.reorder:.0%}",
            f"  successes {self.count('success')}  failures {self.count('failure')}  "
            f"false successes {self.count('false-success')}",
            f"  failures left the vehicle holding: previous mission {held['previous']}, the new "
            f"one {held['new']}, anything else {held['other']}; exit codes {codes}",
            f"  upload+verify time of successes (sim s): min {q(0):.1f}  p50 {q(50):.1f}  "
            f"p90 {q(90):.1f}  max {q(100):.1f}  (wall p50 "
            f"{statistics.median([t.wall_s for t in self.trials if t.outcome == 'success'] or [0]):.2f} s)",
        ]
        kinds: dict[str, int] = {}
        for t in self.trials:
            if t.outcome == "failure":
                k = re.sub(r"\d+(\.\d+)?", "N", re.sub(r"udpout://[\d.:]+", "URL", t.error))
                kinds[k] = kinds.get(k, 0) + 1
        for k, c in sorted(kinds.items(), key=lambda kv: -kv[1])[:4]:
            lines.append(f"  {c:3d} x {k}")
        return "\n".join(lines)


class Bench:
    """One lock-stepped vehicle and a clean (direct, lossless) link to it for the verdicts."""

    def __init__(self) -> None:
        self.sim = Simulator([VehicleConfig(home=HOME)], lockstep=True, base_port=0, dt=DT)
        self.world = World(self.sim)
        self.vehicle = self.sim.vehicles[0]
        conn = connect_pymavlink(f"udpout://127.0.0.1:{self.vehicle.port}")
        lc = LockstepConn(conn, self.world)
        wait_heartbeat(lc, 1, timeout=5.0, clock=self.world.clock)
        for name in _STREAMS_OFF:       # the CPU goes to the protocol, not to parsing telemetry
            conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), -1, 0, 0, 0, 0, 0)
        self.world.run_for(0.5)
        self.clean = PymavlinkMissionClient(lc, 1, config=TransferConfig(overall_timeout_s=5.0),
                                            clock=self.world.clock)
        self.clean.upload(mission_items(-1))

    def close(self) -> None:
        self.clean.conn.close()
        self.sim.close()

    def trial(self, seed: int, config: TransferConfig) -> Trial:
        w, v = self.world, self.vehicle
        previous = self.clean.download()
        items = mission_items(seed)
        while v.mission.uploading:           # an earlier trial's transfer still being cancelled
            w.step()
        s0, w0 = w.clock(), time.perf_counter()
        relay = UdpRelay(("127.0.0.1", v.port), up=LOSS, down=LOSS, seed=seed, clock=w.clock)
        w.relays.append(relay)
        conn = connect_pymavlink(relay.url)
        error, code = "", 0
        try:
            lc = LockstepConn(conn, w)
            wait_heartbeat(lc, 1, timeout=10.0, clock=w.clock)
            upload_and_verify(PymavlinkMissionClient(lc, 1, config=config, clock=w.clock), items,
                              autopilot=PX4(), attempts=3)
        except MissionPlannerError as e:
            error, code = str(e), e.exit_code
        finally:
            conn.close()
            w.relays.remove(relay)
            st = relay.stats
            relay.close()
        sim_s, wall_s = w.clock() - s0, time.perf_counter() - w0
        held = self.clean.download()
        t = Trial(seed, "", sim_s, wall_s, error, code,
                  dropped=st["up"].dropped + st["down"].dropped,
                  duplicated=st["up"].duplicated + st["down"].duplicated)
        stored = PX4().normalise(items)        # what the (PX4-flavoured) vehicle keeps of them
        if not error:
            t.outcome = "success" if differences(stored, held) == [] else "false-success"
        else:
            t.outcome = "failure"
            t.vehicle_holds = ("new" if differences(stored, held) == [] else
                               "previous" if differences(previous, held) == [] else "other")
        return t


def run_trials(n: int, config: TransferConfig, name: str, seed0: int = 0) -> Summary:
    """``n`` seeded trials, one after the other on one vehicle; progress on stderr."""
    bench = Bench()
    out = Summary(name)
    try:
        for seed in range(seed0, seed0 + n):
            out.trials.append(bench.trial(seed, config))
            if len(out.trials) % 10 == 0:
                print(f"  {name}: {len(out.trials)}/{n} trials", file=sys.stderr, flush=True)
    finally:
        bench.close()
    return out


def _check(summary: Summary) -> None:
    assert summary.count("false-success") == 0, [t for t in summary.trials if t.outcome == "false-success"]
    for t in summary.trials:
        if t.outcome != "failure":
            continue
        assert t.exit_code in (4, 5), t
        assert "\n" not in t.error and ("upload" in t.error or "download" in t.error
                                        or "verify" in t.error or "HEARTBEAT" in t.error), t
        assert t.vehicle_holds in ("previous", "new"), t      # nothing lost, nothing mixed


#: trials per client in the suite; the issue-sized table is ``python -m tests.test_reliability_upload
#: --trials 100`` (or RELIABILITY_TRIALS=100 for these tests)
TRIALS = int(os.environ.get("RELIABILITY_TRIALS", "20"))


@pytest.mark.sitl
@pytest.mark.timeout(1800)          # ~5 s of CPU per 20 trials; minutes of wall on a shared machine
def test_lossy_uploads_default_client():
    """Seeded trials of the default client: at most 1 % failed (at least 19 of 20), 0 false successes."""
    s = run_trials(TRIALS, DEFAULT, "default")
    print("\n" + s.table())
    _check(s)
    assert len(s.trials) == TRIALS
    assert s.count("success") >= TRIALS - max(1, TRIALS // 100), s.table()


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_lossy_uploads_guide_timing_fails_cleanly():
    """The guide's fixed timing at this loss: many failures (the harness can tell the clients
    apart: 58/100 verified over 100 trials), every one clean, none false."""
    s = run_trials(TRIALS, GUIDE, "guide")
    print("\n" + s.table())
    _check(s)
    assert s.count("success") <= 0.8 * TRIALS, s.table()


@pytest.mark.sitl
def test_trials_are_deterministic():
    """Same seed, same fate: the lock-stepped relay and vehicle make a trial reproducible."""
    a = run_trials(3, DEFAULT, "a", seed0=40)
    b = run_trials(3, DEFAULT, "b", seed0=40)
    def fate(s: Summary) -> list:
        return [(t.outcome, t.sim_s, t.dropped, re.sub(r"127.0.0.1:\d+", "", t.error)) for t in s.trials]
    assert fate(a) == fate(b)
    assert all(t.dropped > 0 for t in a.trials)


# ------------------------------------------------------------------ real processes, wall clock
def run_cli(n: int, speedup: float, seed0: int = 0, attempts: int = 3, n_items: int = 100) -> Summary:
    """``n`` parallel ``mission-planner upload`` processes of ``n_items`` items, each through its
    own threaded relay (``LOSS``) to its own vehicle of a free-running simulator at ``speedup``."""
    import subprocess
    import tempfile

    from mission_planner.mission import Mission
    from mission_planner.mission_files import write_mission
    from sitl_sim.vehicle import spaced_home

    sim = Simulator([VehicleConfig(home=spaced_home(HOME, i, 200.0)) for i in range(n)],
                    speedup=speedup, base_port=0)
    sim.start()
    out = Summary(f"cli x{n} at speed-up {speedup:g}", items=n_items)
    relays, procs, clean = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for i, v in enumerate(sim.vehicles):
                conn = connect_pymavlink(f"udpout://127.0.0.1:{v.port}")
                wait_heartbeat(conn, v.sysid, timeout=10.0)
                c = PymavlinkMissionClient(conn, v.sysid, config=TransferConfig(overall_timeout_s=5.0))
                c.upload(mission_items(-1, n_items))
                clean.append(c)
            t0 = time.perf_counter()
            for i, v in enumerate(sim.vehicles):
                items = mission_items(seed0 + i, n_items)
                path = Path(tmp) / f"m{i}.plan"
                write_mission(Mission.from_flavour(items, "px4"), path)
                relay = UdpRelay(("127.0.0.1", v.port), up=LOSS, down=LOSS, seed=seed0 + i).start()
                relays.append(relay)
                procs.append((items, subprocess.Popen(
                    [sys.executable, "-m", "mission_planner.cli", "upload", str(path), "--connect",
                     relay.url, "--sysid", str(v.sysid), "--attempts", str(attempts)],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
            for i, (items, p) in enumerate(procs):
                so, se = p.communicate(timeout=900)
                wall = time.perf_counter() - t0
                held = clean[i].download()
                err = "" if p.returncode == 0 else (se.strip().splitlines() or ["?"])[-1]
                t = Trial(seed0 + i, "", wall * speedup, wall, err, p.returncode)
                stored, previous = PX4().normalise(items), PX4().normalise(mission_items(-1, n_items))
                if p.returncode == 0:
                    assert "uploaded and verified" in so, so
                    t.outcome = "success" if differences(stored, held) == [] else "false-success"
                else:
                    t.outcome = "failure"
                    t.vehicle_holds = ("new" if differences(stored, held) == [] else
                                       "previous" if differences(previous, held) == []
                                       else "other")
                out.trials.append(t)
        finally:
            for _, p in procs:
                if p.poll() is None:
                    p.kill()
            for r in relays:
                r.close()
            for c in clean:
                c.conn.close()
            sim.close()
    return out


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_parallel_cli_uploads_through_lossy_links():
    """As a user would: 3 `mission-planner upload` processes at once, 30 % loss each way,
    40 items each in the suite (100 with ``--cli 3``), wall-clock timeouts, the vehicles in real time (at speed-up 5 sitl_sim
    cancels an upload after 0.5 s of wall-clock silence, which a machine shared with other
    work does not always give a client process)."""
    s = run_cli(3, speedup=1.0, n_items=40)
    print("\n" + s.table())
    assert s.count("false-success") == 0
    assert s.count("success") == 3, s.table()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--config", choices=("default", "guide", "both"), default="both")
    ap.add_argument("--cli", type=int, default=0, metavar="N",
                    help="instead: N parallel `mission-planner upload` processes, wall clock")
    ap.add_argument("--speedup", type=float, default=1.0, help="simulator speed-up for --cli")
    a = ap.parse_args(argv)
    if a.cli:
        s = run_cli(a.cli, a.speedup, a.seed0)
        print(s.table(), flush=True)
        return 0 if s.count("false-success") == 0 else 1
    false = 0
    for name, cfg in CONFIGS.items():
        if a.config in (name, "both"):
            s = run_trials(a.trials, cfg, name, seed0=a.seed0)
            print(s.table(), flush=True)
            false += s.count("false-success")
    return 0 if false == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
