"""Warm children (``Children.prestart``): the module is imported before the arguments are known,
then ``go(args)`` runs its ``main(args)``; one never given its arguments stops cleanly."""
from __future__ import annotations

import sys
import time

from mission_planner.procs import Children, free_udp_port_block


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
