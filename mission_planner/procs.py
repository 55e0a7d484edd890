"""Child processes that never outlive their parent: the demo's SITL and follower processes.

Every child is started in its own session with ``PR_SET_PDEATHSIG`` (Linux), so it gets SIGTERM
if the parent dies by any means, including SIGKILL; ``Children`` also terminates them on exit,
then kills whatever did not stop within a grace period. No orphans, ever.
"""
from __future__ import annotations

import ctypes
import json
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO, Callable, Sequence

__all__ = ["Children", "Child"]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# A warm child: imports its module (the start-up cost: numpy, pymavlink, ...) at once, then
# waits for its arguments (one JSON list on stdin) and runs the module's main(argv) with them
_WARM_STUB = ("import importlib, json, sys\n"
              "m = importlib.import_module(sys.argv[1])\n"
              "line = sys.stdin.readline()\n"
              "raise SystemExit(m.main(json.loads(line)) if line.strip() else 0)\n")


class Child:
    """A child process whose stdout lines are read by a thread into a queue.

    ``warm=True``: ``argv`` is ``[python, "-c", stub, module]``, started before its arguments
    are known; ``go(args)`` hands them over (see ``Children.prestart``)."""

    def __init__(self, name: str, argv: Sequence[str], log: IO[str] | None = None,
                 env: dict[str, str] | None = None, warm: bool = False) -> None:
        self.name = name
        self.argv = list(argv)
        self.module = self.argv[3] if warm else None
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=log if log is not None else subprocess.DEVNULL,
            stdin=subprocess.PIPE if warm else subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            env={**os.environ, **(env or {})})
        self.lines: "queue.Queue[str | None]" = queue.Queue()
        self.output: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True, name=f"{name}-stdout")
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def go(self, args: Sequence[str]) -> None:
        """A warm child: run its module's ``main(args)`` now (its imports are done or under way)."""
        if self.module is None or self.proc.stdin is None:
            raise RuntimeError(f"{self.name}: not a warm child")
        self.argv = [sys.executable, "-m", self.module, *args]
        try:
            self.proc.stdin.write(json.dumps(list(args)) + "\n")
            self.proc.stdin.close()
        except OSError:          # it died meanwhile: seen by the caller's next liveness check
            pass

    def wait_for_line(self, prefix: str, timeout_s: float) -> str:
        """Block until a stdout line starts with ``prefix``; RuntimeError on exit or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(f"{self.name}: no '{prefix}' line within {timeout_s:g} s")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise RuntimeError(f"{self.name} exited with code {self.proc.wait()} before '{prefix}'")
            if line.startswith(prefix):
                return line

    def alive(self) -> bool:
        return self.proc.poll() is None

    def terminate(self) -> None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass


class Children:
    """A set of ``Child`` processes, all stopped when the ``with`` block ends (however it ends)."""

    def __init__(self, grace_s: float = 5.0) -> None:
        self.grace_s = grace_s
        self.children: list[Child] = []

    def start(self, name: str, argv: Sequence[str], log: IO[str] | None = None,
              env: dict[str, str] | None = None) -> Child:
        child = Child(name, argv, log, env)
        self.children.append(child)
        return child

    def prestart(self, name: str, module: str, log: IO[str] | None = None,
                 env: dict[str, str] | None = None) -> Child:
        """Start a warm child: it imports ``module`` now, in parallel with whatever the caller
        does before it knows the arguments, and runs ``module.main(args)`` on ``go(args)``.
        Stopped like any other child (a warm child never given its arguments exits then)."""
        child = Child(name, [sys.executable, "-c", _WARM_STUB, module], log, env, warm=True)
        self.children.append(child)
        return child

    def stop(self, child: Child, timeout_s: float | None = None) -> int | None:
        """SIGTERM one child (and its group), wait, SIGKILL if it lingers; returns its code."""
        child.terminate()
        return self._reap(child, timeout_s)

    def _reap(self, child: Child, timeout_s: float | None = None) -> int | None:
        """Wait for a child told to stop; SIGKILL if it lingers past ``timeout_s``."""
        try:
            return child.proc.wait(timeout=self.grace_s if timeout_s is None else timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(child.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            return child.proc.wait()

    def stop_many(self, children: Sequence[Child], timeout_s: float | None = None,
                  idle: Callable[[], None] | None = None) -> list[int | None]:
        """``stop`` several children at once: SIGTERM to all first, so that their shutdowns (a
        follower commands its aircraft to loiter and restores its settings, then exits) overlap
        instead of queueing; then wait for each, SIGKILL for any still there after the grace.
        ``idle`` (e.g. a lock-step participant's read-and-answer, which must return within a
        fraction of a second) runs until they are all gone: their last exchanges need the
        simulated clock to move, and a participant that stops answering holds it."""
        for child in children:
            child.terminate()
        grace = self.grace_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + grace
        if idle is not None:
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in children):
                idle()
        # one SIGTERM each: a second one could come after the child's handler is gone (its
        # interpreter exiting) and kill it before its last words
        return [self._reap(child, max(0.0, deadline - time.monotonic())) for child in children]

    def stop_all(self) -> None:
        """Stop children newest first: followers leave their aircraft loitering, then the SITL."""
        for child in reversed(self.children):
            self.stop(child)

    def __enter__(self) -> "Children":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()


def free_udp_port_block(n: int, stride: int = 10, lo: int = 20000, hi: int = 60000) -> int:
    """A base port P with UDP 127.0.0.1:P, P+stride, ..., P+stride*(n-1) free now (the demo's and
    ``sitl-sim``'s layout: vehicle i on P + 10 i). Random, so parallel runs rarely race for one."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(lo, hi - stride * n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + stride * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports {stride} apart in {lo}..{hi}")
