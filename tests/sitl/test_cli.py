"""The sitl-sim command line: port scheme, output lines, clean exit on SIGTERM/SIGINT, bad arguments."""
from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from pymavlink import mavutil

from mission_planner.procs import free_udp_port_block

pytestmark = [pytest.mark.sitl]
CLI = [sys.executable, "-m", "sitl_sim.cli"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_two_vehicles_ports_and_clean_exit(tmp_path, sig):
    base = free_udp_port_block(2)
    aircraft = tmp_path / "ac.toml"
    aircraft.write_text("[aircraft]\ncruise_mps = 55\nmin_speed_mps = 40\nmax_speed_mps = 75\n")
    proc = subprocess.Popen(CLI + ["--vehicles", "2", "--speedup", "20", "--base-port", str(base), "--flavour",
                                   "ardupilot", "--spacing-m", "150", "--aircraft", str(aircraft),
                                   "--airborne", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline().strip() for _ in range(3)]
        assert lines == [f"vehicle 1 sysid 1 udp 127.0.0.1:{base} flavour ardupilot",
                         f"vehicle 2 sysid 2 udp 127.0.0.1:{base + 10} flavour ardupilot", "ready"]
        positions = []
        for i in range(2):
            c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + 10 * i}", source_system=255)
            c.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=30)   # hang guards only
            assert hb is not None and hb.get_srcSystem() == i + 1 and hb.custom_mode == 12   # LOITER
            vfr = c.recv_match(type="VFR_HUD", blocking=True, timeout=30)
            assert abs(vfr.airspeed - 55) < 1
            home = c.recv_match(type="HOME_POSITION", blocking=True, timeout=30)
            positions.append((home.latitude, home.longitude))
            c.close()
        assert positions[0] != positions[1]          # laid out beside each other, not co-located
        # its status line (every 2 wall s), read rather than slept for: a loaded machine delays it
        before = []
        while not before or "speed-up" not in before[-1]:
            before.append(proc.stderr.readline())
            assert before[-1], "stderr closed before a status line: " + "".join(before)
        proc.send_signal(sig)
        assert proc.wait(30) == 0
        err = proc.stderr.read()
        assert "stopped at sim t=" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("args,needle", [
    (["--vehicles", "0"], "--vehicles"),
    (["--speedup", "-3"], "--speedup"),
    (["--flavour", "inav"], "--flavour"),
    (["--home", "91,8,400"], "--home"),
    (["--home", "47,8"], "--home"),
    (["--out", "tcp:1.2.3.4:5"], "--out"),
    (["--base-port", "65530", "--vehicles", "3"], "--base-port"),
    (["--aircraft", "/nonexistent.toml"], "--aircraft"),
])
def test_cli_bad_arguments_exit_2_one_line(args, needle, capsys):
    """In-process through the entry point (argparse's SystemExit(2) is what a shell sees); the
    real process is the next test's."""
    code, out, err = _main(args, capsys)
    assert code == 2
    err = err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert out == ""


def test_cli_bad_argument_from_the_real_process():
    """One real ``python -m sitl_sim.cli`` for the console path: exit 2, one line, no stdout."""
    r = subprocess.run(CLI + ["--flavour", "inav"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "--flavour" in err[0], r.stderr
    assert r.stdout == ""


def _main(args: list[str], capsys) -> tuple[int, str, str]:
    from sitl_sim.cli import main
    try:
        code = main(args)
    except SystemExit as e:
        code = e.code
    cap = capsys.readouterr()
    return int(code), cap.out, cap.err


def test_cli_aircraft_unknown_key(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("cruise_mps = 60\nwing_colour = 3\n")
    code, _, err = _main(["--aircraft", str(f)], capsys)
    assert code == 2 and "wing_colour" in err and str(f) in err


def test_southern_home_needs_no_equals_sign():
    from sitl_sim.cli import _attach_negative_values, build_run_parser
    argv = _attach_negative_values(["--home", "-35.363261,149.165230,584", "--speedup", "5"], ("--home",))
    a = build_run_parser().parse_args(argv)
    assert a.home[:3] == (-35.363261, 149.16523, 584.0) and a.speedup == 5.0
