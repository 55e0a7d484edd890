"""The simulator clock: many vehicles, one sim time, real-time (speed-up) or lock-step.

All modes run the same ``_tick`` + ``_service`` code; the real-time loop only adds waiting on
the sockets (a selector) until the next physics tick is due in wall time. Two lock-steps:

* ``lockstep=True``: time advances only through ``step``/``run_until`` (in-process tests);
* ``gate=LockstepGate(...)``: the loop runs as fast as its *participants* allow -- separate
  processes over MAVLink (a follower's companion, a ground station that must see every
  sample). At each of a participant's control-period boundaries the simulator sends every
  vehicle's GLOBAL_POSITION_INT and ATTITUDE, then does not step past the boundary until the
  participant has answered with a tick-done marker (SYSTEM_TIME, ``time_unix_usec`` 0,
  ``time_boot_ms`` = the boundary's time). Sockets are served while it waits, so commands,
  modes and the mission protocol work as usual. A participant silent for ``timeout_s`` wall
  seconds (``join_timeout_s`` before its first marker) is dropped with a STATUSTEXT.
  The handshake is described in ``docs/lockstep.md``.
"""
from __future__ import annotations

import math
import select
import threading
import time
from dataclasses import dataclass
from typing import Iterable

from pymavlink.dialects.v20 import common as mavlink

from .vehicle import Vehicle, VehicleConfig

DEFAULT_BASE_PORT = 14560
PORT_STRIDE = 10
DEFAULT_DT = 0.02
MAX_LAG_S = 0.25   # wall seconds behind schedule before the loop stops trying to catch up
LEAVE_MS = 0xFFFFFFFF   # a tick-done marker with this time_boot_ms: the participant leaves


@dataclass
class Participant:
    """One lock-step participant: the companion of vehicle ``sysid`` (or a ground station
    answering on that vehicle's link), gating every ``period_ticks`` physics steps."""

    sysid: int
    period_ticks: int
    answered_ms: int = -1000       # time_boot_ms of its last tick-done marker (none yet)
    heard: bool = False            # a marker has arrived (before that the join timeout applies)


class LockstepGate:
    """Who gates the simulator's clock, and the wall timeouts that keep a run from hanging.

    ``participants`` maps a vehicle's system id to its control period in sim seconds (None:
    ``period_s``). Periods must be whole numbers of physics steps. A marker from a vehicle's
    link that is not registered registers it (with ``period_s``) when ``accept_new``.
    """

    def __init__(self, participants: dict[int, float | None] | Iterable[int] = (), period_s: float = 0.1,
                 timeout_s: float = 10.0, join_timeout_s: float = 60.0, accept_new: bool = True) -> None:
        if not timeout_s > 0 or not join_timeout_s > 0:
            raise ValueError("lock-step timeouts must be > 0")
        self.period_s = period_s
        self.timeout_s, self.join_timeout_s = timeout_s, join_timeout_s
        self.accept_new = accept_new
        items = participants.items() if isinstance(participants, dict) else ((s, None) for s in participants)
        self._requested = {int(s): (period_s if p is None else float(p)) for s, p in items}
        self.members: dict[int, Participant] = {}
        self.dt = 0.0
        self.dropped: list[int] = []
        self._periods: tuple[int, ...] = ()      # the members' distinct periods (ticks), for boundary()

    def _changed(self) -> None:
        self._periods = tuple(sorted({p.period_ticks for p in self.members.values()}))

    def bind(self, dt: float, nvehicles: int) -> None:
        """Fix the physics step; checks every period and system id."""
        self.dt = dt
        for sysid, p in self._requested.items():
            if not 1 <= sysid <= nvehicles:
                raise ValueError(f"lock-step participant sysid {sysid}: no such vehicle (1..{nvehicles})")
            self.members[sysid] = Participant(sysid, self.ticks_of(p))
        self.ticks_of(self.period_s)
        self._changed()

    def ticks_of(self, period_s: float) -> int:
        n = round(period_s / self.dt)
        if n < 1 or abs(n * self.dt - period_s) > 1e-6:
            raise ValueError(f"lock-step period {period_s:g} s is not a whole number of {self.dt:g} s steps")
        return n

    def boundary(self, ticks: int) -> bool:
        """Does some participant gate at this step count?"""
        for p in self._periods:          # called several times per physics step: no generator
            if ticks % p == 0:
                return True
        return False

    def waiting_on(self, ticks: int, boundary_ms: int) -> list[Participant]:
        """Participants whose boundary this is and who have not answered it (1 ms slack: the
        vehicles stamp time_boot_ms by truncation)."""
        return [p for p in self.members.values()
                if ticks % p.period_ticks == 0 and p.answered_ms + 1 < boundary_ms]

    def on_marker(self, sysid: int, ms: int) -> str | None:
        """A tick-done marker arrived on vehicle ``sysid``'s link; returns a STATUSTEXT or None."""
        p = self.members.get(sysid)
        if ms == LEAVE_MS:
            if p is None:
                return None
            del self.members[sysid]
            self._changed()
            return "Lockstep: companion left"
        if p is None:
            if not self.accept_new:
                return None
            p = self.members[sysid] = Participant(sysid, self.ticks_of(self.period_s))
            p.answered_ms, p.heard = ms, True
            self._changed()
            return "Lockstep: companion joined"
        p.answered_ms, p.heard = max(p.answered_ms, ms), True
        return None

    def expire(self, late: list[Participant], waited_s: float) -> list[int]:
        """Drop the participants among ``late`` that have been silent too long; their sysids."""
        gone = [p.sysid for p in late if waited_s > (self.timeout_s if p.heard else self.join_timeout_s)]
        for s in gone:
            del self.members[s]
            self.dropped.append(s)
        if gone:
            self._changed()
        return gone


class Simulator:
    """Simulated vehicles; vehicle i has system id i+1 and listens on UDP host:base_port+10*i.

    ``speedup`` is sim seconds per wall second (``math.inf``: as fast as possible). With
    ``lockstep=True`` time advances only through ``step``/``run_until``; with ``gate`` the
    loop also waits at each participant's boundary for its tick-done marker (see module doc).
    """

    def __init__(self, vehicles: Iterable[VehicleConfig] | None = None, speedup: float = 1.0,
                 base_port: int = DEFAULT_BASE_PORT, lockstep: bool = False, dt: float = DEFAULT_DT,
                 host: str = "127.0.0.1", gate: LockstepGate | None = None) -> None:
        configs = list(vehicles) if vehicles is not None else [VehicleConfig()]
        if not configs:
            raise ValueError("at least one vehicle is needed")
        if not (speedup > 0):
            raise ValueError(f"speedup must be > 0, got {speedup}")
        if not 0 < dt <= 0.2:
            raise ValueError(f"dt must be in (0, 0.2] s, got {dt}")
        if gate is not None and lockstep:
            raise ValueError("a gate runs the clock loop; lockstep=True advances only through step()")
        self.speedup = float(speedup)
        self.lockstep = lockstep
        self.gate = gate
        if gate is not None:
            gate.bind(dt, len(configs))
        self.dt = dt
        self.base_port = base_port
        self._ticks = 0
        self.sim_time = 0.0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reanchor = False
        # the sockets' poller, used directly (the selectors wrapper costs ~3 us a call, and
        # the gated loop waits several times per boundary): epoll where there is one
        if hasattr(select, "epoll"):
            self._poller, self._poll_scale, self._poll_in = select.epoll(), 1.0, select.EPOLLIN
        else:   # pragma: no cover
            self._poller, self._poll_scale, self._poll_in = select.poll(), 1000.0, select.POLLIN
        self._by_fd: dict[int, Vehicle] = {}
        self.vehicles: list[Vehicle] = []
        try:
            for i, cfg in enumerate(configs):
                port = 0 if base_port == 0 else base_port + PORT_STRIDE * i
                v = Vehicle(i, cfg, host, port, lambda: self.speedup, self._set_speedup_param, dt)
                if gate is not None:
                    v.on_tick_done = self._on_marker
                v.on_forward = self._forward
                self.vehicles.append(v)
                fd = v.endpoint.sock.fileno()
                self._poller.register(fd, self._poll_in)
                self._by_fd[fd] = v
        except Exception:
            self.close()
            raise
        self._wall_start = time.monotonic()
        self.wall_elapsed = 0.0
        # a cProfile.Profile (``sitl-sim`` with SITL_SIM_PROFILE set): the clock loop runs under it
        self.profiler = None

    # -- context manager ----------------------------------------------------------------------------
    def __enter__(self) -> "Simulator":
        if not self.lockstep:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- clock ---------------------------------------------------------------------------------------
    def _set_speedup_param(self, k: float) -> bool:
        if self.lockstep or not k > 0:
            return False
        self.set_speedup(k)
        return True

    def set_speedup(self, k: float) -> None:
        """Change the speed-up of the real-time loop."""
        if not k > 0:
            raise ValueError("speedup must be > 0")
        self.speedup = float(k)
        self._reanchor = True

    def _forward(self, src: Vehicle, m, addr) -> None:
        """Forward a broadcast (TUNNEL) message, as received, to every client of every vehicle
        but its sender: the vehicles' links stand for one routed network, as on a real one
        (mavlink-router, the autopilots' own routing) a broadcast reaches every other link."""
        buf = bytes(m.get_msgbuf())
        for v in self.vehicles:
            ep = v.endpoint
            for peer in list(ep.peers):
                if v is src and peer == addr:
                    continue
                try:
                    ep.sock.sendto(buf, peer)
                except OSError:
                    pass

    def _on_marker(self, sysid: int, ms: int) -> None:
        text = self.gate.on_marker(sysid, ms)
        if text is not None:
            self.vehicle(sysid).statustext(text, mavlink.MAV_SEVERITY_INFO)

    def _tick(self) -> None:
        t, dt = self.sim_time, self.dt
        gate = self.gate
        vehicles = self.vehicles
        if gate is not None and gate.members and gate.boundary(self._ticks + 1):
            for v in vehicles:           # the positions every participant answers, at the boundary
                v.force_due(_GATED_STREAMS, t + dt)
                v.endpoint.hold = True
            for v in vehicles:
                v.tick(t, dt)
            # all of the instant goes out after all the physics, each participant's own
            # vehicle last: one wake-up per participant per boundary, not one per vehicle
            for v in vehicles:
                v.endpoint.release(False)
            for v in vehicles:
                v.endpoint.release(True)
        else:
            for v in vehicles:
                v.tick(t, dt)
        self._ticks += 1
        self.sim_time = self._ticks * dt

    def _steps_between(self) -> None:
        """Gated, as fast as it can: the physics steps before the one that ends on the next
        boundary, vehicle by vehicle (each vehicle's state stays in the cache for its steps).
        Nothing is read from the sockets between boundaries and vehicles do not interact, so
        every vehicle's states and every link's datagrams are those of the step-by-step order."""
        gate, ticks0, dt = self.gate, self._ticks, self.dt
        n = 1
        while not gate.boundary(ticks0 + n):
            n += 1
        if n == 1:
            return
        for v in self.vehicles:
            for k in range(ticks0, ticks0 + n - 1):
                v.tick(k * dt, dt)
        self._ticks = ticks0 + n - 1
        self.sim_time = self._ticks * dt

    def _service(self, timeout: float) -> None:
        ready = self._poller.poll(timeout * self._poll_scale)
        if ready:
            by_fd = self._by_fd
            with self._lock:
                now = self.sim_time
                for fd, _ in ready:
                    v = by_fd.get(fd)
                    if v is not None:
                        v.on_readable(now)

    def poll(self) -> None:
        """Lock-step: handle datagrams already waiting, without advancing sim time."""
        if self._thread is not None:
            raise RuntimeError("poll() while the real-time loop runs")
        self._service(0)

    def step(self, duration: float | None = None) -> None:
        """Lock-step: advance by ``duration`` sim seconds (default one physics step), serving sockets."""
        if self._thread is not None:
            raise RuntimeError("step() while the real-time loop runs; call stop() first")
        n = 1 if duration is None else max(1, int(round(duration / self.dt)))
        for _ in range(n):
            self._service(0)
            with self._lock:
                self._tick()
        self._service(0)

    def run_until(self, t: float) -> None:
        """Lock-step: advance until ``sim_time >= t``."""
        if self._thread is not None:
            raise RuntimeError("run_until() while the real-time loop runs; call stop() first")
        while self.sim_time < t - 1e-9:
            self._service(0)
            with self._lock:
                self._tick()
        self._service(0)

    def start(self) -> None:
        """Run the real-time loop in a background thread at ``speedup``."""
        if self.lockstep:
            raise RuntimeError("a lock-step simulator advances only through step()/run_until()")
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sitl-sim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the real-time loop (sockets stay open; see close())."""
        t = self._thread
        if t is None:
            return
        self._stop.set()
        t.join(timeout=5)
        self._thread = None

    def close(self) -> None:
        """Stop and release the sockets."""
        self.stop()
        for v in self.vehicles:
            fd = v.endpoint.sock.fileno()
            if self._by_fd.pop(fd, None) is not None:
                try:
                    self._poller.unregister(fd)
                except (KeyError, ValueError, OSError):
                    pass
            v.close()
        if hasattr(self._poller, "close"):
            self._poller.close()

    def run_forever(self) -> None:
        """Run the real-time loop in the calling thread until stop() is called from elsewhere."""
        self._stop.clear()
        self._run()

    def _gate_holds(self) -> bool:
        """At a boundary some participant has not answered: serve the sockets a little, drop the
        silent ones; True while the clock must stay."""
        gate = self.gate
        if not gate.members or not gate.boundary(self._ticks):
            self._gate_since = None
            return False
        late = gate.waiting_on(self._ticks, int(round(self.sim_time * 1000)) & 0xFFFFFFFF)
        if not late:
            self._gate_since = None
            return False
        now = time.monotonic()
        since = self._gate_since
        if since is None:
            since = self._gate_since = now
        # nobody can be dropped before the shorter of the two timeouts (``expire``'s rule): at
        # almost every boundary the wait is far shorter, and neither the lock nor ``expire`` runs
        if now - since > min(gate.timeout_s, gate.join_timeout_s):
            with self._lock:
                for sysid in gate.expire(late, now - since):
                    self.vehicle(sysid).statustext(f"Lockstep: companion silent, dropped at t={self.sim_time:.1f}",
                                                   mavlink.MAV_SEVERITY_WARNING)
        self._service(0.05)
        return True

    def _run(self) -> None:
        if self.profiler is not None:
            self.profiler.runcall(self._loop)
        else:
            self._loop()

    def _loop(self) -> None:
        wall0, sim0 = time.monotonic(), self.sim_time
        dt = self.dt
        stop = self._stop
        gate = self.gate
        self._gate_since: float | None = None
        while not stop.is_set():
            if gate is not None and self._gate_holds():
                wall0, sim0 = time.monotonic(), self.sim_time   # a paced gated run keeps its pace after a wait
                continue
            if self._reanchor:
                self._reanchor = False
                wall0, sim0 = time.monotonic(), self.sim_time
            k = self.speedup
            now = time.monotonic()
            if k != math.inf:
                due = wall0 + ((self._ticks + 1) * dt - sim0) / k
                if now < due:
                    self._service(min(due - now, 0.05))
                    continue
                if now - due > MAX_LAG_S:   # CPU-bound: run as fast as we can, don't burst to catch up
                    wall0, sim0 = now, self.sim_time
            with self._lock:
                if k == math.inf and gate is not None and gate.members:
                    self._steps_between()
                self._tick()
            # gated: between boundaries nobody who gates is due to send, and what others send
            # (a mission upload, a GCS) is served at the next boundary, where the gate serves
            # every socket anyway -- a poll per physics step is a system call for nothing
            if gate is None or not gate.members or (gate.boundary(self._ticks) and not gate.waiting_on(
                    self._ticks, int(round(self.sim_time * 1000)) & 0xFFFFFFFF)):
                self._service(0)     # (a boundary the gate holds is served by _gate_holds at once)
            self.wall_elapsed = now - self._wall_start

    # -- read access -----------------------------------------------------------------------------------
    def vehicle(self, sysid: int) -> Vehicle:
        """The vehicle with this system id."""
        return self.vehicles[sysid - 1]

    @property
    def ports(self) -> list[int]:
        return [v.port for v in self.vehicles]

    def snapshot(self, index: int = 0) -> dict:
        """A consistent copy of one vehicle's true state (for tests)."""
        with self._lock:
            v = self.vehicles[index]
            return {"sim_time": self.sim_time, "mode": v.mode, "armed": v.armed, "on_ground": v.on_ground,
                    "mission_current": v.mission_current, "position_ned": v.position_ned,
                    "position_geodetic": v.position_geodetic, "state": v.state, "custom_mode": v.custom_mode}


_GATED_STREAMS = (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE)
