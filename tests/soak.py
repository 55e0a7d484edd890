"""Soak: one simulator, a leader and 8 followers, 8 in-process ``Follower`` loops, for hours of
sim time. Lock-step by default (every follower gates the clock every 0.1 sim-s, so a loaded
machine slows the run but changes nothing in it); ``--speedup K`` runs paced instead. Measures
the process's RSS and, per window of sim time, the rates that would decay if anything leaked
or clogged: APF ticks per follower, messages each vehicle received (setpoints) and sent
(telemetry), and the wall speed-up. "Nothing lost": no follower reported leader telemetry lost,
no lock-step participant was dropped, the simulator thread and every follower loop survived.

    nice -n 10 python -m tests.soak --sim-hours 2          # the full run (prints a table)

The CI variant is tests/test_soak.py.
"""
from __future__ import annotations

import argparse
import asyncio
import io
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mission_planner.follower import Follower, FollowerConfig  # noqa: E402
from sitl_sim import Simulator, VehicleConfig  # noqa: E402
from sitl_sim.faults import handler_errors  # noqa: E402
from sitl_sim.simulator import LockstepGate  # noqa: E402

# wall-clock guard scale for followers in lock-step, as ``follow --lockstep`` uses
LOCKSTEP_WAIT_SPEEDUP = 20.0

HOME = (47.397742, 8.545594, 488.0, 0.0)
FOLLOWERS = 8


@dataclass
class Window:
    t0: float
    t1: float
    rss_mb: float
    ticks_hz: list[float]
    rx_hz: list[float]
    tx_hz: list[float]
    speedup: float = 0.0          # sim s per wall s in this window


@dataclass
class SoakResult:
    sim_s: float
    wall_s: float
    windows: list[Window] = field(default_factory=list)
    clock: str = "lockstep"
    lost_events: list[str] = field(default_factory=list)   # follower "lost" lines
    dropped: list[int] = field(default_factory=list)       # lock-step participants dropped
    handler_errors: int = 0
    states: list[str] = field(default_factory=list)        # each follower's state at the end

    @property
    def nothing_lost(self) -> bool:
        return not self.lost_events and not self.dropped and not self.handler_errors

    def table(self) -> str:
        rows = [f"soak ({self.clock}): 1 leader + {FOLLOWERS} followers, {self.sim_s:.0f} sim s in "
                f"{self.wall_s:.0f} wall s ({self.sim_s / max(self.wall_s, 1e-9):.1f}x)",
                "  window (sim s)      RSS MB  APF ticks/s (min..max)  rx msg/s (min..max)  tx msg/s (min..max)"
                "  speed-up"]
        for w in self.windows:
            rows.append(f"  {w.t0:7.0f}-{w.t1:7.0f}  {w.rss_mb:8.1f}  {min(w.ticks_hz):8.2f}..{max(w.ticks_hz):6.2f}"
                        f"        {min(w.rx_hz):7.1f}..{max(w.rx_hz):6.1f}      "
                        f"{min(w.tx_hz):7.1f}..{max(w.tx_hz):6.1f}  {w.speedup:7.1f}x")
        a, b = self.windows[0], self.windows[-1]
        rows.append(f"  RSS start {a.rss_mb:.1f} MB, end {b.rss_mb:.1f} MB ({b.rss_mb - a.rss_mb:+.1f}); "
                    f"min tick rate first {min(a.ticks_hz):.2f}/s, last {min(b.ticks_hz):.2f}/s")
        rows.append(f"  lost: {len(self.lost_events)} follower loss event(s), {len(self.dropped)} lock-step "
                    f"drop(s), {self.handler_errors} handler error(s); follower states at the end: "
                    f"{', '.join(sorted(set(self.states)))}")
        return "\n".join(rows)


def run_soak(sim_seconds: float, speedup: float | None = None, windows: int = 6,
             progress=sys.stderr) -> SoakResult:
    """Run the soak, lock-step unless ``speedup`` is given (paced at that speed-up); the first
    window starts once every follower is ticking."""
    configs = [VehicleConfig(home=HOME, airborne=(800.0, 0.0), fs_timeout_s=30.0)]
    for i in range(FOLLOWERS):
        configs.append(VehicleConfig(home=HOME, airborne=(650.0 - 10 * i, 0.0),
                                     spawn_offset=(-300.0 - 120 * i, 200.0 * ((-1) ** i) * (1 + i // 2))))
    proc = psutil.Process()
    gate = None
    if speedup is None:
        # generous wall timeouts: a follower thread starved of CPU on a loaded machine is waited
        # for (dropping it would change the flight); a drop is reported as a loss
        gate = LockstepGate({i + 2: 0.1 for i in range(FOLLOWERS)}, period_s=0.1,
                            timeout_s=120.0, join_timeout_s=120.0)
    wait_speedup = LOCKSTEP_WAIT_SPEEDUP if gate is not None else speedup
    errors0 = len(handler_errors())
    with Simulator(configs, speedup=math.inf if gate is not None else speedup, base_port=0,
                   gate=gate) as sim:
        lead_url = f"udpout://127.0.0.1:{sim.ports[0]}"
        followers = []
        for i in range(FOLLOWERS):
            side = 1 if i % 2 == 0 else -1
            offset = np.array([side * 150.0 * (1 + i // 2), -150.0 * (1 + i // 2), -60.0 * (1 + i % 3)])
            cfg = FollowerConfig(leader_url=lead_url, follower_url=f"udpout://127.0.0.1:{sim.ports[i + 1]}",
                                 offset=offset, speedup=wait_speedup, duration_s=sim_seconds + 120.0,
                                 lockstep=gate is not None)
            followers.append(Follower(cfg, out=io.StringIO(), progress=None))
        # one thread and event loop per follower, as one process each would have: the loop's
        # mode changes block (Vehicle.set_mode waits for the HEARTBEAT), so loops must not share
        loop_done = threading.Event()

        def loop(f: Follower) -> None:
            try:
                asyncio.run(f.run())
            finally:
                loop_done.set()

        threads = [threading.Thread(target=loop, args=(f,), name=f"follower-{i}", daemon=True)
                   for i, f in enumerate(followers)]
        for th in threads:
            th.start()
        deadline = time.monotonic() + 120
        while not all(f.ticks > 0 for f in followers):
            if time.monotonic() > deadline or loop_done.is_set():
                raise RuntimeError("followers did not start: " + "; ".join(
                    f.out.getvalue()[-200:] for f in followers))
            time.sleep(0.1)
        w0, s0 = time.monotonic(), sim.sim_time
        step = sim_seconds / windows
        res = SoakResult(0.0, 0.0)

        def counters():
            return ([f.ticks for f in followers], [v.endpoint.rx_msgs for v in sim.vehicles],
                    [v.endpoint.tx_msgs for v in sim.vehicles], sim.sim_time)

        prev = counters()
        wall_prev = time.monotonic()
        for k in range(windows):
            while sim.sim_time < s0 + (k + 1) * step:
                if loop_done.is_set():
                    raise RuntimeError("a follower loop ended early")
                if sim._thread is None or not sim._thread.is_alive():
                    raise RuntimeError("the simulator thread died")
                time.sleep(0.05)      # the monitor's poll, not a control loop: sim time decides
            cur = counters()
            wall_now = time.monotonic()
            dt = cur[3] - prev[3]
            res.windows.append(Window(prev[3], cur[3], proc.memory_info().rss / 2**20,
                                      [(b - a) / dt for a, b in zip(prev[0], cur[0])],
                                      [(b - a) / dt for a, b in zip(prev[1], cur[1])],
                                      [(b - a) / dt for a, b in zip(prev[2], cur[2])],
                                      dt / max(wall_now - wall_prev, 1e-9)))
            prev, wall_prev = cur, wall_now
            if progress is not None:
                w = res.windows[-1]
                print(f"soak: {cur[3] - s0:.0f}/{sim_seconds:.0f} sim s, RSS {w.rss_mb:.1f} MB, APF ticks/s "
                      f"{min(w.ticks_hz):.2f}..{max(w.ticks_hz):.2f}, rx/s {min(w.rx_hz):.1f}..{max(w.rx_hz):.1f}, "
                      f"tx/s {min(w.tx_hz):.1f}..{max(w.tx_hz):.1f}, {w.speedup:.1f}x, lock-step drops "
                      f"{len(gate.dropped) if gate is not None else 0}", file=progress, flush=True)
        for f in followers:
            f.stop()
        for th in threads:
            th.join(30)
        res.sim_s, res.wall_s = sim.sim_time - s0, time.monotonic() - w0
        res.clock = "lockstep" if gate is not None else f"paced {speedup:g}x"
        res.states = [f.state for f in followers]
        res.lost_events = [f"follower {i + 1} t={t:.1f} {text}" for i, f in enumerate(followers)
                           for t, text in f.events if "lost" in text]
        res.lost_events += [f"follower {i + 1}: {line}" for i, f in enumerate(followers)
                            for line in f.out.getvalue().splitlines() if "telemetry lost" in line
                            and "leader telemetry lost" not in line]
        res.dropped = list(gate.dropped) if gate is not None else []
        res.handler_errors = len(handler_errors()) - errors0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-hours", type=float, default=2.0)
    ap.add_argument("--speedup", type=float, default=None,
                    help="run paced at this speed-up instead of lock-step")
    ap.add_argument("--windows", type=int, default=12)
    a = ap.parse_args(argv)
    r = run_soak(a.sim_hours * 3600.0, a.speedup, a.windows)
    print(r.table())
    return 0 if r.nothing_lost else 1


if __name__ == "__main__":
    raise SystemExit(main())
