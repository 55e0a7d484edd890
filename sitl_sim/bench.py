"""``sitl-sim bench``: real-time factor (sim s per wall s) at full speed with telemetry and a client.

One pymavlink client process is attached, holding one ``udpout`` connection per vehicle (so every
vehicle streams to one peer at its default rates); it parses what it receives in its own process.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

from .simulator import Simulator
from .vehicle import DEFAULT_RATES_HZ, VehicleConfig, spaced_home, DEFAULT_HOME


def _client(ports: list[int]) -> None:
    """Child process: attach to every port, parse all messages until stdin closes, print counts."""
    import select
    from pymavlink import mavutil
    conns = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{p}", source_system=255, source_component=190)
             for p in ports]
    counts = [0] * len(conns)
    last_hb = 0.0
    fds = {c.port.fileno(): i for i, c in enumerate(conns)}
    while True:
        now = time.monotonic()
        if now - last_hb > 0.5:
            for c in conns:
                c.mav.heartbeat_send(6, 8, 0, 0, 0)
            last_hb = now
        r, _, _ = select.select(list(fds) + [sys.stdin.fileno()], [], [], 0.1)
        for fd in r:
            if fd == sys.stdin.fileno():
                if not os.read(fd, 1024):
                    print(json.dumps(counts), flush=True)
                    return
                continue
            i = fds[fd]
            while True:
                m = conns[i].recv_msg()
                if m is None:
                    break
                counts[i] += 1


def _pin(client_pid: int) -> None:
    """Sim on the first CPU, the client on the last: the client is another program, not sim load."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:
            os.sched_setaffinity(0, {cpus[0]})
            os.sched_setaffinity(client_pid, {cpus[-1]})
    except (AttributeError, OSError):
        pass


def bench_one(n: int, sim_seconds: float, client: bool, dt: float) -> dict:
    """Run ``n`` airborne loitering vehicles for ``sim_seconds`` as fast as possible."""
    configs = [VehicleConfig(home=spaced_home(DEFAULT_HOME, i, 200.0), airborne=(150.0, 0.0)) for i in range(n)]
    sim = Simulator(configs, speedup=math.inf, base_port=0, dt=dt)
    proc = None
    try:
        if client:
            proc = subprocess.Popen([sys.executable, "-c", "import sys; from sitl_sim.bench import _client; "
                                     "_client([int(p) for p in sys.argv[1:]])", *map(str, sim.ports)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            _pin(proc.pid)
            deadline = time.monotonic() + 20
            while not all(v.endpoint.peers for v in sim.vehicles):
                sim.step(dt)
                if time.monotonic() > deadline:
                    raise RuntimeError("bench client did not attach")
                time.sleep(0.01)
        t0 = sim.sim_time
        tx0 = sum(v.endpoint.tx_msgs for v in sim.vehicles)
        w0 = time.monotonic()
        sim.start()
        while sim.sim_time < t0 + sim_seconds:
            time.sleep(0.02)
        sim.stop()
        wall = time.monotonic() - w0
        simt = sim.sim_time - t0
        tx = sum(v.endpoint.tx_msgs for v in sim.vehicles) - tx0
        rx = None
        if proc is not None:
            out, _ = proc.communicate("", timeout=20)
            rx = sum(json.loads(out.strip().splitlines()[-1]))
            proc = None
        return {"vehicles": n, "sim_s": simt, "wall_s": wall, "rtf": simt / wall, "tx_per_wall_s": tx / wall,
                "client_rx": rx, "tx": tx}
    finally:
        if proc is not None:
            proc.kill()
        sim.close()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sitl-sim bench", description=__doc__)
    p.add_argument("--vehicles", default="1,4,8", help="comma-separated vehicle counts (default 1,4,8)")
    p.add_argument("--sim-seconds", type=float, default=300.0, help="sim time per run (default 300)")
    p.add_argument("--no-client", action="store_true", help="no client attached (telemetry to nobody)")
    p.add_argument("--dt", type=float, default=0.02, help="physics step, s (default 0.02)")
    a = p.parse_args(argv)
    try:
        counts = [int(x) for x in a.vehicles.split(",") if x.strip()]
    except ValueError:
        p.error("--vehicles: expected e.g. 1,4,8")
    rates = ", ".join(f"{k} {v:g}" for k, v in DEFAULT_RATES_HZ.items())
    print(f"sitl-sim bench: {a.sim_seconds:g} sim s per run, physics dt {a.dt:g} s, airborne loitering vehicles,")
    print(f"  default telemetry rates (Hz, sim time): {rates}")
    print("  client: " + ("none" if a.no_client else "one pymavlink process (pinned to another CPU), one udpout "
                          "connection per vehicle, parsing everything"), flush=True)
    print(f"{'vehicles':>8} {'sim s':>8} {'wall s':>8} {'RTF (sim s/wall s)':>19} {'msgs sent/wall s':>17} "
          f"{'client parsed':>14}")
    for n in counts:
        r = bench_one(n, a.sim_seconds, not a.no_client, a.dt)
        rx = "-" if r["client_rx"] is None else f"{r['client_rx'] / max(r['tx'], 1):.0%}"
        print(f"{n:>8} {r['sim_s']:>8.1f} {r['wall_s']:>8.2f} {r['rtf']:>19.1f} {r['tx_per_wall_s']:>17.0f} {rx:>14}",
              flush=True)
        sys.stderr.write(f"bench: {n} vehicle(s) done\n")
    return 0
