"""Child processes that never outlive their parent: the demo's SITL and follower processes.

Every child is started in its own session with ``PR_SET_PDEATHSIG`` (Linux), so it gets SIGTERM
if the parent dies by any means, including SIGKILL; ``Children`` also terminates them on exit,
then kills whatever did not stop within a grace period. No orphans, ever.

A warm child (``Children.prestart``) is, where the OS can fork, a fork of this process made once
its module is imported here: every child of a run shares that one import (numpy, pymavlink,
the module's own code: 0.2-0.3 CPU-s in each fresh interpreter) instead of repeating it. It is still a separate process with its own session, stdin, stdout and stderr, running the
module's ``main(args)`` exactly as ``python -m MODULE ARGS`` would.
"""
from __future__ import annotations

import ctypes
import gc
import importlib
import json
import os
import queue
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from typing import IO, Callable, Sequence

__all__ = ["Children", "Child", "can_fork"]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# A warm child: imports its module (the start-up cost: numpy, pymavlink, ...) at once, then
# waits for its arguments (one JSON list on stdin) and runs the module's main(argv) with them
_IMPORTED = "\x00warm: imported"   # the stub's own stdout line, kept out of ``Child.output``
_WARM_STUB = ("import importlib, json, sys\n"
              "m = importlib.import_module(sys.argv[1])\n"
              f"print({_IMPORTED!r}, flush=True)\n"
              "line = sys.stdin.readline()\n"
              "raise SystemExit(m.main(json.loads(line)) if line.strip() else 0)\n")


def can_fork() -> bool:
    """Whether forking this process is safe: the OS forks and no thread but the main one and our
    own stdout readers (blocked on pipes the child closes) runs -- a fork copies only the calling
    thread, and a lock another thread held (a host's logging, a worker pool's queue) would stay
    locked in the child forever. Linux only (elsewhere a fork after some system libraries are
    loaded is unsafe, and there is no PR_SET_PDEATHSIG)."""
    if not (hasattr(os, "fork") and sys.platform.startswith("linux")):
        return False
    main = threading.main_thread()
    return threading.current_thread() is main and all(
        t is main or getattr(t, "_mp_stdout_reader", False) for t in threading.enumerate())


class _ForkedProcess:
    """The part of ``subprocess.Popen`` a ``Child`` uses, for a process forked from this one."""

    def __init__(self, pid: int, stdin: IO[str], stdout: IO[str]) -> None:
        self.pid = pid
        self.stdin: IO[str] | None = stdin
        self.stdout = stdout
        self.returncode: int | None = None
        self.args = [sys.executable]
        try:        # readable once the process has exited: a wait wakes at once, no polling
            self._pidfd: int | None = os.pidfd_open(pid)
        except (AttributeError, OSError):
            self._pidfd = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:        # reaped elsewhere: its code is lost
                pid, status = self.pid, 255 << 8
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)   # -N for signal N, as Popen
                if self._pidfd is not None:
                    os.close(self._pidfd)
                    self._pidfd = None
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            if self._pidfd is not None:
                select.select([self._pidfd], [], [], left)
            else:
                time.sleep(0.005 if left is None else min(0.005, left))
        return self.returncode


def _fork_warm(module: str, log: IO[str] | None, env: dict[str, str] | None) -> _ForkedProcess:
    """Fork a child that waits for one JSON list of arguments on its stdin and runs
    ``module.main(args)`` with them (``module`` is imported here first, once for every child,
    with the modules its ``WARM_MODULES`` names: those its main imports only when it runs)."""
    mod = importlib.import_module(module)
    for name in getattr(mod, "WARM_MODULES", ()):    # what its main imports late, imported once here
        importlib.import_module(name)
    for f in (sys.stdout, sys.stderr):
        if f is not None:
            f.flush()          # nothing of ours buffered is written twice
    parent = os.getpid()
    in_r, in_w = os.pipe()
    out_r, out_w = os.pipe()
    err_fd = log.fileno() if log is not None else os.open(os.devnull, os.O_WRONLY)
    pid = os.fork()
    if pid == 0:                                   # the child: never returns into our frames
        code = 1
        try:
            # garbage of ours not yet collected (a file or socket object in a cycle) must never
            # be: its finaliser would close a descriptor number the child has reused by then
            gc.freeze()
            os.setsid()
            if sys.platform.startswith("linux"):
                _die_with_parent()
                if os.getppid() != parent:         # the parent died before PDEATHSIG was set
                    os._exit(1)
            os.dup2(in_r, 0)
            os.dup2(out_w, 1)
            os.dup2(err_fd, 2)
            os.closerange(3, 65536)                # no pipe of a sibling or socket of ours held open
            sys.stdin = open(0, "r", closefd=False)
            sys.stdout = open(1, "w", buffering=1, closefd=False)
            sys.stderr = open(2, "w", buffering=1, closefd=False)
            os.environ.update(env or {})
            line = sys.stdin.readline()
            if not line.strip():
                code = 0
            else:
                args = json.loads(line)
                sys.argv = [module, *args]
                try:
                    code = mod.main(args)
                except SystemExit as stop:
                    code = stop.code
                code = code if isinstance(code, int) else (0 if code is None else 1)
        except BaseException:
            try:
                traceback.print_exc()
            except BaseException:
                pass
        finally:
            for f in (sys.stdout, sys.stderr):
                try:
                    f.flush()
                except BaseException:
                    pass
            os._exit(code)
    os.close(in_r)
    os.close(out_w)
    if log is None:
        os.close(err_fd)
    return _ForkedProcess(pid, os.fdopen(in_w, "w"), os.fdopen(out_r, "r"))


class Child:
    """A child process whose stdout lines are read by a thread into a queue.

    ``warm=True``: ``argv`` is ``[python, "-c", stub, module]``, started before its arguments
    are known; ``go(args)`` hands them over (see ``Children.prestart``). ``forked=True`` (with
    ``warm``): a fork of this process instead of that stub (``_fork_warm``).

    Wall-clock stamps (``time.monotonic()``) for a timeline: ``started_at``, ``imported_at``
    (a warm child's module imported), ``go_at``, ``line_times`` (each line of ``output``
    as it arrived), ``stop_at`` (SIGTERM sent) and ``exited_at`` (seen exited)."""

    def __init__(self, name: str, argv: Sequence[str], log: IO[str] | None = None,
                 env: dict[str, str] | None = None, warm: bool = False, forked: bool = False) -> None:
        self.name = name
        self.argv = list(argv)
        self.module = self.argv[3] if warm else None
        self.started_at = time.monotonic()
        self.imported_at: float | None = None
        self.go_at: float | None = None
        self.stop_at: float | None = None
        self.exited_at: float | None = None
        self.line_times: list[float] = []
        self.output: list[str] = []
        self.lines: "queue.Queue[str | None]" = queue.Queue()
        if forked:
            self.proc = _fork_warm(self.module, log, env)
            self.imported_at = self.started_at = time.monotonic()
        else:
            self._popen(log, env, warm)
        self._reader = threading.Thread(target=self._read, daemon=True, name=f"{name}-stdout")
        self._reader._mp_stdout_reader = True        # see can_fork
        self._reader.start()

    def _popen(self, log: IO[str] | None, env: dict[str, str] | None, warm: bool) -> None:
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=log if log is not None else subprocess.DEVNULL,
            stdin=subprocess.PIPE if warm else subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            env={**os.environ, **(env or {})})

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            if line == _IMPORTED and self.module is not None and self.imported_at is None:
                self.imported_at = time.monotonic()
                continue
            self.line_times.append(time.monotonic())
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def go(self, args: Sequence[str]) -> None:
        """A warm child: run its module's ``main(args)`` now (its imports are done or under way)."""
        if self.module is None or self.proc.stdin is None:
            raise RuntimeError(f"{self.name}: not a warm child")
        self.argv = [sys.executable, "-m", self.module, *args]
        self.go_at = time.monotonic()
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
        if self.proc.poll() is None:
            return True
        if self.exited_at is None:
            self.exited_at = time.monotonic()
        return False

    def terminate(self) -> None:
        """SIGTERM to its process group, once: a second one could come after the child's handler
        is gone (its interpreter exiting) and kill it before its last words."""
        if self.stop_at is None and self.alive():
            self.stop_at = time.monotonic()
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass


class Children:
    """A set of ``Child`` processes, all stopped when the ``with`` block ends (however it ends)."""

    def __init__(self, grace_s: float = 5.0, fork: bool = True) -> None:
        """``fork``: warm children are forks of this process (``prestart``); False: fresh
        interpreters."""
        self.grace_s = grace_s
        self.fork = fork
        self.children: list[Child] = []

    def start(self, name: str, argv: Sequence[str], log: IO[str] | None = None,
              env: dict[str, str] | None = None) -> Child:
        child = Child(name, argv, log, env)
        self.children.append(child)
        return child

    def prestart(self, name: str, module: str, log: IO[str] | None = None,
                 env: dict[str, str] | None = None) -> Child:
        """Start a warm child that runs ``module.main(args)`` on ``go(args)``: forked from this
        process once ``module`` is imported here (where the OS can fork; every child of that
        module shares the one import), else a fresh interpreter that imports it in parallel with
        whatever the caller does before it knows the arguments. Stopped like any other child
        (a warm child never given its arguments exits then)."""
        child = Child(name, [sys.executable, "-c", _WARM_STUB, module], log, env, warm=True,
                      forked=self.fork and can_fork())
        self.children.append(child)
        return child

    def stop(self, child: Child, timeout_s: float | None = None) -> int | None:
        """SIGTERM one child (and its group), wait, SIGKILL if it lingers; returns its code."""
        child.terminate()
        return self._reap(child, timeout_s)

    def _reap(self, child: Child, timeout_s: float | None = None) -> int | None:
        """Wait for a child told to stop; SIGKILL if it lingers past ``timeout_s``."""
        try:
            child.proc.wait(timeout=self.grace_s if timeout_s is None else timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(child.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            child.proc.wait()
        child.alive()                 # stamps exited_at
        return child.proc.returncode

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
            while time.monotonic() < deadline and any([c.alive() for c in children]):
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
