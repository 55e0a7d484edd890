"""Run a test in a fresh interpreter where this one holds threads a fork must not copy.

The fork path (``procs.can_fork``) is taken only when no thread but the main one runs; a test
process that earlier tests left with a thread (a pool, a client's reader) would quietly take the
fresh-interpreter path instead, and a test of the fork would test nothing."""
from __future__ import annotations

import os
import subprocess
import sys
import threading

from mission_planner.procs import can_fork

_MARK = "MP_TEST_FRESH_PROCESS"


def fork_or_rerun(nodeid: str) -> bool:
    """True: fork here (the caller goes on). False: the test ``nodeid`` ran in a fresh pytest
    process and passed there (the caller returns); raises with that run's output if it failed."""
    if can_fork():
        return True
    if os.environ.get(_MARK):
        names = [t.name for t in threading.enumerate()]
        raise AssertionError(f"a fresh interpreter still cannot fork: threads {names}")
    r = subprocess.run([sys.executable, "-m", "pytest", nodeid, "-q", "-p", "no:randomly", "-p", "no:cacheprovider"],
                       capture_output=True, text=True, timeout=300, env={**os.environ, _MARK: "1"})
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    return False
