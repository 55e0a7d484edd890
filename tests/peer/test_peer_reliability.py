"""The default mission client through the lossy relay against the real ArduPlane and PX4 SITL.

Topology (both autopilots push their MAVLink link to a UDP port, so the relay sits there)::

    autopilot --UDP--> relay (30 % loss each way, 5 % dup, 5 % reorder) --UDP--> our udpin port

* ArduPlane: started with ``--serial1 udpclient:127.0.0.1:<relay port>`` (a second MAVLink link
  besides its TCP SERIAL0, which it needs a client on before it boots; that clean TCP link is
  the judge's).
* PX4: its API link sends to UDP 14540+N; the relay listens there. The judge listens on its GCS
  link (``PX4_GCS_PORT``), which bypasses the relay.

Each trial: ``upload_and_verify`` of a planned ~60-item mission (altitudes shifted per trial)
with the default ``PymavlinkMissionClient`` through the relay, then a second download through
the relay and one over the judge's clean link. A trial is a *transfer success* when every item
was acknowledged, both lossy downloads and the clean one are identical, and the clean one
equals what the storage model says the family keeps of the items sent.

The verdict is the storage model's: the clean download must equal what the autopilot family
stores of the items sent (``Autopilot.normalise``), the same check ``upload_and_verify`` makes.

Full run as a command (figures in docs/reliability.md), the one copy of this measurement::

    python -m tests.peer.test_peer_reliability --autopilot arduplane --trials 20 --items 100
    python -m tests.peer.test_peer_reliability --autopilot px4 --trials 20 --items 100

Exit 0 when at least ``trials - 1`` trials succeeded and none was a false success, 1 otherwise,
2 when the autopilot is absent. Instances are picked like the fixtures pick them (the first free
one), so the command can run beside the test suite's peer tests.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
import peers  # noqa: E402
from udp_relay import LinkProfile, UdpRelay  # noqa: E402

from mission_planner.errors import MissionPlannerError  # noqa: E402
from mission_planner.frames import GeoPoint, LocalFrame  # noqa: E402
from mission_planner.mavlink.link import connect_pymavlink, wait_heartbeat  # noqa: E402
from mission_planner.autopilots import by_name  # noqa: E402
from mission_planner.mavlink.mission_transfer import (PymavlinkMissionClient,  # noqa: E402
                                                      TransferConfig, differences,
                                                      upload_and_verify)
from mission_planner.mission import MissionItem, mission_from_waypoints  # noqa: E402

HOME = (-35.363261, 149.165230, 584.0, 353.0)
LOSS = LinkProfile(drop=0.30, duplicate=0.05, reorder=0.05, reorder_delay_s=0.05)
#: Speed-up per autopilot. Both run their protocol timeouts in sim time; PX4 leaves a transfer
#: after 5 sim-s without a message ("Operation timeout"), which at 5x is 1 s of wall clock --
#: less than our timeout on a slow, loaded link -- so PX4 runs in real time, as it flies.
SPEEDUP = {"arduplane": 5.0, "px4": 1.0}
VERBOSE = False


# ------------------------------------------------------------------ the verdict
def stored_differences(kind: str, sent: Sequence[MissionItem], got: Sequence[MissionItem]) -> list[str]:
    """What the vehicle holds against what its family's storage model says it keeps of ``sent``
    (the verify ``mission-planner upload`` uses)."""
    ap = by_name("ardupilot" if kind == "arduplane" else "px4")
    return differences(ap.normalise(sent), got, home_at_seq0=ap.home_at_seq0)


def mismatch(a: Sequence[MissionItem], b: Sequence[MissionItem], *,
             home_at_seq0: bool = False) -> str:
    """Two downloads of one stored mission must be identical field by field (``current``
    aside, NaN = NaN; ArduPilot's home at seq 0 is the vehicle's own and moves): '' if so."""
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} items"
    for x, y in zip(a, b):
        if home_at_seq0 and x.seq == 0:
            continue
        fx = (x.seq, x.frame, x.command, x.autocontinue, x.x, x.y)
        fy = (y.seq, y.frame, y.command, y.autocontinue, y.x, y.y)
        px = np.array([*x.params, x.z], dtype=np.float32)
        py = np.array([*y.params, y.z], dtype=np.float32)
        if fx != fy or not np.array_equal(px, py, equal_nan=True):
            return f"item {x.seq}: {x} vs {y}"
    return ""


def planned_mission(kind: str, variant: int, n_items: int) -> list[MissionItem]:
    """A planned mission near HOME of ``n_items`` in the autopilot's layout."""
    frame = LocalFrame(GeoPoint(*HOME[:3]))
    flavour = "ardupilot" if kind == "arduplane" else "px4"
    extra = 4 if flavour == "ardupilot" else 3          # home, takeoff, speed, loiter-to-alt / end
    n_wp = n_items - extra
    rng = np.random.default_rng(7)
    t = np.linspace(0, 2 * np.pi, n_wp, endpoint=False)
    wp = np.column_stack([1500 * np.cos(t) + rng.uniform(-50, 50, n_wp),
                          1500 * np.sin(t) + 1800 + rng.uniform(-50, 50, n_wp),
                          rng.uniform(120, 400, n_wp).round() + variant])
    items = mission_from_waypoints(wp, frame, cruise_mps=22.0).for_flavour(flavour)
    return items


# ------------------------------------------------------------------ one booted autopilot
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LossyPeer:
    """A real autopilot, a relay in front of its UDP link, a lossy client and a clean judge."""

    def __init__(self, kind: str, start: Callable[..., peers.PeerSITL],
                 speedup: float | None = None, seed: int = 0) -> None:
        speedup = SPEEDUP[kind] if speedup is None else speedup
        self.kind = kind
        client_port = _free_udp_port()
        if kind == "arduplane":
            relay_port = _free_udp_port()
            self.relay = UdpRelay(("127.0.0.1", client_port), up=LOSS, down=LOSS, seed=seed,
                                  listen_port=relay_port).start()
            self.sitl = start(speedup=speedup,
                              extra_args=("--serial1", f"udpclient:127.0.0.1:{relay_port}"))
            self.judge_conn = peers.connect(self.sitl)           # TCP SERIAL0: makes it boot
        else:
            self.sitl = start(speedup=speedup)
            self.relay = UdpRelay(("127.0.0.1", client_port), up=LOSS, down=LOSS, seed=seed,
                                  listen_port=14540 + self.sitl.instance).start()
            from pymavlink import mavutil
            self.judge_conn = mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{self.sitl.extra['gcs_port']}", source_system=246)
            peers.wait_heartbeat(self.judge_conn, self.sitl.sysid, 60, self.sitl)
        self.sysid = self.sitl.sysid
        # The judge's link is not under test: no telemetry on it (ArduPlane would otherwise
        # fill the unread TCP stream and stall its answers there).
        self.judge_conn.mav.request_data_stream_send(self.sysid, 1, 0, 0, 0)
        self.conn = connect_pymavlink(f"udpin://127.0.0.1:{client_port}")
        wait_heartbeat(self.conn, self.sysid, timeout=60.0)
        self.judge = PymavlinkMissionClient(self.judge_conn, self.sysid,
                                            config=TransferConfig(overall_timeout_s=10.0))
        self.home_at_seq0 = kind == "arduplane"

    def warm_up(self, n_items: int, timeout_s: float = 60.0) -> None:
        """Upload over the clean link until the autopilot accepts (ArduPlane answers NO_SPACE
        for a few seconds after boot)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.judge.upload(planned_mission(self.kind, -1, n_items))
                return
            except MissionPlannerError:
                if time.monotonic() > deadline or not self.sitl.alive():
                    raise
                time.sleep(1.0)

    def close(self) -> None:
        self.conn.close()
        self.judge_conn.close()
        self.relay.close()
        self.sitl.stop()


@dataclass
class PeerTrial:
    seed: int
    ok: bool
    wall_s: float
    why: str = ""


@dataclass
class PeerSummary:
    kind: str
    n_items: int
    trials: list[PeerTrial] = field(default_factory=list)

    @property
    def successes(self) -> int:
        return sum(t.ok for t in self.trials)

    def table(self) -> str:
        ok = [t.wall_s for t in self.trials if t.ok]
        med = float(np.median(ok)) if ok else float("nan")
        lines = [f"{self.kind}: {len(self.trials)} trials of {self.n_items} items, loss "
                 f"{LOSS.drop:.0%} each way, dup {LOSS.duplicate:.0%}, reorder {LOSS.reorder:.0%}: "
                 f"{self.successes} transfer successes; wall per upload + 2 downloads p50 "
                 f"{med:.1f} s, max {max(ok) if ok else float('nan'):.1f} s"]
        lines += [f"  trial {t.seed}: {t.why}" for t in self.trials if not t.ok]
        return "\n".join(lines)


def _drain(conn, quiet_s: float = 0.2, at_most_s: float = 3.0) -> None:
    """Read what is queued on ``conn`` until it has been quiet for ``quiet_s`` (a link that
    keeps streaming telemetry: for ``at_most_s``)."""
    t0 = last = time.monotonic()
    while time.monotonic() - last < quiet_s and time.monotonic() - t0 < at_most_s:
        if conn.recv_match(blocking=True, timeout=quiet_s) is not None:
            last = time.monotonic()


def trial(peer: LossyPeer, seed: int, n_items: int) -> PeerTrial:
    """One upload + verify and a second download through the relay; the judge's download."""
    sent = planned_mission(peer.kind, seed, n_items)
    t0 = time.monotonic()
    say = (lambda m: print(f"  [{time.monotonic() - t0:6.1f} s] {m}", file=sys.stderr,
                           flush=True)) if VERBOSE else None
    client = PymavlinkMissionClient(peer.conn, peer.sysid, progress=say)
    autopilot = by_name("ardupilot" if peer.kind == "arduplane" else "px4")
    try:
        first = upload_and_verify(client, sent, autopilot=autopilot, attempts=3, progress=say)
        second = client.download()
    except MissionPlannerError as e:
        return PeerTrial(seed, False, time.monotonic() - t0, f"exit {e.exit_code}: {e}")
    wall = time.monotonic() - t0
    _drain(peer.judge_conn)
    try:
        clean = peer.judge.download()
    except MissionPlannerError as e:
        return PeerTrial(seed, False, wall, f"judge's clean download failed: {e}")
    h = peer.home_at_seq0
    why = mismatch(first, second, home_at_seq0=h) or mismatch(first, clean, home_at_seq0=h)
    if why:
        return PeerTrial(seed, False, wall, f"downloads differ: {why}")
    lines = stored_differences(peer.kind, sent, clean)
    if lines:
        return PeerTrial(seed, False, wall, "FALSE SUCCESS: " + "; ".join(lines[:3]))
    return PeerTrial(seed, True, wall)


def run(kind: str, start: Callable[..., peers.PeerSITL], trials: int, n_items: int,
        speedup: float | None = None, seed0: int = 0) -> PeerSummary:
    peer = LossyPeer(kind, start, speedup=speedup, seed=seed0)
    out = PeerSummary(kind, n_items)
    try:
        peer.warm_up(n_items)
        for s in range(seed0, seed0 + trials):
            t = trial(peer, s, n_items)
            out.trials.append(t)
            print(f"  {kind} trial {s}: {'ok' if t.ok else t.why} ({t.wall_s:.1f} s)",
                  file=sys.stderr, flush=True)
    finally:
        peer.close()
    return out


def _assert(summary: PeerSummary, trials: int) -> None:
    print("\n" + summary.table())
    assert len(summary.trials) == trials
    assert not any("FALSE SUCCESS" in t.why for t in summary.trials), summary.table()
    assert summary.successes >= trials - 1, summary.table()


#: CI size (3 trials of 20 items: ~3-15 s wall a trial on a loaded 2-core machine); the full
#: 20 x 100 run is the command in the module doc, or PEER_RELIABILITY_TRIALS / _ITEMS in the suite.
CI_TRIALS = int(os.environ.get("PEER_RELIABILITY_TRIALS", "2"))
CI_ITEMS = int(os.environ.get("PEER_RELIABILITY_ITEMS", "20"))


@pytest.fixture(scope="module")
def px4_trials(request):
    """PX4's trials in a background thread, started by the first test that asks (the ArduPlane
    one runs its own meanwhile): both are real time and spend their wall time waiting on the lossy
    link (a fifth of a core between them), so side by side they take the time of the longer.
    None when PX4 is absent or its test is not selected."""
    wanted = any(it.module is request.module and it.originalname == "test_px4_lossy_upload_and_verify"
                 for it in request.session.items)
    if peers.find("px4") is None or not wanted:
        yield None
        return
    from concurrent.futures import ThreadPoolExecutor
    started: list[peers.PeerSITL] = []

    def start(**kw) -> peers.PeerSITL:
        kw.setdefault("home", HOME[:3])
        p = peers.start_px4(**kw)
        started.append(p)
        return p
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="px4-trials")
    future = pool.submit(run, "px4", start, CI_TRIALS, CI_ITEMS)
    yield future
    pool.shutdown(wait=True)
    for p in started:
        p.stop()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_arduplane_lossy_upload_and_verify(arduplane_sitl, px4_trials):
    _assert(run("arduplane", arduplane_sitl, trials=CI_TRIALS, n_items=CI_ITEMS), CI_TRIALS)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_px4_lossy_upload_and_verify(px4_trials):
    if px4_trials is None:
        pytest.skip(peers.missing_reason("px4"))
    _assert(px4_trials.result(timeout=800), CI_TRIALS)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", "--kind", dest="kind", choices=("arduplane", "px4"),
                    required=True)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--items", type=int, default=100)
    ap.add_argument("--speedup", type=float, default=None,
                    help="autopilot speed-up (default: 5 for ArduPlane, 1 for PX4)")
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the per-trial figures as JSON")
    ap.add_argument("-v", "--verbose", action="store_true", help="the client's progress on stderr")
    a = ap.parse_args(argv)
    if a.trials < 1 or a.items < 10:
        ap.error("--trials must be >= 1 and --items >= 10")
    global VERBOSE
    VERBOSE = a.verbose
    if peers.find(a.kind) is None:
        print(peers.missing_reason(a.kind), file=sys.stderr)
        return 2
    start = peers.start_arduplane if a.kind == "arduplane" else peers.start_px4
    kw = {"home": HOME} if a.kind == "arduplane" else {"home": HOME[:3]}
    s = run(a.kind, lambda **k: start(**kw, **k), a.trials, a.items, a.speedup, a.seed0)
    print(s.table(), flush=True)
    false = sum("FALSE SUCCESS" in t.why for t in s.trials)
    if a.json:
        Path(a.json).write_text(json.dumps(
            {"autopilot": a.kind, "trials": a.trials, "items": a.items, "successes": s.successes,
             "false_successes": false,
             "per_trial": [{"seed": t.seed, "ok": t.ok, "wall_s": round(t.wall_s, 2), "why": t.why}
                           for t in s.trials]}, indent=1))
    return 0 if s.successes >= a.trials - 1 and false == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
