"""The simulator clock: many vehicles, one sim time, real-time (speed-up) or lock-step.

Both modes run the same ``_tick`` + ``_service`` code; the real-time loop only adds waiting on
the sockets (a selector) until the next physics tick is due in wall time.
"""
from __future__ import annotations

import math
import selectors
import threading
import time
from typing import Iterable

from .vehicle import Vehicle, VehicleConfig

DEFAULT_BASE_PORT = 14560
PORT_STRIDE = 10
DEFAULT_DT = 0.02
MAX_LAG_S = 0.25   # wall seconds behind schedule before the loop stops trying to catch up


class Simulator:
    """Simulated vehicles; vehicle i has system id i+1 and listens on UDP host:base_port+10*i.

    ``speedup`` is sim seconds per wall second (``math.inf``: as fast as possible). With
    ``lockstep=True`` time advances only through ``step``/``run_until``.
    """

    def __init__(self, vehicles: Iterable[VehicleConfig] | None = None, speedup: float = 1.0,
                 base_port: int = DEFAULT_BASE_PORT, lockstep: bool = False, dt: float = DEFAULT_DT,
                 host: str = "127.0.0.1") -> None:
        configs = list(vehicles) if vehicles is not None else [VehicleConfig()]
        if not configs:
            raise ValueError("at least one vehicle is needed")
        if not (speedup > 0):
            raise ValueError(f"speedup must be > 0, got {speedup}")
        if not 0 < dt <= 0.2:
            raise ValueError(f"dt must be in (0, 0.2] s, got {dt}")
        self.speedup = float(speedup)
        self.lockstep = lockstep
        self.dt = dt
        self.base_port = base_port
        self._ticks = 0
        self.sim_time = 0.0
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reanchor = False
        self._selector = selectors.DefaultSelector()
        self.vehicles: list[Vehicle] = []
        try:
            for i, cfg in enumerate(configs):
                port = 0 if base_port == 0 else base_port + PORT_STRIDE * i
                v = Vehicle(i, cfg, host, port, lambda: self.speedup, self._set_speedup_param, dt)
                self.vehicles.append(v)
                self._selector.register(v.endpoint.sock, selectors.EVENT_READ, v)
        except Exception:
            self.close()
            raise
        self._wall_start = time.monotonic()
        self.wall_elapsed = 0.0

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

    def _tick(self) -> None:
        t, dt = self.sim_time, self.dt
        for v in self.vehicles:
            v.tick(t, dt)
        self._ticks += 1
        self.sim_time = self._ticks * dt

    def _service(self, timeout: float) -> None:
        ready = self._selector.select(timeout)
        if ready:
            with self._lock:
                now = self.sim_time
                for key, _ in ready:
                    key.data.on_readable(now)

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
            try:
                self._selector.unregister(v.endpoint.sock)
            except (KeyError, ValueError):
                pass
            v.close()
        self._selector.close()

    def run_forever(self) -> None:
        """Run the real-time loop in the calling thread until stop() is called from elsewhere."""
        self._stop.clear()
        self._run()

    def _run(self) -> None:
        wall0, sim0 = time.monotonic(), self.sim_time
        dt = self.dt
        stop = self._stop
        while not stop.is_set():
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
                self._tick()
            self._service(0)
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
