"""Lock-step demo runs (``mission-planner demo`` and the like) in the background, two at a time.

A lock-step closed loop keeps about one core busy (its processes take turns on the sim clock),
so on two cores two of them take little more wall time than one, and a lock-step result does not
depend on how busy the machine is. A test module submits its runs from a module fixture and each
test takes its own result. Each run's ``sitl-sim`` writes its handler errors to a file of its
own (the suite-wide check in conftest.py sees only the running test's), which ``take`` checks,
with the exit code and the processes left behind.

Only for lock-step runs: a paced (``--realtime``) run belongs alone on the machine (``idle``).
"""
from __future__ import annotations

import json
import os
import subprocess
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable

from sitl_sim.faults import ENV_FILE

#: a run's own subprocess timeout (s); the tests' hang guards are above it
RUN_TIMEOUT_S = 600.0


def no_child_outlived(out: Path) -> str:
    """The command lines of processes still running with ``out`` in them ('' when none)."""
    return subprocess.run(["pgrep", "-af", str(out)], capture_output=True, text=True).stdout.strip()


class LockstepRuns:
    """Commands run two at a time in the background; ``take(key)`` waits for one."""

    def __init__(self, root: Path, workers: int = 2) -> None:
        self.root = root
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lockstep-run")
        self._runs: dict[str, Future] = {}
        self._lock = threading.Lock()

    def out(self, key: str) -> Path:
        """The output folder for run ``key`` (pass it as the command's ``--out``)."""
        return self.root / key / "out"

    def submit(self, key: str, cmd: Callable[[], list[str]], timeout_s: float = RUN_TIMEOUT_S) -> None:
        """Queue run ``key``: ``cmd()`` gives its command line when it starts (free ports are
        picked then, not while it waits); cwd is the run's folder, the report goes to ``out(key)``."""
        work = self.root / key
        work.mkdir()
        errors = work / "handler-errors.log"
        env = {**os.environ, ENV_FILE: str(errors)}

        def run() -> dict:
            r = subprocess.run(cmd(), capture_output=True, text=True, timeout=timeout_s, cwd=work, env=env)
            return {"proc": r, "errors": errors, "leftover": no_child_outlived(self.out(key))}
        with self._lock:
            self._runs[key] = self._pool.submit(run)

    def take(self, key: str) -> tuple[subprocess.CompletedProcess, dict]:
        """Wait for run ``key``: (the process, its report.json). Fails as a test of it would: a
        non-zero exit, a SITL handler error, a process left behind."""
        got = self._runs[key].result(timeout=2 * RUN_TIMEOUT_S)
        r = got["proc"]
        print(r.stdout)
        assert r.returncode == 0, r.stderr[-3000:]
        assert not got["errors"].exists(), ("SITL message handler exception(s) in sitl-sim:\n"
                                            + got["errors"].read_text(encoding="utf-8")[:5000])
        assert got["leftover"] == "", f"a child outlived the run: {got['leftover']}"
        return r, json.loads((self.out(key) / "report.json").read_text())

    def idle(self) -> None:
        """Wait until no run is in progress (every submitted one has finished)."""
        for f in list(self._runs.values()):
            f.exception(timeout=2 * RUN_TIMEOUT_S)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
