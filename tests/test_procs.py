"""Warm children (``Children.prestart``): the module is imported before the arguments are known,
then ``go(args)`` runs its ``main(args)``; one never given its arguments stops cleanly."""
from __future__ import annotations

import sys
import time

from mission_planner.procs import Children, free_udp_port_block

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from fresh_process import fork_or_rerun  # noqa: E402


def test_warm_child_runs_main_with_the_arguments_given_later(tmp_path):
    with Children(grace_s=5.0) as kids:
        child = kids.prestart("sitl-sim", "sitl_sim.cli")
        time.sleep(0.05)                 # it may be importing or waiting: both must work
        assert child.alive()
        child.go(["--vehicles", "2", "--base-port", str(free_udp_port_block(2)), "--lockstep"])
        assert child.wait_for_line("ready", timeout_s=60.0) == "ready"
        assert [ln.split()[0] for ln in child.output[:2]] == ["vehicle", "vehicle"]
        assert child.argv[:3] == [sys.executable, "-m", "sitl_sim.cli"]
        assert kids.stop(child) == 0     # SIGTERM: sitl-sim's own clean stop
        idle = kids.prestart("never-used", "sitl_sim.cli")
    assert idle.proc.returncode is not None        # stopped with the others, no orphan


def test_warm_child_bad_arguments_exit_2(tmp_path):
    with Children() as kids:
        child = kids.prestart("sitl-sim", "sitl_sim.cli")
        child.go(["--vehicles", "0"])
        assert child.proc.wait(timeout=60) == 2


def test_forked_warm_child_is_its_own_process(tmp_path):
    """A forked warm child (the default where the OS forks): its own session, nothing of ours held
    open (stdin, stdout, stderr only), stderr to the log given, main's exit code returned."""
    import os

    if not fork_or_rerun(f"{__file__}::test_forked_warm_child_is_its_own_process"):
        return
    log = open(tmp_path / "err.log", "w")
    with Children() as kids:
        child = kids.prestart("sitl-sim", "sitl_sim.cli", log=log)
        assert child.imported_at is not None                 # imported here, before the fork
        fds: list[str] = []
        deadline = time.monotonic() + 10.0         # its set-up after the fork takes a moment
        while time.monotonic() < deadline:
            fds = sorted(os.listdir(f"/proc/{child.proc.pid}/fd"))
            if fds == ["0", "1", "2"]:
                break
            time.sleep(0.01)
        assert fds == ["0", "1", "2"]
        assert os.getsid(child.proc.pid) == child.proc.pid
        child.go(["--vehicles", "0"])                        # argparse's error: exit 2
        assert child.proc.wait(timeout=30) == 2
        assert not child.alive() and child.exited_at is not None
    log.close()
    assert "--vehicles" in (tmp_path / "err.log").read_text()


def test_forked_warm_child_dies_with_its_parent():
    """PR_SET_PDEATHSIG holds for a fork too: a parent gone without a word takes its children."""
    import os
    import subprocess

    code = ("import os, sys\n"
            "from mission_planner.procs import Children\n"
            "kids = Children()\n"
            "c = kids.prestart('idle', 'sitl_sim.cli')\n"
            "print(c.proc.pid, flush=True)\n"
            "os._exit(0)\n")               # no clean-up: as if killed
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return
        if state in ("Z", "X"):        # dead, not yet reaped by whoever inherited it
            return
        time.sleep(0.02)
    raise AssertionError(f"the forked child {pid} outlived its parent")


def test_fresh_interpreter_warm_child_still_works():
    """``Children(fork=False)``: the warm stub in a fresh interpreter, as where the OS cannot fork."""
    with Children(fork=False) as kids:
        child = kids.prestart("sitl-sim", "sitl_sim.cli")
        child.go(["--vehicles", "0"])
        assert child.proc.wait(timeout=60) == 2
        assert child.imported_at is not None                 # its own import, stamped
