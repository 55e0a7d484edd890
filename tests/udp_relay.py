"""A lossy UDP relay for link tests: seeded drop / duplicate / reorder / delay per direction, and
a switch that cuts the link for an interval.

    with UdpRelay(("127.0.0.1", vehicle_port),
                  up=LinkProfile(drop=0.2, duplicate=0.05, reorder=0.05),
                  down=LinkProfile(drop=0.2, duplicate=0.05, reorder=0.05), seed=7) as relay:
        connect(relay.url)             # "udpout://127.0.0.1:<relay port>"
        relay.cut(2.0)                 # nothing passes either way for 2 s
        print(relay.stats)

Topology: a client sends to ``relay.port``; the relay forwards from its own socket to ``target``
and sends what comes back to the last client address it saw. It works the other way round too
(a vehicle pushing to a listening client): bind ``listen_port`` where the vehicle sends and point
``target`` at the client. "up" is client -> target, "down" is target -> client.

Lock-step use (no thread, deterministic): give ``clock`` (e.g. a lock-stepped simulator's sim
time, so delays are sim seconds) and call ``pump()`` whenever datagrams may be waiting; loopback
``sendto`` is synchronous, so ``pump(); sim.poll(); pump()`` carries a request and its answer.

Each direction has its own ``random.Random`` seeded from ``seed``, so the n-th datagram of a
direction always meets the same fate. Reorder holds a datagram back by ``reorder_delay_s`` so
the ones after it overtake it; ``delay_s`` + uniform ``jitter_s`` delays every datagram.
"""
from __future__ import annotations

import heapq
import random
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

__all__ = ["LinkProfile", "DirectionStats", "UdpRelay"]


@dataclass(frozen=True)
class LinkProfile:
    """What happens to the datagrams of one direction (probabilities per datagram)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.005
    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        for name in ("reorder_delay_s", "delay_s", "jitter_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")


@dataclass
class DirectionStats:
    received: int = 0
    forwarded: int = 0       # datagrams sent on (a duplicate counts twice)
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    cut: int = 0             # dropped because the link was cut


@dataclass
class _Direction:
    profile: LinkProfile
    rng: random.Random
    stats: DirectionStats = field(default_factory=DirectionStats)


class UdpRelay:
    """Relay between one client and ``target``; a context manager running one thread."""

    def __init__(self, target: tuple[str, int], *, up: LinkProfile = LinkProfile(),
                 down: LinkProfile = LinkProfile(), seed: int = 0, host: str = "127.0.0.1",
                 listen_port: int = 0, clock: Callable[[], float] = time.monotonic,
                 cut_after_up: int | None = None) -> None:
        self.target = (target[0], int(target[1]))
        # cut for good after this many datagrams from the client, decided as each arrives: the
        # cut lands at the same point of an exchange however loaded the machine is
        self.cut_after_up = cut_after_up
        self._clock = clock
        self._lock = threading.Lock()
        self._dirs = {"up": _Direction(up, random.Random(f"{seed}/up")),
                      "down": _Direction(down, random.Random(f"{seed}/down"))}
        self._client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._client_sock.bind((host, listen_port))
        self._target_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._target_sock.bind((host, 0))
        for s in (self._client_sock, self._target_sock):
            s.setblocking(False)
        self.host = host
        self.port = self._client_sock.getsockname()[1]
        self._client_addr: tuple[str, int] | None = None
        self._queue: list[tuple[float, int, str, bytes]] = []      # (due, n, direction, data)
        self._n = 0
        self._cut_until = 0.0
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread: threading.Thread | None = None

    # -- public ---------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """MAVSDK-style URL a client uses to reach the target through the relay."""
        return f"udpout://{self.host}:{self.port}"

    @property
    def stats(self) -> dict[str, DirectionStats]:
        with self._lock:
            return {k: DirectionStats(**vars(d.stats)) for k, d in self._dirs.items()}

    def set_profile(self, up: LinkProfile | None = None, down: LinkProfile | None = None) -> None:
        """Change the link's behaviour while it runs."""
        with self._lock:
            if up is not None:
                self._dirs["up"].profile = up
            if down is not None:
                self._dirs["down"].profile = down

    def cut(self, seconds: float | None = None) -> None:
        """Drop everything both ways for ``seconds`` (None: until ``restore``)."""
        with self._lock:
            self._cut_until = float("inf") if seconds is None else self._clock() + seconds

    def restore(self) -> None:
        """End a cut now."""
        with self._lock:
            self._cut_until = 0.0

    @property
    def is_cut(self) -> bool:
        return self._clock() < self._cut_until

    def pump(self) -> int:
        """Lock-step: forward what is waiting on both sockets and what is due; no thread.
        Returns the number of datagrams read."""
        if self._thread is not None:
            raise RuntimeError("pump() while the relay thread runs")
        n = 0
        for sock, direction in ((self._client_sock, "up"), (self._target_sock, "down")):
            n += self._read(sock, direction)
        self._flush(self._clock())
        return n

    def _read(self, sock: socket.socket, direction: str) -> int:
        n = 0
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:      # ICMP port unreachable surfaced on recv
                break
            if direction == "up":
                self._client_addr = addr
            self._admit(direction, data, self._clock())
            n += 1
        return n

    def start(self) -> "UdpRelay":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"udp-relay-{self.port}",
                                            daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        for s in (self._client_sock, self._target_sock, self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> "UdpRelay":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the loop -------------------------------------------------------------------------------
    def _admit(self, direction: str, data: bytes, now: float) -> None:
        """Decide a datagram's fate and queue its copies."""
        with self._lock:
            d = self._dirs[direction]
            p, rng, st = d.profile, d.rng, d.stats
            st.received += 1
            if direction == "up" and self.cut_after_up is not None and st.received > self.cut_after_up:
                self._cut_until = float("inf")
            # Draw every number whatever happens, so a datagram's fate depends only on its index.
            r_drop, r_dup, r_reo = rng.random(), rng.random(), rng.random()
            jitters = (rng.random(), rng.random())
            if now < self._cut_until:
                st.cut += 1
                return
            if r_drop < p.drop:
                st.dropped += 1
                return
            copies = 2 if r_dup < p.duplicate else 1
            if copies == 2:
                st.duplicated += 1
            for k in range(copies):
                due = now + p.delay_s + p.jitter_s * jitters[k]
                if k == 0 and r_reo < p.reorder:
                    due += p.reorder_delay_s
                    st.reordered += 1
                self._n += 1
                heapq.heappush(self._queue, (due, self._n, direction, data))

    def _flush(self, now: float) -> None:
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > now:
                    return
                _, _, direction, data = heapq.heappop(self._queue)
                cut = now < self._cut_until
                st = self._dirs[direction].stats
                if cut:
                    st.cut += 1
                else:
                    st.forwarded += 1
            if cut:
                continue
            try:
                if direction == "up":
                    self._target_sock.sendto(data, self.target)
                elif self._client_addr is not None:
                    self._client_sock.sendto(data, self._client_addr)
            except OSError:
                pass        # target not listening (ICMP refused): a datagram lost, like UDP

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._client_sock, selectors.EVENT_READ, "up")
        sel.register(self._target_sock, selectors.EVENT_READ, "down")
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        try:
            while not self._stop.is_set():
                with self._lock:
                    due = self._queue[0][0] if self._queue else None
                timeout = 0.05 if due is None else max(0.0, min(0.05, due - self._clock()))
                for key, _ in sel.select(timeout):
                    if key.data is not None:
                        self._read(key.fileobj, key.data)
                self._flush(self._clock())
        finally:
            sel.close()
